//! gym MuJoCo reacher (reference-spec §1.3 and Addendum): `reacher` (goal always visible, the
//! reference's `reacher-mdp-v0`, 11 dims) and `reacher-pomdp` (the paper's, "you only peek once",
//! 13 dims).
//!
//! Two-link planar arm in the horizontal plane: links are capsules of length 0.1 and radius 0.01 at
//! density 1000 (0.035605 kg, I_zz = 3.918e-5 about the centre), the fingertip a sphere of radius
//! 0.01 (0.0041888 kg) 0.11 along link 2. Armature 1 and damping 1 on both joints, motors with
//! gear 200 (τ = 200a), joint 0 unlimited, joint 1 limited to ±3 rad with MuJoCo's soft limit
//! (solref 0.02/1, default solimp). `M(q)q̈ + C(q,q̇)q̇ = 200a − q̇ + τ_limit`, RK4 at 0.01 s, 2
//! substeps (0.02 s) per agent step.
//!
//! Reward `−‖fingertip − target‖ − Σaᵢ²`, computed **before** the step (from the state that came
//! with the previous observation), in [−2.41, 0]. Never terminates; truncates at 50 steps.
//! Initial state: arm angles U(−0.1, 0.1), arm velocities U(−0.005, 0.005), goal uniform in
//! [−0.2, 0.2]² rejected until ‖g‖ < 0.2 (the target is a fixed point).
//!
//! Observation (indices): 0–1 cos θ1, cos θ2; 2–3 sin θ1, sin θ2; 4–5 target x, y; 6–7 θ̇1, θ̇2;
//! 8–10 fingertip − target (z always 0); for `reacher-pomdp` also 11–12, the reference's "last
//! action" that is always zero (kept for fidelity, spec §6.5). In `reacher-pomdp` every
//! observation returned by `step` has indices 4, 5, 8, 9, 10 set to 0: only the reset observation
//! shows the goal. The fingertip vector uses the **current** kinematics (spec §6.11 / Addendum).
//!
//! Full state: `[θ1, θ2, θ̇1, θ̇2, target_x, target_y]`.

use crate::soft_limit::{SoftLimit, DEFAULT_SOLIMP};
use crate::{check_obs, parse_action, reseed, Clock, Env, EnvError, EnvSpec, Info, Rng, StepOut};
use std::f64::consts::PI;

pub const DT: f64 = 0.01;
pub const FRAME_SKIP: usize = 2;
pub const LINK1: f64 = 0.1;
pub const TIP_DIST: f64 = 0.11;
pub const GEAR: f64 = 200.0;
pub const JOINT1_LIMIT: f64 = 3.0;

/// Arm parameters (gym reacher.xml by default).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmParams {
    pub link_mass: f64,
    /// Link inertia about its centre (z axis).
    pub link_inertia: f64,
    /// Joint to link centre of mass.
    pub link_com: f64,
    pub tip_mass: f64,
    pub tip_inertia: f64,
    pub armature: f64,
    pub damping: f64,
    pub gear: f64,
    pub limit: Option<SoftLimit>,
}

impl Default for ArmParams {
    fn default() -> Self {
        let rho = 1000.0;
        let (r, len) = (0.01, 0.1);
        let vc = PI * r * r * len;
        let vs = 4.0 / 3.0 * PI * r * r * r;
        let link_mass = rho * (vc + vs);
        let link_inertia = crate::cartpole::capsule_inertia(link_mass, r, len);
        let tip_mass = rho * vs;
        let tip_inertia = 0.4 * tip_mass * r * r;
        let mut p = ArmParams {
            link_mass,
            link_inertia,
            link_com: 0.05,
            tip_mass,
            tip_inertia,
            armature: 1.0,
            damping: 1.0,
            gear: GEAR,
            limit: None,
        };
        let (m11, m12, m22) = p.mass_matrix(0.0);
        let invweight0 = m11 / (m11 * m22 - m12 * m12);
        p.limit = Some(SoftLimit {
            lower: -JOINT1_LIMIT,
            upper: JOINT1_LIMIT,
            timeconst: 0.02,
            dampratio: 1.0,
            solimp: DEFAULT_SOLIMP,
            invweight0,
        });
        p
    }
}

impl ArmParams {
    /// No damping, no limit, no armature (the tests' conservative arm keeps the armature: it is
    /// inertia, not dissipation).
    pub fn conservative() -> Self {
        ArmParams { damping: 0.0, limit: None, ..ArmParams::default() }
    }

    /// Joint-space inertia `(M11, M12, M22)` at elbow angle `q2`, armature included.
    #[inline]
    pub fn mass_matrix(&self, q2: f64) -> (f64, f64, f64) {
        let c2 = q2.cos();
        self.mass_matrix_cos(c2)
    }

    #[inline]
    fn mass_matrix_cos(&self, c2: f64) -> (f64, f64, f64) {
        let (m, i, c) = (self.link_mass, self.link_inertia, self.link_com);
        let (mt, it, ct) = (self.tip_mass, self.tip_inertia, TIP_DIST);
        let l1 = LINK1;
        let m22 = i + m * c * c + it + mt * ct * ct;
        let m12 = m22 + (m * c + mt * ct) * l1 * c2;
        let m11 = i + m * c * c + m22 + (m + mt) * l1 * l1 + 2.0 * (m * c + mt * ct) * l1 * c2;
        (m11 + self.armature, m12, m22 + self.armature)
    }

