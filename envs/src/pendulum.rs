//! gym `Pendulum-v0` (reference-spec §1.1), the paper's "pendulum".
//!
//! θ = 0 is upright. g = 10, m = 1, l = 1, dt = 0.05, |θ̇| ≤ 8, |u| ≤ 2 (agent action a ∈ [-1,1]
//! becomes u = 2a). One semi-implicit Euler step per agent step:
//! `θ̇' = θ̇ + (3g/(2l)·sin θ + 3/(m l²)·u)·dt`, `θ' = θ + θ̇'·dt` (unclipped θ̇'), then θ̇' is clipped
//! to ±8. Reward `−(norm(θ)² + 0.1·θ̇² + 0.001·u²)` on the **pre-step** state, in [−16.2736, 0].
//! Initial state θ ~ U(−π, π), θ̇ ~ U(−1, 1). Never terminates; truncates at 200 steps.
//!
//! Observations: full `[cos θ, sin θ, θ̇]`; `-p` `[cos θ, sin θ]`; `-v` `[θ̇, u_prev]` with u_prev the
//! previous torque in env units [−2, 2] (0 at reset), as the reference's `PendulumVA`.
//! Full state: `[θ, θ̇, u_prev]`.

use crate::{check_obs, parse_action, reseed, Clock, Env, EnvError, EnvSpec, Info, Rng, StepOut, Variant};
use std::f64::consts::PI;

pub const G: f64 = 10.0;
pub const MASS: f64 = 1.0;
pub const LENGTH: f64 = 1.0;
pub const DT: f64 = 0.05;
pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
/// Most negative per-step reward: π² + 0.1·8² + 0.001·2².
pub const MIN_REWARD: f64 = -(PI * PI + 0.1 * 64.0 + 0.001 * 4.0);

/// `((x + π) mod 2π) − π`, as gym.
#[inline]
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// gym's dynamics with a free time step and optional velocity clip (for the integrator tests).
#[inline]
pub fn step_dynamics(th: f64, thdot: f64, u: f64, dt: f64, clip_speed: bool) -> (f64, f64) {
    let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
    let new_thdot = thdot + (3.0 * G / (2.0 * LENGTH) * th.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u) * dt;
    let new_th = th + new_thdot * dt;
    let new_thdot = if clip_speed { new_thdot.clamp(-MAX_SPEED, MAX_SPEED) } else { new_thdot };
    (new_th, new_thdot)
}

/// Energy of the unforced system per unit `m l²/3` (conserved by the continuous dynamics):
/// `½θ̇² + (3g/2l)·cos θ`.
#[inline]
pub fn energy(th: f64, thdot: f64) -> f64 {
    0.5 * thdot * thdot + 1.5 * G / LENGTH * th.cos()
}

/// Reward of torque `u` (env units) in state (θ, θ̇).
#[inline]
pub fn reward(th: f64, thdot: f64, u: f64) -> f64 {
    let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
    let a = angle_normalize(th);
    -(a * a + 0.1 * thdot * thdot + 0.001 * u * u)
}

/// The pendulum env (`pendulum`, `pendulum-p`, `pendulum-v`).
pub struct Pendulum {
    spec: &'static EnvSpec,
    variant: Variant,
    rng: Rng,
    clock: Clock,
    pub(crate) th: f64,
    pub(crate) thdot: f64,
    u_prev: f64,
}

impl Pendulum {
    pub fn new(spec: &'static EnvSpec, variant: Variant, seed: u64) -> Self {
        Pendulum {
            spec,
            variant,
            rng: Rng::new(seed),
            clock: Clock::new(spec.max_steps),
            th: 0.0,
            thdot: 0.0,
            u_prev: 0.0,
        }
    }

    #[inline]
    fn write_obs(&self, obs: &mut [f64]) {
        match self.variant {
            Variant::Full => {
                obs[0] = self.th.cos();
                obs[1] = self.th.sin();
                obs[2] = self.thdot;
            }
            Variant::P => {
                obs[0] = self.th.cos();
                obs[1] = self.th.sin();
            }
            Variant::V => {
                obs[0] = self.thdot;
                obs[1] = self.u_prev;
            }
        }
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        self.spec
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError> {
        check_obs(self.spec, obs)?;
        reseed(&mut self.rng, seed);
        self.th = self.rng.uniform_range(-PI, PI);
        self.thdot = self.rng.uniform_range(-1.0, 1.0);
        self.u_prev = 0.0;
        self.clock.reset();
        self.write_obs(obs);
        Ok(())
    }

    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError> {
        let [a] = parse_action::<1>(self.spec.id, action)?;
        check_obs(self.spec, obs)?;
        self.clock.begin(self.spec.id)?;
        let u = MAX_TORQUE * a;
        let r = reward(self.th, self.thdot, u);
        let (th, thdot) = step_dynamics(self.th, self.thdot, u, DT, true);
        self.th = th;
        self.thdot = thdot;
        self.u_prev = u;
        self.write_obs(obs);
        let truncated = self.clock.end(false);
        Ok(StepOut { reward: r, terminated: false, truncated, info: Info::default() })
    }

    fn state(&self) -> Vec<f64> {
        vec![self.th, self.thdot, self.u_prev]
    }

    fn state_names(&self) -> &'static [&'static str] {
        &["theta", "theta_dot", "u_prev"]
    }

    fn elapsed_steps(&self) -> usize {
        self.clock.t
    }
}

/// Energy-pumping swing-up with a linear (LQR-like) catch near the top.
///
/// Far from upright: bang-bang energy pumping `u = 2·sign(θ̇·(E* − E))` towards the upright energy
/// `E* = 3g/(2l)` (exactly the energy of rest at the top); near upright (|θ| small and energy
/// close): `u = −(k_θ·θ + k_ω·θ̇)` saturated at ±2. Uses the full state `[θ, θ̇, ...]`.
#[derive(Clone, Debug)]
pub struct PendulumSwingUp {
    pub k_theta: f64,
    pub k_omega: f64,
    /// Switch to the linear catch when |θ| < `catch_angle` (rad).
    pub catch_angle: f64,
}

impl Default for PendulumSwingUp {
    fn default() -> Self {
        // (k_θ, k_ω): the discrete LQR gain of the semi-implicit Euler step linearised at the top
        // with the reward's own weights Q = diag(1, 0.1), R = 0.001 (u in N·m). The catch angle
        // 0.5 rad was chosen by a grid search (0.4–0.5 give the same return, 1.0 is worse).
        PendulumSwingUp { k_theta: 19.69, k_omega: 5.26, catch_angle: 0.5 }
    }
}

impl PendulumSwingUp {
    /// Agent action in [-1, 1] for state (θ, θ̇).
    pub fn action(&self, th: f64, thdot: f64) -> f64 {
        let a = angle_normalize(th);
        let e_target = 1.5 * G / LENGTH;
        let e = energy(th, thdot);
        let u = if a.abs() < self.catch_angle {
            -(self.k_theta * a + self.k_omega * thdot)
        } else {
            let s = thdot * (e_target - e);
            if thdot == 0.0 {
                MAX_TORQUE
            } else {
                MAX_TORQUE * s.signum()
            }
        };
        (u / MAX_TORQUE).clamp(-1.0, 1.0)
    }
}
