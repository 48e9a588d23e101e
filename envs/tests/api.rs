//! The env contract: registry, reward bounds, -p/-v observations, truncation, seeds, action
//! checking, and the watermaze / push-r-bump episode rules.

use rocp_envs::bumps::{self, Scene};
use rocp_envs::watermaze::WaterMaze;
use rocp_envs::{envs_table, make, registry, Env, EnvError, Rng};

const IDS: [&str; 14] = [
    "pendulum",
    "pendulum-p",
    "pendulum-v",
    "cartpole-balance",
    "cartpole-balance-p",
    "cartpole-balance-v",
    "cartpole-swingup",
    "cartpole-swingup-p",
    "cartpole-swingup-v",
    "reacher",
    "reacher-pomdp",
    "watermaze",
    "watermaze-mdp",
    "push-r-bump",
];

fn random_action(rng: &mut Rng, dim: usize) -> Vec<f64> {
    (0..dim).map(|_| rng.uniform_range(-1.0, 1.0)).collect()
}

#[test]
fn registry_lists_every_paper_domain() {
    let ids: Vec<&str> = registry().iter().map(|s| s.id).collect();
    assert_eq!(ids, IDS);
    let dims: Vec<(usize, usize, usize)> = registry().iter().map(|s| (s.obs_dim, s.act_dim, s.max_steps)).collect();
    assert_eq!(
        dims,
        [
            (3, 1, 200),
            (2, 1, 200),
            (2, 1, 200),
            (5, 1, 200),
            (3, 1, 200),
            (3, 1, 200),
            (5, 1, 200),
            (3, 1, 200),
            (3, 1, 200),
            (11, 2, 50),
            (13, 2, 50),
            (3, 2, 200),
            (5, 2, 200),
            (2, 2, 50),
        ]
    );
    let table = envs_table();
    for s in registry() {
        let line = table.lines().find(|l| l.starts_with(s.id) && l[s.id.len()..].starts_with(' '));
        let line = line.unwrap_or_else(|| panic!("{} missing from the table", s.id));
        assert!(line.contains(s.description));
        assert!(line.contains(&format!(" {} ", s.max_steps)));
    }
    for id in IDS {
        let mut env = make(id, 0).unwrap();
        assert_eq!(env.spec().id, id);
        assert_eq!(env.reset(Some(1)).len(), env.spec().obs_dim);
        assert_eq!(env.state().len(), env.state_names().len());
    }
}

#[test]
fn unknown_id_lists_the_valid_ids() {
    let err = make("pendulum-x", 0).err().expect("unknown id must fail");
    let msg = err.to_string();
    assert!(matches!(err, EnvError::UnknownEnv { .. }));
    for id in IDS {
        assert!(msg.contains(id), "{msg} should list {id}");
    }
}

#[test]
fn rewards_stay_within_their_bounds() {
    // (lo, hi) per id family, from the spec: pendulum [−16.2736, 0], cartpole [0, 5] per agent
    // step, reacher [−2.41, 0], watermaze {0, 1}, push-r-bump {−1, 0, 1}.
    for id in IDS {
        let (lo, hi) = match id {
            _ if id.starts_with("pendulum") => (rocp_envs::pendulum::MIN_REWARD, 0.0),
            _ if id.starts_with("cartpole") => (0.0, 5.0),
            _ if id.starts_with("reacher") => (-2.41, 0.0),
            _ => (-1.0, 1.0),
        };
        let mut env = make(id, 11).unwrap();
        let mut rng = Rng::new(3);
        let (mut rmin, mut rmax) = (f64::INFINITY, f64::NEG_INFINITY);
        for ep in 0..20 {
            env.reset(Some(ep));
            loop {
                let a = random_action(&mut rng, env.spec().act_dim);
                let st = env.step(&a).unwrap();
                assert!(st.reward >= lo && st.reward <= hi, "{id}: reward {}", st.reward);
                if id.starts_with("watermaze") || id == "push-r-bump" {
                    assert!(st.reward.fract() == 0.0, "{id}: reward {}", st.reward);
                }
                rmin = rmin.min(st.reward);
                rmax = rmax.max(st.reward);
                if st.terminated || st.truncated {
                    break;
                }
            }
        }
        assert!(rmin < rmax, "{id}: constant reward {rmin}");
    }
    // The pendulum's bound is attained: hanging, at full speed, full torque.
    let r = rocp_envs::pendulum::reward(std::f64::consts::PI, 8.0, 2.0);
    assert!((r - rocp_envs::pendulum::MIN_REWARD).abs() < 1e-12);
}