    /// Joint accelerations at state `[q1, q2, q̇1, q̇2]` under actions `a` (clipped).
    #[inline]
    pub fn accel(&self, s: &[f64; 4], a: &[f64; 2]) -> [f64; 2] {
        let (s2, c2) = s[1].sin_cos();
        let (m11, m12, m22) = self.mass_matrix_cos(c2);
        let h = (self.link_mass * self.link_com + self.tip_mass * TIP_DIST) * LINK1 * s2;
        let (qd1, qd2) = (s[2], s[3]);
        let t1 = self.gear * a[0] - self.damping * qd1 + h * (2.0 * qd1 * qd2 + qd2 * qd2);
        let t2 = self.gear * a[1] - self.damping * qd2 - h * qd1 * qd1;
        let det = m11 * m22 - m12 * m12;
        let mut q1dd = (m22 * t1 - m12 * t2) / det;
        let mut q2dd = (m11 * t2 - m12 * t1) / det;
        if let Some(lim) = &self.limit {
            let a_inv = m11 / det;
            let f = lim.force(s[1], qd2, q2dd, a_inv);
            if f != 0.0 {
                q1dd += -m12 / det * f;
                q2dd += m11 / det * f;
            }
        }
        [q1dd, q2dd]
    }

    /// One RK4 step of length `dt`.
    #[inline]
    pub fn rk4(&self, s: &mut [f64; 4], a: &[f64; 2], dt: f64) {
        crate::rk4::rk4_2dof(s, dt, |x| self.accel(x, a));
    }

    /// Kinetic energy `½ q̇ᵀ M q̇` (the arm has no potential energy in its plane).
    pub fn energy(&self, s: &[f64; 4]) -> f64 {
        let (m11, m12, m22) = self.mass_matrix(s[1]);
        0.5 * (m11 * s[2] * s[2] + 2.0 * m12 * s[2] * s[3] + m22 * s[3] * s[3])
    }
}

/// Fingertip position for joint angles (q1, q2).
#[inline]
pub fn fingertip(q1: f64, q2: f64) -> [f64; 2] {
    let (s1, c1) = q1.sin_cos();
    let (s12, c12) = (q1 + q2).sin_cos();
    [LINK1 * c1 + TIP_DIST * c12, LINK1 * s1 + TIP_DIST * s12]
}

/// The reacher env (`reacher`, `reacher-pomdp`).
pub struct Reacher {
    spec: &'static EnvSpec,
    pomdp: bool,
    params: ArmParams,
    rng: Rng,
    clock: Clock,
    s: [f64; 4],
    target: [f64; 2],
}

impl Reacher {
    pub fn new(spec: &'static EnvSpec, pomdp: bool, seed: u64) -> Self {
        Reacher {
            spec,
            pomdp,
            params: ArmParams::default(),
            rng: Rng::new(seed),
            clock: Clock::new(spec.max_steps),
            s: [0.0; 4],
            target: [0.0; 2],
        }
    }

    #[inline]
    fn write_obs(&self, obs: &mut [f64], hide_goal: bool) {
        let s = &self.s;
        let (s1, c1) = s[0].sin_cos();
        let (s2, c2) = s[1].sin_cos();
        let tip = fingertip(s[0], s[1]);
        obs[0] = c1;
        obs[1] = c2;
        obs[2] = s1;
        obs[3] = s2;
        obs[4] = self.target[0];
        obs[5] = self.target[1];
        obs[6] = s[2];
        obs[7] = s[3];
        obs[8] = tip[0] - self.target[0];
        obs[9] = tip[1] - self.target[1];
        obs[10] = 0.0;
        if self.pomdp {
            obs[11] = 0.0;
            obs[12] = 0.0;
        }
        if hide_goal {
            for i in [4, 5, 8, 9, 10] {
                obs[i] = 0.0;
            }
        }
    }
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        self.spec
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError> {
        check_obs(self.spec, obs)?;
        reseed(&mut self.rng, seed);
        let r = &mut self.rng;
        let q1 = r.uniform_range(-0.1, 0.1);
        let q2 = r.uniform_range(-0.1, 0.1);
        let goal = loop {
            let g = [r.uniform_range(-0.2, 0.2), r.uniform_range(-0.2, 0.2)];
            if (g[0] * g[0] + g[1] * g[1]).sqrt() < 0.2 {
                break g;
            }
        };
        let qd1 = r.uniform_range(-0.005, 0.005);
        let qd2 = r.uniform_range(-0.005, 0.005);
        self.s = [q1, q2, qd1, qd2];
        self.target = goal;
        self.clock.reset();
        self.write_obs(obs, false);
        Ok(())
    }

    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError> {
        let a = parse_action::<2>(self.spec.id, action)?;
        check_obs(self.spec, obs)?;
        self.clock.begin(self.spec.id)?;
        let tip = fingertip(self.s[0], self.s[1]);
        let (dx, dy) = (tip[0] - self.target[0], tip[1] - self.target[1]);
        let reward = -(dx * dx + dy * dy).sqrt() - (a[0] * a[0] + a[1] * a[1]);
        for _ in 0..FRAME_SKIP {
            self.params.rk4(&mut self.s, &a, DT);
        }
        self.write_obs(obs, self.pomdp);
        let truncated = self.clock.end(false);
        Ok(StepOut { reward, terminated: false, truncated, info: Info::default() })
    }

