//! Scripted controllers: each task is solvable and its reward is wired right. Thresholds are set
//! from the measured values written next to them (the episodes are deterministic).

use rocp_envs::bumps::PushRBump;
use rocp_envs::{make, random_policy, registry, run_episode, scripted_policy};

/// Mean and minimum return of the scripted policy over seeds 0..n.
fn scripted_returns(id: &str, n: u64) -> (f64, f64) {
    let mut env = make(id, 0).unwrap();
    let mut pol = scripted_policy(id).unwrap();
    let (mut sum, mut min) = (0.0, f64::INFINITY);
    for s in 0..n {
        let rec = run_episode(env.as_mut(), pol.as_mut(), Some(s)).unwrap();
        sum += rec.episode_return;
        min = min.min(rec.episode_return);
    }
    (sum / n as f64, min)
}

fn random_return(id: &str, n: u64) -> f64 {
    rocp_envs::random_return(id, n).unwrap()
}

#[test]
fn pendulum_energy_pumping_swing_up_scores_near_minus_150() {
    // Measured over seeds 0..500: mean −146.3, worst −367.7 (a start hanging at rest needs two
    // pumps; the per-episode spread is ~100, so 100 seeds give −159 ± 10); random actions over
    // 20 seeds: −1247. SAC with full state reaches about −150.
    let (mean, min) = scripted_returns("pendulum", 500);
    assert!(mean > -155.0, "mean return {mean}");
    assert!(min > -400.0, "worst return {min}");
    assert!(random_return("pendulum", 20) < -900.0);
    // The -p/-v variants share the dynamics and reward: same returns.
    for id in ["pendulum-p", "pendulum-v"] {
        assert_eq!(scripted_returns(id, 10), scripted_returns("pendulum", 10));
    }
}

#[test]
fn cartpole_lqr_balances_near_1000() {
    // Measured over seeds 0..100: mean 999.82, worst 999.24; random actions (20 seeds): 292.
    let (mean, min) = scripted_returns("cartpole-balance", 100);
    assert!(mean > 999.5 && min > 999.0, "{mean} {min}");
    assert!(random_return("cartpole-balance", 20) < 450.0);
    for id in ["cartpole-balance-p", "cartpole-balance-v"] {
        assert_eq!(scripted_returns(id, 5), scripted_returns("cartpole-balance", 5));
    }
}

#[test]
fn cartpole_energy_pumping_swings_up_above_750() {
    // Measured over seeds 0..100: mean 850.9, worst 833.5 (swing-up takes ~1.5 s of the 10 s);
    // random actions (20 seeds): 97.
    let (mean, min) = scripted_returns("cartpole-swingup", 100);
    assert!(mean > 840.0 && min > 820.0, "{mean} {min}");
    assert!(random_return("cartpole-swingup", 20) < 200.0);
    for id in ["cartpole-swingup-p", "cartpole-swingup-v"] {
        assert_eq!(scripted_returns(id, 5), scripted_returns("cartpole-swingup", 5));
    }
}

#[test]
fn reacher_jacobian_transpose_reaches_the_goal() {
    for id in ["reacher", "reacher-pomdp"] {
        let mut env = make(id, 0).unwrap();
        let mut pol = scripted_policy(id).unwrap();
        let mut finals = Vec::new();
        let mut sum = 0.0;
        for s in 0..100 {
            let rec = run_episode(env.as_mut(), pol.as_mut(), Some(s)).unwrap();
            sum += rec.episode_return;
            let st = rec.states.last().unwrap();
            let tip = rocp_envs::reacher::fingertip(st[0], st[1]);
            finals.push(((tip[0] - st[4]).powi(2) + (tip[1] - st[5]).powi(2)).sqrt());
        }
        finals.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let mean = sum / 100.0;
        // Measured (both ids, the controller reads the goal from the reset observation): final
        // fingertip distance median 1.0 mm, 90th percentile 2.1 mm, max 3.4 mm; mean return
        // −4.43 (the goal starts ~0.2 m away); random actions (20 seeds): −42.1.
        assert!(finals[50] < 0.002, "{id}: median final distance {}", finals[50]);
        assert!(finals[99] < 0.005, "{id}: max final distance {}", finals[99]);
        assert!(mean > -4.6, "{id}: mean return {mean}");
    }
    assert!(random_return("reacher", 20) < -30.0);
}

#[test]
fn watermaze_search_then_return_beats_random() {
    // Measured over seeds 0..100: search-then-return mean 79.7 (worst 62), with the platform
    // visible (watermaze-mdp) 95.1 (worst 90); random actions: 6.9.
    let (mean, min) = scripted_returns("watermaze", 100);
    assert!(mean > 75.0 && min > 55.0, "{mean} {min}");
    let (mean_mdp, min_mdp) = scripted_returns("watermaze-mdp", 100);
    assert!(mean_mdp > 92.0 && min_mdp > 85.0, "{mean_mdp} {min_mdp}");
    let random = random_return("watermaze", 100);
    assert!(random < 15.0, "{random}");
    assert!(mean > 5.0 * random);
}

#[test]
fn push_r_bump_scan_then_push_solves_all_three_cases() {
    let spec = registry().iter().find(|s| s.id == "push-r-bump").unwrap();
    let mut pol = scripted_policy("push-r-bump").unwrap();
    for case in 1..=3u8 {
        let mut env = PushRBump::new(spec, 0);
        env.force_case(Some(case));
        let (mut wins, mut steps) = (0, 0);
        for s in 0..100 {
            let rec = run_episode(&mut env, pol.as_mut(), Some(s)).unwrap();
            assert_eq!(rec.states[0][6], case as f64);
            if rec.success == Some(true) {
                wins += 1;
                assert_eq!(rec.episode_return, 1.0);
                assert!(rec.terminated);
            }
            steps += rec.len();
        }
        // Measured: 100/100 in every case, in 8.3 / 17.4 / 20.6 steps on average (cases 1 / 2 /
        // 3; 50 allowed).
        assert_eq!(wins, 100, "case {case}: {wins}/100");
        assert!(steps < 100 * 30, "case {case}: {} steps on average", steps / 100);
    }
    // Random actions seldom succeed: measured 27 of 200 episodes (13.5%), all of them in case 2
    // (27 of 70), where the finger starts between the bumps and any stiff rightward move that
    // spares bump 1 wins.
    let mut env = make("push-r-bump", 0).unwrap();
    let mut wins = 0;
    for s in 0..200 {
        let mut pol = random_policy(2, s);
        let rec = run_episode(env.as_mut(), pol.as_mut(), Some(s)).unwrap();
        wins += (rec.success == Some(true)) as usize;
    }
    assert!(wins < 40, "random successes {wins}/200");
}