/// Run the full env and a variant with the same seed and actions; check each variant observation
/// against `f(state)` (exactly) and against the full observation's entries.
fn check_variant(full: &str, variant: &str, f: fn(&[f64]) -> Vec<f64>, pick: &[usize]) {
    let mut a = make(full, 5).unwrap();
    let mut b = make(variant, 5).unwrap();
    let mut rng = Rng::new(8);
    for ep in 0..3 {
        let oa = a.reset(Some(ep));
        let ob = b.reset(Some(ep));
        let check = |oa: &[f64], ob: &[f64], state: &[f64]| {
            assert_eq!(ob, f(state).as_slice(), "{variant}: obs vs state {state:?}");
            for (k, &i) in pick.iter().enumerate() {
                if i != usize::MAX {
                    assert_eq!(ob[k], oa[i], "{variant}[{k}] vs {full}[{i}]");
                }
            }
        };
        check(&oa, &ob, &b.state());
        assert_eq!(a.state(), b.state());
        loop {
            let act = random_action(&mut rng, a.spec().act_dim);
            let sa = a.step(&act).unwrap();
            let sb = b.step(&act).unwrap();
            assert_eq!(sa.reward, sb.reward);
            check(&sa.obs, &sb.obs, &b.state());
            if sa.truncated {
                break;
            }
        }
    }
}

#[test]
fn partial_observations_are_exact_functions_of_the_state() {
    const NONE: usize = usize::MAX;
    // pendulum state [θ, θ̇, u_prev]; u_prev in env units (2a).
    check_variant("pendulum", "pendulum-p", |s| vec![s[0].cos(), s[0].sin()], &[0, 1]);
    check_variant("pendulum", "pendulum-v", |s| vec![s[1], s[2]], &[2, NONE]);
    // cartpole state [x, θ, ẋ, θ̇, u_prev].
    for task in ["cartpole-balance", "cartpole-swingup"] {
        check_variant(task, &format!("{task}-p"), |s| vec![s[0], s[1].cos(), s[1].sin()], &[0, 1, 2]);
        check_variant(task, &format!("{task}-v"), |s| vec![s[2], s[3], s[4]], &[3, 4, NONE]);
    }
    // The full observations are functions of the state too.
    check_variant("pendulum", "pendulum", |s| vec![s[0].cos(), s[0].sin(), s[1]], &[0, 1, 2]);
    check_variant(
        "cartpole-swingup",
        "cartpole-swingup",
        |s| vec![s[0], s[1].cos(), s[1].sin(), s[2], s[3]],
        &[0, 1, 2, 3, 4],
    );
}

#[test]
fn previous_action_is_the_clipped_env_unit_action() {
    let mut env = make("pendulum-v", 2).unwrap();
    assert_eq!(env.reset(None)[1], 0.0);
    assert_eq!(env.step(&[0.25]).unwrap().obs[1], 0.5);
    assert_eq!(env.step(&[7.0]).unwrap().obs[1], 2.0);
    let mut env = make("cartpole-balance-v", 2).unwrap();
    assert_eq!(env.reset(None)[2], 0.0);
    assert_eq!(env.step(&[-0.3]).unwrap().obs[2], -0.3);
    assert_eq!(env.step(&[-3.0]).unwrap().obs[2], -1.0);
}

#[test]
fn reacher_pomdp_shows_the_goal_only_at_reset() {
    let mut full = make("reacher", 4).unwrap();
    let mut pomdp = make("reacher-pomdp", 4).unwrap();
    let of = full.reset(None);
    let op = pomdp.reset(None);
    assert_eq!(&op[..11], &of[..]);
    assert_eq!(&op[11..], &[0.0, 0.0]);
    let s = pomdp.state();
    assert_eq!([op[4], op[5]], [s[4], s[5]]);
    assert!(s[4] * s[4] + s[5] * s[5] < 0.04);
    let tip = rocp_envs::reacher::fingertip(s[0], s[1]);
    assert_eq!([op[8], op[9], op[10]], [tip[0] - s[4], tip[1] - s[5], 0.0]);
    for _ in 0..50 {
        let a = [0.3, -0.2];
        let sf = full.step(&a).unwrap();
        let sp = pomdp.step(&a).unwrap();
        assert_eq!(sf.reward, sp.reward);
        for i in 0..13 {
            let expect = match i {
                4 | 5 | 8 | 9 | 10 | 11 | 12 => 0.0,
                _ => sf.obs[i],
            };
            assert_eq!(sp.obs[i], expect, "index {i}");
        }
        // The full reacher keeps the goal and the fingertip vector.
        let s = full.state();
        let tip = rocp_envs::reacher::fingertip(s[0], s[1]);
        assert_eq!([sf.obs[4], sf.obs[8]], [s[4], tip[0] - s[4]]);
    }
}

