//! The Morris water maze of the reference's `water_maze_simple.py` (reference-spec §1.4):
//! `watermaze` (the paper's POMDP, `[x, y, inside]`) and `watermaze-mdp` (`[x, y, inside, cx, cy]`).
//!
//! World: disc of radius 1 at the origin. Platform: disc of radius 0.3 centred at radius 0.7,
//! angle φ ~ U(0, 2π) drawn once per episode. Action: a 2-D acceleration, a ∈ [−1,1]² becomes
//! 0.03·a. Step: `v ← clip(v + a, −0.1, 0.1)` per component, `p ← p + v`; if `‖p‖ ≥ 1` the move is
//! undone and `v = 0`. Reward 1 when `‖p − c‖ < 0.3` (then `inside = 1` and the platform counter
//! increments), else 0 and `inside = 0`. On a rewarded step where the counter is a positive
//! multiple of 5 the agent is teleported to the origin with zero velocity and the counter is reset;
//! the counter counts **cumulative** platform steps since the last teleport (not consecutive ones,
//! spec §6.8, kept for fidelity); the teleport step's observation shows p = (0, 0) with inside = 1,
//! and `info.final_pos` holds the pre-teleport position. Reset: p = v = 0, inside = 0. Never
//! terminates; truncates at 200 steps.
//!
//! Full state: `[x, y, vx, vy, cx, cy, inside, platform_steps]`.

use crate::{check_obs, parse_action, reseed, Clock, Env, EnvError, EnvSpec, Info, Rng, StepOut};

pub const WORLD_RADIUS: f64 = 1.0;
pub const PLATFORM_RADIUS: f64 = 0.3;
pub const PLATFORM_DISTANCE: f64 = 0.7;
pub const MAX_ACCEL: f64 = 0.03;
pub const MAX_VEL: f64 = 0.1;
pub const TELEPORT_EVERY: u32 = 5;

/// The water-maze env.
pub struct WaterMaze {
    spec: &'static EnvSpec,
    mdp: bool,
    rng: Rng,
    clock: Clock,
    p: [f64; 2],
    v: [f64; 2],
    c: [f64; 2],
    inside: f64,
    count: u32,
    fixed_angle: Option<f64>,
}

impl WaterMaze {
    pub fn new(spec: &'static EnvSpec, mdp: bool, seed: u64) -> Self {
        WaterMaze {
            spec,
            mdp,
            rng: Rng::new(seed),
            clock: Clock::new(spec.max_steps),
            p: [0.0; 2],
            v: [0.0; 2],
            c: [PLATFORM_DISTANCE, 0.0],
            inside: 0.0,
            count: 0,
            fixed_angle: None,
        }
    }

    /// Fix the platform angle of later resets (the reference's `set_platform` hook; `None`: drawn
    /// uniformly). The RNG draw still happens, so the stream position does not depend on it.
    pub fn set_platform(&mut self, angle: Option<f64>) {
        self.fixed_angle = angle;
    }

    /// The platform centre of the current episode.
    pub fn platform(&self) -> [f64; 2] {
        self.c
    }

    #[inline]
    fn write_obs(&self, obs: &mut [f64]) {
        obs[0] = self.p[0];
        obs[1] = self.p[1];
        obs[2] = self.inside;
        if self.mdp {
            obs[3] = self.c[0];
            obs[4] = self.c[1];
        }
    }
}

