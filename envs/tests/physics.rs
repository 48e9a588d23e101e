//! Physics: energy conservation, integrator order, the soft limits, model constants.
//! Every threshold below is set from a measured value, written next to it
//! (measured on x86_64 with the release profile; the numbers are deterministic).

use rocp_envs::cartpole::{self, capsule_inertia, Params};
use rocp_envs::pendulum;
use rocp_envs::reacher::{self, ArmParams};
use rocp_envs::{make, Rng};

#[test]
fn model_constants_match_the_spec_addendum() {
    let p = Params::default();
    let i_com = capsule_inertia(0.1, 0.045, 1.0);
    assert!((i_com - 0.0094246).abs() < 1e-7, "I_com = {i_com}");
    assert!((p.i_hinge - 0.0344246).abs() < 1e-7, "I_hinge = {}", p.i_hinge);
    let inv0 = p.limit.unwrap().invweight0;
    assert!((inv0 - 0.97335).abs() < 1e-5, "invweight0 = {inv0}");
    let a = ArmParams::default();
    assert!((a.link_mass - 0.035605).abs() < 1e-6, "{}", a.link_mass);
    assert!((a.link_inertia - 3.918e-5).abs() < 1e-8, "{}", a.link_inertia);
    assert!((a.tip_mass - 0.0041888).abs() < 1e-7, "{}", a.tip_mass);
    // Joint-space inertia without the armature, arm straight: ~1.15e-3 and ~1.8e-4 (spec §1.3).
    let (m11, _, m22) = a.mass_matrix(0.0);
    assert!(((m11 - 1.0) - 1.153e-3).abs() < 1e-5, "M11 - armature = {}", m11 - 1.0);
    assert!(((m22 - 1.0) - 1.790e-4).abs() < 1e-6, "M22 - armature = {}", m22 - 1.0);
}

#[test]
fn pendulum_step_matches_gym_formula() {
    // One hand-computed gym step: th=1, thdot=0.5, u=1.5.
    let (th, thdot) = pendulum::step_dynamics(1.0, 0.5, 1.5, 0.05, true);
    let nthdot = 0.5 + (15.0 * 1f64.sin() + 3.0 * 1.5) * 0.05;
    assert_eq!(thdot, nthdot);
    assert_eq!(th, 1.0 + nthdot * 0.05);
    // The velocity clip comes after the position update (uses the unclipped velocity).
    let (th, thdot) = pendulum::step_dynamics(0.0, 7.9, 2.0, 0.05, true);
    assert_eq!(thdot, 8.0);
    assert_eq!(th, (7.9 + 6.0 * 0.05) * 0.05);
    // Reward on the pre-step state, angle normalised.
    let r = pendulum::reward(2.0 * std::f64::consts::PI + 0.5, 1.0, 2.0);
    assert!((r - -(0.25 + 0.1 + 0.004)).abs() < 1e-12);
}

/// Max |E − E0| and the drift (mean of the last tenth minus mean of the first tenth) of the
/// unforced, unclipped pendulum over `t_end` seconds.
fn pendulum_energy_error(dt: f64, t_end: f64) -> (f64, f64) {
    let (mut th, mut thd) = (std::f64::consts::PI, 3.0); // hanging, swinging (|θ̇| ≤ 3 < 8)
    let e0 = pendulum::energy(th, thd);
    let n = (t_end / dt).round() as usize;
    let mut max_err: f64 = 0.0;
    let (mut first, mut last) = (0.0, 0.0);
    for k in 0..n {
        let s = pendulum::step_dynamics(th, thd, 0.0, dt, false);
        th = s.0;
        thd = s.1;
        let e = pendulum::energy(th, thd) - e0;
        max_err = max_err.max(e.abs());
        if k < n / 10 {
            first += e;
        }
        if k >= n - n / 10 {
            last += e;
        }
    }
    (max_err, (last - first) / (n / 10) as f64)
}