#[test]
fn reacher_reward_is_computed_before_the_step() {
    let mut env = make("reacher", 9).unwrap();
    env.reset(None);
    for _ in 0..10 {
        let s = env.state();
        let tip = rocp_envs::reacher::fingertip(s[0], s[1]);
        let a = [0.4, -0.7];
        let expect = -((tip[0] - s[4]).powi(2) + (tip[1] - s[5]).powi(2)).sqrt() - (0.16 + 0.49);
        let st = env.step(&a).unwrap();
        assert!((st.reward - expect).abs() < 1e-15);
    }
}

#[test]
fn time_limit_is_truncation_never_termination() {
    for id in IDS {
        let mut env = make(id, 1).unwrap();
        let max = env.spec().max_steps;
        // push-r-bump may terminate early: stand still (a0 = 0), which never ends the MDP.
        env.reset(None);
        for t in 1..=max {
            let a = vec![0.0; env.spec().act_dim];
            let st = env.step(&a).unwrap();
            assert!(!st.terminated, "{id}: terminated at step {t}");
            assert_eq!(st.truncated, t == max, "{id}: truncated at step {t}");
            assert_eq!(env.elapsed_steps(), t);
        }
        // The episode is over: stepping again is a clear error until reset.
        let err = env.step(&vec![0.0; env.spec().act_dim]).unwrap_err();
        assert!(matches!(err, EnvError::NeedsReset { .. }), "{id}: {err}");
        assert!(err.to_string().contains("reset"));
        env.reset(None);
        assert!(env.step(&vec![0.0; env.spec().act_dim]).is_ok());
    }
}

#[test]
fn step_before_reset_is_an_error() {
    for id in IDS {
        let mut env = make(id, 1).unwrap();
        let err = env.step(&vec![0.0; env.spec().act_dim]).unwrap_err();
        assert!(matches!(err, EnvError::NeedsReset { .. }), "{id}");
    }
}

fn episode(id: &str, make_seed: u64, reset_seed: Option<u64>, act_seed: u64) -> Vec<Vec<f64>> {
    let mut env = make(id, make_seed).unwrap();
    let mut rng = Rng::new(act_seed);
    let mut out = vec![env.reset(reset_seed)];
    loop {
        let a = random_action(&mut rng, env.spec().act_dim);
        let st = env.step(&a).unwrap();
        let mut o = st.obs.clone();
        o.push(st.reward);
        out.push(o);
        if st.terminated || st.truncated {
            return out;
        }
    }
}

#[test]
fn the_same_seed_gives_the_same_episode() {
    for id in IDS {
        let a = episode(id, 42, None, 1);
        let b = episode(id, 42, None, 1);
        assert_eq!(a, b, "{id}: same seed, different episode");
        // reset(Some(s)) reseeds: equal to a fresh env made with seed s.
        let c = episode(id, 7, Some(42), 1);
        assert_eq!(a, c, "{id}: reset(Some(42)) differs from make(42)");
        // Different seeds give different initial states (all domains randomise their reset).
        let d = episode(id, 43, None, 1);
        let s42: Vec<f64> = {
            let mut e = make(id, 42).unwrap();
            e.reset(None);
            e.state()
        };
        let s43: Vec<f64> = {
            let mut e = make(id, 43).unwrap();
            e.reset(None);
            e.state()
        };
        assert_ne!(s42, s43, "{id}: seeds 42 and 43 give the same initial state");
        assert_ne!(a, d, "{id}");
    }
}