    fn state(&self) -> Vec<f64> {
        vec![self.s[0], self.s[1], self.s[2], self.s[3], self.target[0], self.target[1]]
    }

    fn state_names(&self) -> &'static [&'static str] {
        &["q1", "q2", "q1_dot", "q2_dot", "target_x", "target_y"]
    }

    fn elapsed_steps(&self) -> usize {
        self.clock.t
    }
}

/// Jacobian-transpose reaching controller: `τ = Jᵀ·k_p·(goal − tip) − k_d·q̇`, action `τ/200`,
/// plus an elbow posture term `k_elbow·(±q2* − q2)` towards the elbow angle that puts the
/// fingertip at the goal's distance (its sign follows the current bend). The posture term only
/// matters where the Jacobian transpose stalls: with the arm straight and the goal along it
/// (`Jᵀe = 0` at a singular pose), which is where every episode starts.
///
/// Works from observations only: the goal is read from the first observation of the episode
/// (indices 4, 5) and remembered, the joint angles and velocities from indices 0–3 and 6–7, so it
/// solves `reacher-pomdp` as well.
#[derive(Clone, Debug)]
pub struct ReacherJacobian {
    pub kp: f64,
    pub kd: f64,
    pub k_elbow: f64,
    /// Shoulder term `k_shoulder·wrap(∠goal − ∠tip)`: turns the arm towards the goal's bearing
    /// (the Jacobian transpose alone folds the elbow first when the goal is behind the arm and
    /// then turns the shoulder with a tiny lever).
    pub k_shoulder: f64,
    /// The task-space error is saturated at this length (m), which keeps the approach speed
    /// bounded so the elbow does not overshoot into its ±3 rad limit.
    pub max_error: f64,
    goal: Option<[f64; 2]>,
}

impl Default for ReacherJacobian {
    fn default() -> Self {
        ReacherJacobian {
            // Grid-searched on 100 seeds: mean return −4.43, final distance median 1.0 mm,
            // 90th percentile 2.1 mm, max 3.4 mm.
            kp: 1000.0,
            kd: 10.0,
            k_elbow: 40.0,
            k_shoulder: 40.0,
            max_error: f64::INFINITY,
            goal: None,
        }
    }
}

impl ReacherJacobian {
    /// Forget the goal (call at every reset).
    pub fn reset(&mut self) {
        self.goal = None;
    }

    pub fn action(&mut self, obs: &[f64]) -> [f64; 2] {
        let goal = *self.goal.get_or_insert([obs[4], obs[5]]);
        let q1 = obs[2].atan2(obs[0]);
        let q2 = obs[3].atan2(obs[1]);
        let tip = fingertip(q1, q2);
        let mut e = [goal[0] - tip[0], goal[1] - tip[1]];
        let en = (e[0] * e[0] + e[1] * e[1]).sqrt();
        if en > self.max_error {
            e = [e[0] * self.max_error / en, e[1] * self.max_error / en];
        }
        let (s1, c1) = q1.sin_cos();
        let (s12, c12) = (q1 + q2).sin_cos();
        // J = [[-l1 s1 - l2 s12, -l2 s12], [l1 c1 + l2 c12, l2 c12]]
        let j11 = -LINK1 * s1 - TIP_DIST * s12;
        let j12 = -TIP_DIST * s12;
        let j21 = LINK1 * c1 + TIP_DIST * c12;
        let j22 = TIP_DIST * c12;
        let mut t1 = self.kp * (j11 * e[0] + j21 * e[1]) - self.kd * obs[6];
        if self.k_shoulder != 0.0 {
            let bearing = goal[1].atan2(goal[0]) - tip[1].atan2(tip[0]);
            t1 += self.k_shoulder * crate::pendulum::angle_normalize(bearing);
        }
        let mut t2 = self.kp * (j12 * e[0] + j22 * e[1]) - self.kd * obs[7];
        if self.k_elbow != 0.0 {
            let r2 = goal[0] * goal[0] + goal[1] * goal[1];
            let c = ((r2 - LINK1 * LINK1 - TIP_DIST * TIP_DIST) / (2.0 * LINK1 * TIP_DIST)).clamp(-1.0, 1.0);
            let q2_star = c.acos();
            let sign = if q2 >= 0.0 { 1.0 } else { -1.0 };
            t2 += self.k_elbow * (sign * q2_star - q2);
        }
        [(t1 / GEAR).clamp(-1.0, 1.0), (t2 / GEAR).clamp(-1.0, 1.0)]
    }
}