#[test]
fn pendulum_energy_is_conserved_to_first_order() {
    // gym's semi-implicit (symplectic) Euler: the energy error is bounded, O(dt), no drift.
    let (e1, d1) = pendulum_energy_error(0.05, 1000.0);
    let (e2, d2) = pendulum_energy_error(0.025, 1000.0);
    let e0 = pendulum::energy(std::f64::consts::PI, 3.0).abs(); // 10.5
                                                                // Measured: max error 0.464 (4.4% of |E0|) at dt = 0.05, 0.220 at dt = 0.025 (ratio 2.11);
                                                                // drift over 1000 s: 2.5e-5 and 3.4e-5.
    assert!(e1 / e0 < 0.05, "relative energy error {}", e1 / e0);
    let ratio = e1 / e2;
    assert!((1.8..2.2).contains(&ratio), "halving dt should halve the error: {ratio}");
    assert!(d1.abs() < 0.01 && d2.abs() < 0.01, "energy drift {d1} {d2}");
}

#[test]
fn cartpole_energy_is_conserved_by_rk4() {
    let p = Params::conservative();
    // A large swing (pole from 2.5 rad, cart moving): 100 s = 10 000 RK4 steps of 0.01 s.
    let mut s = [0.0, 2.5, 0.5, 0.0];
    let e0 = p.energy(&s);
    let mut max_err: f64 = 0.0;
    for _ in 0..10_000 {
        p.rk4(&mut s, 0.0, cartpole::DT);
        max_err = max_err.max((p.energy(&s) - e0).abs());
    }
    let scale = 2.0 * p.pole_mass * p.com * p.gravity; // 0.981 J, the swing's energy range
                                                       // Measured: max |ΔE| = 4.1e-8 J over 100 s (relative 4.2e-8).
    assert!(max_err / scale < 1e-7, "relative energy error {}", max_err / scale);
}

#[test]
fn reacher_energy_is_conserved_by_rk4() {
    let p = ArmParams::conservative();
    let mut s = [0.3, -1.0, 20.0, -15.0];
    let e0 = p.energy(&s);
    let mut max_err: f64 = 0.0;
    for _ in 0..10_000 {
        p.rk4(&mut s, &[0.0, 0.0], reacher::DT);
        max_err = max_err.max((p.energy(&s) - e0).abs());
    }
    // Measured: relative error 2.8e-11 over 100 s at ~20 rad/s.
    assert!(max_err / e0 < 1e-8, "relative energy error {}", max_err / e0);
}

/// Error at t = 2 s against a reference with dt/64, for dt, dt/2, dt/4.
fn order_ratios(f: impl Fn(f64, usize) -> [f64; 4], dt: f64) -> (f64, f64) {
    let t_end = 2.0;
    let n = (t_end / dt).round() as usize;
    let reference = f(dt / 64.0, n * 64);
    let err = |k: usize| {
        let s = f(dt / k as f64, n * k);
        (0..4).map(|i| (s[i] - reference[i]).powi(2)).sum::<f64>().sqrt()
    };
    let (e1, e2, e4) = (err(1), err(2), err(4));
    (e1 / e2, e2 / e4)
}

#[test]
fn cartpole_rk4_is_fourth_order() {
    // The full dm_control model (damping included), a swing that stays inside the slider range.
    let p = Params::default();
    let run = |dt: f64, n: usize| {
        let mut s = [0.0, 2.0, 0.1, 1.0];
        for _ in 0..n {
            p.rk4(&mut s, 0.05, dt);
        }
        assert!(s[0].abs() < 1.8);
        s
    };
    let (r1, r2) = order_ratios(run, 0.02);
    // Measured: 15.88 and 15.94 (2^4 = 16).
    assert!((14.0..18.5).contains(&r1) && (14.0..18.5).contains(&r2), "{r1} {r2}");
}

#[test]
fn reacher_rk4_is_fourth_order() {
    let p = ArmParams::default();
    let run = |dt: f64, n: usize| {
        let mut s = [0.0, 0.5, 0.0, 0.0];
        for _ in 0..n {
            p.rk4(&mut s, &[0.004, -0.003], dt);
        }
        assert!(s[1].abs() < 3.0);
        s
    };
    let (r1, r2) = order_ratios(run, 0.02);
    // Measured: 16.13 and 16.07.
    assert!((14.0..18.5).contains(&r1) && (14.0..18.5).contains(&r2), "{r1} {r2}");
}