#[test]
fn reset_none_continues_the_stream() {
    for id in IDS {
        let mut env = make(id, 3).unwrap();
        env.reset(None);
        let s1 = env.state();
        env.reset(None);
        let s2 = env.state();
        assert_ne!(s1, s2, "{id}: two resets gave the same state");
        env.reset(Some(3));
        assert_eq!(env.state(), s1, "{id}: reset(Some(3)) should restart the stream");
        env.reset(None);
        assert_eq!(env.state(), s2, "{id}");
    }
    // Cartpole is seeded per env (the reference fixed seed 1 for every run).
    let mut a = make("cartpole-swingup", 1).unwrap();
    let mut b = make("cartpole-swingup", 2).unwrap();
    assert_ne!(a.reset(None), b.reset(None));
}

#[test]
fn nan_action_is_an_error_and_out_of_range_is_clipped() {
    for id in IDS {
        let dim = registry().iter().find(|s| s.id == id).unwrap().act_dim;
        let mut env = make(id, 1).unwrap();
        env.reset(None);
        for i in 0..dim {
            let mut a = vec![0.0; dim];
            a[i] = f64::NAN;
            let err = env.step(&a).unwrap_err();
            assert_eq!(err, EnvError::NanAction { env: id, index: i });
            assert!(err.to_string().contains("NaN"));
        }
        // The NaN step did not advance the episode.
        assert_eq!(env.elapsed_steps(), 0);
        let err = env.step(&vec![0.0; dim + 1]).unwrap_err();
        assert!(matches!(err, EnvError::ActionDim { .. }), "{id}: {err}");
        // Out of range (including ±inf) behaves exactly like the clipped action.
        let mut big = make(id, 1).unwrap();
        let mut clipped = make(id, 1).unwrap();
        let ob = big.reset(None);
        let oc = clipped.reset(None);
        assert_eq!(ob, oc);
        let mut rng = Rng::new(2);
        for t in 0..30 {
            let a: Vec<f64> = (0..dim)
                .map(|k| match (t + k) % 4 {
                    0 => 3.0,
                    1 => -7.5,
                    2 => f64::INFINITY,
                    _ => rng.uniform_range(-1.0, 1.0),
                })
                .collect();
            let c: Vec<f64> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            let sb = big.step(&a).unwrap();
            let sc = clipped.step(&c).unwrap();
            assert_eq!(sb, sc, "{id}: step {t}");
            if sb.terminated || sb.truncated {
                break;
            }
        }
    }
}