impl Env for WaterMaze {
    fn spec(&self) -> &EnvSpec {
        self.spec
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError> {
        check_obs(self.spec, obs)?;
        reseed(&mut self.rng, seed);
        let drawn = std::f64::consts::TAU * self.rng.uniform();
        let phi = self.fixed_angle.unwrap_or(drawn);
        let (s, c) = phi.sin_cos();
        self.c = [PLATFORM_DISTANCE * c, PLATFORM_DISTANCE * s];
        self.p = [0.0; 2];
        self.v = [0.0; 2];
        self.inside = 0.0;
        self.count = 0;
        self.clock.reset();
        self.write_obs(obs);
        Ok(())
    }

    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError> {
        let a = parse_action::<2>(self.spec.id, action)?;
        check_obs(self.spec, obs)?;
        self.clock.begin(self.spec.id)?;
        let prev = self.p;
        for ((v, p), a) in self.v.iter_mut().zip(self.p.iter_mut()).zip(a) {
            *v = (*v + MAX_ACCEL * a).clamp(-MAX_VEL, MAX_VEL);
            *p += *v;
        }
        if (self.p[0] * self.p[0] + self.p[1] * self.p[1]).sqrt() >= WORLD_RADIUS {
            self.p = prev;
            self.v = [0.0; 2];
        }
        let (dx, dy) = (self.p[0] - self.c[0], self.p[1] - self.c[1]);
        let mut reward = 0.0;
        self.inside = 0.0;
        if (dx * dx + dy * dy).sqrt() < PLATFORM_RADIUS {
            self.count += 1;
            self.inside = 1.0;
            reward = 1.0;
        }
        let mut info = Info::default();
        if reward == 1.0 && self.count.is_multiple_of(TELEPORT_EVERY) {
            info.final_pos = Some(self.p);
            self.p = [0.0; 2];
            self.v = [0.0; 2];
            self.count = 0;
        }
        self.write_obs(obs);
        let truncated = self.clock.end(false);
        Ok(StepOut { reward, terminated: false, truncated, info })
    }

    fn state(&self) -> Vec<f64> {
        vec![self.p[0], self.p[1], self.v[0], self.v[1], self.c[0], self.c[1], self.inside, self.count as f64]
    }

    fn state_names(&self) -> &'static [&'static str] {
        &["x", "y", "vx", "vy", "cx", "cy", "inside", "platform_steps"]
    }

    fn elapsed_steps(&self) -> usize {
        self.clock.t
    }
}

/// Search-then-return from observations only.
///
/// Search: accelerate out to radius 0.7 and circle the arena along it (the platform centre lies on
/// that circle, so the path must cross the platform). On the first step on the platform, remember
/// the platform centre estimate `0.7·p/‖p‖` and brake to collect the 5 platform steps; after every
/// teleport, fly straight back to the remembered estimate with a braking PD law. With the platform
/// centre visible (`watermaze-mdp`), it goes straight there from the start.
#[derive(Clone, Debug, Default)]
pub struct WaterMazeSearch {
    target: Option<[f64; 2]>,
    prev: Option<[f64; 2]>,
}

impl WaterMazeSearch {
    pub fn reset(&mut self) {
        self.target = None;
        self.prev = None;
    }

    pub fn action(&mut self, obs: &[f64]) -> [f64; 2] {
        let p = [obs[0], obs[1]];
        // Velocity from consecutive positions (reset to 0 by a teleport or at the wall).
        let v = match self.prev {
            Some(q) if !(p[0] == 0.0 && p[1] == 0.0) => [p[0] - q[0], p[1] - q[1]],
            _ => [0.0, 0.0],
        };
        self.prev = Some(p);
        if obs.len() >= 5 {
            self.target = Some([obs[3], obs[4]]);
        }
        if obs[2] > 0.5 && self.target.is_none() {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt().max(1e-9);
            self.target = Some([PLATFORM_DISTANCE * p[0] / r, PLATFORM_DISTANCE * p[1] / r]);
        }
        let desired_v = match self.target {
            Some(t) => {
                if obs[2] > 0.5 {
                    // On the platform: stop (stay on it).
                    [0.0, 0.0]
                } else {
                    // Fly towards the target with speed limited by the braking distance.
                    let d = [t[0] - p[0], t[1] - p[1]];
                    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
                    let speed = (2.0 * MAX_ACCEL * 0.8 * dist).sqrt().min(MAX_VEL);
                    [speed * d[0] / dist, speed * d[1] / dist]
                }
            }
            None => {
                // Search along the circle of radius 0.7, counter-clockwise.
                let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
                if r < 1e-9 {
                    [MAX_VEL, 0.0]
                } else {
                    let radial = [p[0] / r, p[1] / r];
                    let tangent = [-radial[1], radial[0]];
                    let dr = PLATFORM_DISTANCE - r;
                    let vr = (2.0 * dr).clamp(-1.0, 1.0) * MAX_VEL;
                    let vt = if r > 0.4 { MAX_VEL } else { 0.0 };
                    [vr * radial[0] + vt * tangent[0], vr * radial[1] + vt * tangent[1]]
                }
            }
        };
        [((desired_v[0] - v[0]) / MAX_ACCEL).clamp(-1.0, 1.0), ((desired_v[1] - v[1]) / MAX_ACCEL).clamp(-1.0, 1.0)]
    }
}