#[test]
fn slider_limit_holds_the_cart_near_1_8() {
    let p = Params::default();
    for u in [1.0, -1.0] {
        // Full force towards one side for 20 s.
        let mut s = [0.0, 0.0, 0.0, 0.0];
        let mut max_over: f64 = 0.0;
        for _ in 0..2000 {
            p.rk4(&mut s, u, cartpole::DT);
            max_over = max_over.max(s[0].abs() - 1.8);
        }
        // Measured: peak overshoot 0.156 m (the cart arrives at full speed after 1.8 m of full
        // force), then it rests 4.1 mm beyond the limit (the soft constraint's steady state is
        // ~3 mm; the swinging pole still shakes the cart).
        assert!(max_over > 0.0 && max_over < 0.2, "u={u}: overshoot {max_over}");
        let rest = s[0].abs() - 1.8;
        assert!(rest > 0.0 && rest < 0.01, "u={u}: rest violation {rest}");
    }
    // Random actions through the env: the cart reaches the limit and overshoots by at most
    // about 0.13 m (the spec's MuJoCo measurement).
    let mut env = make("cartpole-swingup", 7).unwrap();
    let mut rng = Rng::new(99);
    let mut max_abs: f64 = 0.0;
    let mut episodes_at_limit = 0usize;
    for ep in 0..50 {
        env.reset(Some(ep));
        let mut hit = false;
        loop {
            // i.i.d. uniform random force.
            let a = rng.uniform_range(-1.0, 1.0);
            let st = env.step(&[a]).unwrap();
            let x = env.state()[0];
            max_abs = max_abs.max(x.abs());
            hit |= x.abs() > 1.8;
            if st.truncated {
                break;
            }
        }
        episodes_at_limit += hit as usize;
    }
    // Measured with i.i.d. uniform actions: max |x| = 1.907 (overshoot 0.107 m), the limit is
    // reached in 49 of 50 episodes (the spec: "almost every episode, up to about 0.13 m").
    assert!(max_abs > 1.8 && max_abs < 1.8 + 0.15, "max |x| = {max_abs}");
    assert!(episodes_at_limit >= 40, "limit reached in {episodes_at_limit}/50 episodes");
}

#[test]
fn reacher_joint1_limit_holds_near_3_rad() {
    let mut env = make("reacher", 3).unwrap();
    let mut rng = Rng::new(5);
    let mut max_q2: f64 = 0.0;
    let mut max_qd: f64 = 0.0;
    for ep in 0..100 {
        env.reset(Some(ep));
        loop {
            let a = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)];
            let st = env.step(&a).unwrap();
            let s = env.state();
            max_q2 = max_q2.max(s[1].abs());
            max_qd = max_qd.max(s[2].abs().max(s[3].abs()));
            if st.truncated {
                break;
            }
        }
    }
    // Measured: max |q2| = 3.159 rad (0.16 rad into the soft limit at full speed), joint speeds up
    // to 30 rad/s (the spec reports ~27 rad/s under random actions).
    assert!(max_q2 > 3.0 && max_q2 < 3.25, "max |q2| = {max_q2}");
    assert!(max_qd > 10.0 && max_qd < 40.0, "max joint speed {max_qd}");
}

#[test]
fn cartpole_reward_matches_dm_control() {
    // Upright, centred, still, no control: 1 per physics step.
    assert_eq!(cartpole::reward(&[0.0, 0.0, 0.0, 0.0], 0.0), 1.0);
    // x = 2 (the margin): centered = (1 + 0.1)/2; θ̇ = 5: small_velocity = (1 + 0.1)/2;
    // u = 1: small_control = 4/5; hanging: upright = 0.
    let r = cartpole::reward(&[2.0, 0.0, 0.0, 5.0], 1.0);
    assert!((r - 0.55 * 0.55 * 0.8).abs() < 1e-12, "{r}");
    assert_eq!(cartpole::reward(&[0.0, std::f64::consts::PI, 0.0, 0.0], 0.0), 0.0);
}