#[test]
fn step_into_matches_step() {
    for id in IDS {
        let mut a = make(id, 6).unwrap();
        let mut b = make(id, 6).unwrap();
        let mut obs = vec![0.0; a.spec().obs_dim];
        b.reset_into(None, &mut obs).unwrap();
        assert_eq!(a.reset(None), obs);
        let mut short = vec![0.0; a.spec().obs_dim - 1];
        assert!(matches!(b.reset_into(None, &mut short), Err(EnvError::ObsDim { .. })));
        b.reset_into(Some(6), &mut obs).unwrap();
        a.reset(Some(6));
        let mut rng = Rng::new(4);
        for _ in 0..20 {
            let act = random_action(&mut rng, a.spec().act_dim);
            let sa = a.step(&act).unwrap();
            let sb = b.step_into(&act, &mut obs).unwrap();
            assert_eq!(sa.obs, obs);
            assert_eq!(
                (sa.reward, sa.terminated, sa.truncated, sa.info),
                (sb.reward, sb.terminated, sb.truncated, sb.info)
            );
            if sa.terminated || sa.truncated {
                break;
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Watermaze.

fn watermaze_at_angle_zero() -> WaterMaze {
    let spec = registry().iter().find(|s| s.id == "watermaze").unwrap();
    let mut env = WaterMaze::new(spec, false, 0);
    env.set_platform(Some(0.0));
    env
}

#[test]
fn watermaze_initial_state_and_platform_distribution() {
    let mut env = make("watermaze-mdp", 0).unwrap();
    let mut quadrants = [0; 4];
    for ep in 0..400 {
        let o = env.reset(Some(ep));
        assert_eq!(&o[..3], &[0.0, 0.0, 0.0]);
        let r = (o[3] * o[3] + o[4] * o[4]).sqrt();
        assert!((r - 0.7).abs() < 1e-12);
        let q = (o[4].atan2(o[3]).rem_euclid(std::f64::consts::TAU) / std::f64::consts::FRAC_PI_2) as usize;
        quadrants[q.min(3)] += 1;
    }
    // Uniform angle: 100 expected per quadrant; measured [86, 95, 105, 114] on these 400 seeds.
    assert!(quadrants.iter().all(|&n| (70..130).contains(&n)), "{quadrants:?}");
}

#[test]
fn watermaze_wall_undoes_the_move_and_stops() {
    let mut env = watermaze_at_angle_zero();
    env.reset(None);
    // Accelerate towards −x (away from the platform) until the wall.
    let mut hit = false;
    let mut prev = env.state();
    for _ in 0..60 {
        let st = env.step(&[-1.0, 0.0]).unwrap();
        let s = env.state();
        assert!((s[0] * s[0] + s[1] * s[1]).sqrt() < 1.0);
        assert!(s[2].abs() <= 0.1 + 1e-15);
        if s[2] == 0.0 && prev[2] != 0.0 {
            hit = true;
            assert_eq!(s[0], prev[0], "the move is undone");
        }
        assert_eq!(st.reward, 0.0);
        prev = s;
    }
    assert!(hit, "never reached the wall");
}

#[test]
fn watermaze_teleports_after_five_cumulative_platform_steps() {
    // Platform centre (0.7, 0): the disc x ∈ (0.4, 1.0) on the x axis. The agent drives along
    // +x, spends 3 steps on the platform, leaves, comes back for 2 more: the 5th cumulative
    // platform step teleports it (the counter is not reset on leaving, spec §6.8).
    let mut env = watermaze_at_angle_zero();
    env.reset(None);
    let mut on_steps = 0;
    let mut phase = 0;
    let mut teleported_at = None;
    for t in 0..200 {
        let s = env.state();
        let (x, vx) = (s[0], s[2]);
        // Simple x-axis driving: out to 0.5, back to 0.3, out again.
        let target = match phase {
            0 => 0.5,
            1 => 0.25,
            _ => 0.5,
        };
        let a = ((target - x) * 2.0 - vx) / 0.03;
        let st = env.step(&[a.clamp(-1.0, 1.0), 0.0]).unwrap();
        if st.reward == 1.0 {
            on_steps += 1;
            assert_eq!(st.obs[2], 1.0);
        } else {
            assert_eq!(st.obs[2], 0.0);
        }
        if phase == 0 && on_steps == 3 {
            phase = 1;
        }
        if phase == 1 && st.obs[0] < 0.3 {
            phase = 2;
        }
        if let Some(fp) = st.info.final_pos {
            // The teleport step: rewarded, observation at the origin with inside = 1.
            assert_eq!(st.reward, 1.0);
            assert_eq!(st.obs, vec![0.0, 0.0, 1.0]);
            assert!(fp[0] > 0.4);
            assert_eq!(env.state()[7], 0.0, "counter reset");
            teleported_at = Some((t, on_steps));
            break;
        }
        assert!(on_steps < 5, "no teleport at the 5th platform step");
    }
    let (_, n) = teleported_at.expect("teleported");
    assert_eq!(n, 5);
    assert_eq!(phase, 2, "the agent left the platform in between");
}

// ---------------------------------------------------------------------------------------------
// Push-r-bump.

#[test]
fn push_r_bump_reset_distribution() {
    let mut env = make("push-r-bump", 0).unwrap();
    let mut cases = [0usize; 3];
    for ep in 0..600 {
        let o = env.reset(Some(ep));
        let s = env.state();
        let k = s[6] as usize;
        cases[k - 1] += 1;
        let n1 = -0.4 + 0.16 * k as f64;
        assert!((s[2] - n1).abs() <= 0.03 && (s[3] - (n1 + 0.16)).abs() <= 0.03);
        assert!(s[0].abs() <= 0.03);
        assert_eq!(o, vec![s[0] + 0.15 * s[1].sin(), -s[1]]);
        assert_eq!(s[7], bumps::LOW_STIFFNESS);
    }
    // 200 expected per case; measured [210, 185, 205].
    assert!(cases.iter().all(|&n| (160..240).contains(&n)), "{cases:?}");
}

fn scene(pivot: f64, bumps: [f64; 2], stiffness: f64) -> Scene {
    Scene { pivot, phi: 0.0, bumps, stiffness }
}

#[test]
fn soft_finger_glides_and_deflects_stiff_finger_pushes() {
    // A soft finger sweeping right over a bump at 0.1: it deflects (tip trailing, θ = −φ > 0),
    // rides over and hangs straight again; the bump does not move.
    let mut sc = scene(0.0, [0.1, 0.3], bumps::LOW_STIFFNESS);
    let mut max_deflection: f64 = 0.0;
    let mut first_deflected = None;
    for k in 0..250 {
        sc.do_move(0.001);
        let theta = -sc.phi;
        assert!(theta >= 0.0);
        if theta > 1e-6 && first_deflected.is_none() {
            first_deflected = Some(sc.pivot);
        }
        max_deflection = max_deflection.max(theta);
        // The finger never penetrates the bump.
        let (p, t) = bumps::finger(sc.pivot, sc.phi);
        let c = bumps::contact(p, t, sc.bumps[0]);
        assert!(c.dist >= bumps::FINGER_RADIUS - 1e-6, "step {k}: {c:?}");
    }
    assert_eq!(sc.bumps, [0.1, 0.3], "the soft finger moved a bump");
    assert_eq!(sc.phi, 0.0, "the finger hangs straight past the bump");
    // Contact starts at pivot = 0.1 − 0.02 − 0.0025 = 0.0775 (measured: first deflected at
    // 0.078, the next 1 mm increment); the finger clears the cap top at ~38° (measured max
    // deflection 0.671 rad).
    let start = first_deflected.unwrap();
    assert!((start - 0.0775).abs() < 1.5e-3, "{start}");
    assert!((0.6..0.75).contains(&max_deflection), "{max_deflection}");
    // The observation reveals where the bump is.
    let mut sc = scene(0.0, [0.1, 0.3], bumps::LOW_STIFFNESS);
    sc.do_move(0.12);
    let (y_g, theta) = (sc.tip_y(), -sc.phi);
    assert!(theta > 0.1);
    let b = bumps::bump_from_observation(y_g, theta).unwrap();
    assert!((b - 0.1).abs() < 1e-6, "located at {b}");

    // A stiff finger pushes the bump along and stays straight.
    let mut sc = scene(0.0, [0.1, 0.3], bumps::HIGH_STIFFNESS);
    sc.do_move(0.12);
    assert_eq!(sc.phi, 0.0);
    let pushed = sc.bumps[0] - 0.1;
    // Pivot went 0.12, contact started at 0.0775: pushed by 0.0425 (measured 0.0425 − 1e-9).
    assert!((pushed - 0.0425).abs() < 1e-3, "pushed {pushed}");
}

#[test]
fn touching_is_contact_with_each_bump() {
    // A soft finger sweeping right over bump 1 (at −0.1) and bump 2 (at 0.1): it touches one bump
    // at a time, whenever it is deflected, and neither while it hangs free.
    let mut sc = scene(-0.3, [-0.1, 0.1], bumps::LOW_STIFFNESS);
    assert_eq!(sc.touching(), [false, false]);
    let mut first = [None; 2];
    for _ in 0..600 {
        sc.do_move(0.001);
        let t = sc.touching();
        assert!(!(t[0] && t[1]), "both at {}", sc.pivot);
        if sc.phi != 0.0 {
            assert!(t[0] || t[1], "deflected without contact at {}", sc.pivot);
        }
        for i in 0..2 {
            if t[i] && first[i].is_none() {
                first[i] = Some(sc.pivot);
            }
        }
    }
    assert_eq!(sc.touching(), [false, false], "hanging free past both bumps: {sc:?}");
    // Contact starts 0.0225 left of each bump's centre (first touch at the next 1 mm increment).
    for (i, b) in [-0.1, 0.1].into_iter().enumerate() {
        let at = first[i].unwrap_or_else(|| panic!("bump {} never touched", i + 1));
        assert!((at - (b - 0.0225)).abs() < 1.5e-3, "bump {}: first touch at {at}", i + 1);
    }
    // A stiff finger pushing bump 1 touches it all along.
    let mut sc = scene(0.0, [0.1, 0.3], bumps::HIGH_STIFFNESS);
    sc.do_move(0.12);
    assert!(sc.bumps[0] > 0.1 && sc.touching() == [true, false]);
    // The scene reads back from the env's full state.
    let mut env = push_env(2, 1);
    env.reset(None);
    for _ in 0..5 {
        assert_eq!(Scene::from_state(&env.state()), Some(*env.scene()));
        env.step(&[1.0, -1.0]).unwrap();
    }
    assert_eq!(Scene::from_state(&[0.0, 0.0, 0.1]), None);
}

#[test]
fn yield_threshold_is_about_0_027() {
    assert!((bumps::YIELD_TORQUE - 0.02744).abs() < 1e-5);
    for (s, moves) in [(0.0270, false), (0.0274, false), (0.0275, true), (0.0280, true)] {
        let mut sc = scene(0.0, [0.1, 0.3], s);
        sc.do_move(0.09); // contact at 0.0775, then 12.5 mm of pushing or gliding
        assert_eq!(sc.bumps[0] != 0.1, moves, "stiffness {s}");
        assert_eq!(sc.phi != 0.0, !moves, "stiffness {s}");
    }
    // The action a1 maps onto [0.007, 0.047]; a1 ≥ 0.03 pushes.
    assert_eq!(bumps::stiffness(-1.0), 0.007);
    assert_eq!(bumps::stiffness(1.0), 0.047);
    assert!(bumps::stiffness(0.03) > bumps::YIELD_TORQUE && bumps::stiffness(0.0) < bumps::YIELD_TORQUE);
}

fn push_env(case: u8, seed: u64) -> bumps::PushRBump {
    let spec = registry().iter().find(|s| s.id == "push-r-bump").unwrap();
    let mut env = bumps::PushRBump::new(spec, seed);
    env.force_case(Some(case));
    env
}

#[test]
fn push_r_bump_rewards_and_terminations() {
    // Case 2: the finger starts between the bumps. A stiff push right moves bump 2 right: +1.
    let mut env = push_env(2, 1);
    env.reset(None);
    let b2 = env.state()[3];
    let mut last = None;
    for _ in 0..10 {
        let st = env.step(&[1.0, 1.0]).unwrap();
        last = Some(st.clone());
        if st.terminated {
            break;
        }
        assert_eq!(st.reward, 0.0);
        assert_eq!(st.info.success, Some(false));
    }
    let st = last.unwrap();
    assert!(st.terminated && !st.truncated);
    assert_eq!(st.reward, 1.0);
    assert_eq!(st.info.success, Some(true));
    let s = env.state();
    assert!(s[3] - b2 > 0.01 && st.obs[0] < s[3]);

    // Case 2, stiff push left moves bump 1: −1.
    let mut env = push_env(2, 1);
    env.reset(None);
    let mut st = env.step(&[-1.0, 1.0]).unwrap();
    while !st.terminated {
        st = env.step(&[-1.0, 1.0]).unwrap();
    }
    assert_eq!(st.reward, -1.0);
    assert_eq!(st.info.success, Some(false));

    // Case 3, a soft finger gliding right over both bumps moves nothing and ends at the y limit.
    let mut env = push_env(3, 2);
    env.reset(None);
    let b = [env.state()[2], env.state()[3]];
    let mut steps = 0;
    loop {
        let st = env.step(&[1.0, -1.0]).unwrap();
        steps += 1;
        if st.terminated {
            assert_eq!(st.reward, 0.0);
            assert!(st.obs[0] >= 0.38, "{:?}", st.obs);
            assert!(!st.truncated);
            break;
        }
        assert!(steps < 20);
    }
    assert_eq!([env.state()[2], env.state()[3]], b);

    // Pushing bump 2 left (from its right side) is −1 too: case 1, stiff push left.
    let mut env = push_env(1, 3);
    env.reset(None);
    let mut st = env.step(&[-1.0, 1.0]).unwrap();
    while !st.terminated {
        st = env.step(&[-1.0, 1.0]).unwrap();
    }
    assert_eq!(st.reward, -1.0);
    assert!(env.state()[3] < env.state()[5] - 0.001);
}

#[test]
fn initial_states_are_pinned() {
    // These resets use only uniform draws and IEEE arithmetic (no libm), so they are exactly the
    // same on every machine; a change here means every seeded experiment changes.
    let state = |id: &str| {
        let mut e = make(id, 2024).unwrap();
        e.reset(None);
        e.state()
    };
    assert_eq!(state("pendulum"), [0.15350790233417122, -0.41018882106625365, 0.0]);
    assert_eq!(
        state("push-r-bump"),
        [
            -0.004700624006621669,
            0.0,
            -0.09230566463198762,
            0.06461307494636206,
            -0.09230566463198762,
            0.06461307494636206,
            2.0,
            0.007
        ]
    );
    assert_eq!(
        &state("reacher")[..4],
        [0.004886308292030253, -0.04101888210662537, 0.0024819021452474055, 0.003082988340712544]
    );
}
