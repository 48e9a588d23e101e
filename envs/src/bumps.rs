//! `push-r-bump`: a native quasi-static model of the reference's PyBullet task
//! `pbc-bumps-normal-test-v0` (reference-spec §1.5). See `envs/README.md` for the full write-up.
//!
//! ## Model (everything in the world y–z plane, metres, radians, newtons)
//! - **Carriage**: the UR5 is replaced by a kinematic carriage that carries the finger pivot along
//!   y at height `Z_PIVOT = 0.16` (arm link at z = 0.2, pivot 0.04 below it).
//! - **Finger**: a rigid blade of length `FINGER_LEN = 0.15` hanging from the pivot (tip at
//!   z = 0.01 when vertical), modelled as a capsule of radius `FINGER_RADIUS = 0.0025` (the 5 mm
//!   blade thickness). Its joint angle φ (φ > 0 swings the tip towards +y) is held at 0 by a servo
//!   whose maximum torque is the **stiffness** S (N·m); range ±60°.
//! - **Bumps**: two free bodies of mass 0.1 kg with the STL's profile: a block of half-width 0.02
//!   up to z = 0.02 capped by a half-disc of radius 0.02 (top at z = 0.04). They slide on the table
//!   with Coulomb friction μ = 0.2 (Bullet's product 0.2 × 1.0); finger–bump friction is ignored.
//! - **Quasi-static contact**: the carriage moves in 1 mm increments. After each increment, if the
//!   finger penetrates a bump, take the contact point c and normal n (bump → finger) of the closest
//!   features. The servo can press with at most `f = S/|(c − P) × n|` (P the pivot); the bump slides
//!   iff `f·(|n_y| − μ n_z) > μ m g` (horizontal push beats friction, the vertical push adding to the
//!   normal load). Then the bump is moved away just enough to clear the finger. Otherwise the finger
//!   **yields**: it rotates away from the bump just enough to clear it (it rides over the profile).
//!   After that the servo returns the finger towards φ = 0 until it touches a bump (which it pushes,
//!   by the same rule, if it is stiff enough). With the finger vertical against the block's side the
//!   contact is its top edge (lever 0.14 m), so the yield threshold is μ m g · 0.14 = 0.02744 N·m,
//!   the reference's "threshold for pushing a 40 mm bump: 0.027".
//! - **Action**: a0 ∈ [−1, 1] moves the carriage by a0·0.05 m along y (stopping early when the
//!   carriage leaves ±0.38); a1 sets the stiffness `S = 0.007 + (a1 + 1)/2 · 0.04 ∈ [0.007, 0.047]`
//!   before the move (so a1 > 0.022 pushes a bump, a1 below that glides over it).
//! - **Observation**: `[y_g, θ]` read at the end of the move: y_g the world y of the blade tip and
//!   θ = −φ the deflection (θ > 0 when the tip trails towards −y, as when gliding rightwards over a
//!   bump).
//! - **Reward / termination** (checked after each move, as the reference): +1 if bump 2 (the right
//!   one) moved right by more than 0.01 and y_g < y_bump2; −1 (overriding) if bump 1 moved by more
//!   than 0.001 or bump 2 moved left by more than 0.001; terminated if r = ±1 or y_g ∉ (−0.38, 0.38);
//!   truncated at 50 steps.
//! - **Reset**: case k ~ U{1, 2, 3}; bump 1 at −0.4 + 0.16k + U(−0.03, 0.03), bump 2 at
//!   −0.4 + 0.16(k+1) + U(−0.03, 0.03); carriage at U(−0.03, 0.03), finger vertical (settled
//!   softly if it would start on a bump).
//!
//! Full state: `[pivot_y, phi, bump1, bump2, bump1_0, bump2_0, case, stiffness]`.

use crate::{check_obs, parse_action, reseed, Clock, Env, EnvError, EnvSpec, Info, Rng, StepOut};

pub const Z_PIVOT: f64 = 0.16;
pub const FINGER_LEN: f64 = 0.15;
pub const FINGER_RADIUS: f64 = 0.0025;
/// The URDF's ±1.0472 rad (60°) finger joint range.
#[allow(clippy::approx_constant)]
pub const JOINT_LIMIT: f64 = 1.0472;
/// Bump half-width = cap radius.
pub const BUMP_R: f64 = 0.02;
/// Height of the bump's block part (the cap centre).
pub const BUMP_BLOCK_H: f64 = 0.02;
pub const BUMP_MASS: f64 = 0.1;
pub const FRICTION: f64 = 0.2;
pub const GRAVITY: f64 = 9.8;
/// Force needed to slide a bump: μ m g.
pub const SLIDE_FORCE: f64 = FRICTION * BUMP_MASS * GRAVITY;
pub const STEP_LEN: f64 = 0.05;
pub const Y_LIMIT: f64 = 0.38;
pub const LOW_STIFFNESS: f64 = 0.007;
pub const HIGH_STIFFNESS: f64 = 0.047;
/// Carriage increment of the quasi-static solve.
pub const INCREMENT: f64 = 0.001;
/// Yield threshold for a vertical finger against a bump's side: μ m g × 0.14 m.
pub const YIELD_TORQUE: f64 = SLIDE_FORCE * (Z_PIVOT - BUMP_BLOCK_H);

const EPS: f64 = 1e-9;
/// Clearance (m) under which [`Scene::touching`] counts the finger as touching a bump: the
/// quasi-static solve leaves a resting finger within `EPS` of the surface.
pub const TOUCH: f64 = 1e-4;
/// Angular step of the finger sweeps (rad), refined by bisection.
const DPHI: f64 = 0.01;

/// Stiffness (N·m) for the action component a1 ∈ [−1, 1].
#[inline]
pub fn stiffness(a1: f64) -> f64 {
    LOW_STIFFNESS + (a1 + 1.0) / 2.0 * (HIGH_STIFFNESS - LOW_STIFFNESS)
}

/// A contact between the finger axis and a bump: signed distance between the axis and the bump
/// surface (the finger penetrates when it is below `FINGER_RADIUS`), the point on the bump and the
/// unit normal from the bump towards the finger.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Contact {
    pub dist: f64,
    pub point: [f64; 2],
    pub normal: [f64; 2],
}

/// Finger pivot and tip for carriage y and joint angle φ.
#[inline]
pub fn finger(y_pivot: f64, phi: f64) -> ([f64; 2], [f64; 2]) {
    let (s, c) = phi.sin_cos();
    ([y_pivot, Z_PIVOT], [y_pivot + FINGER_LEN * s, Z_PIVOT - FINGER_LEN * c])
}

#[inline]
fn closest_on_segment(a: [f64; 2], b: [f64; 2], x: [f64; 2]) -> [f64; 2] {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let t = (((x[0] - a[0]) * d[0] + (x[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
    [a[0] + t * d[0], a[1] + t * d[1]]
}

#[inline]
fn norm(v: [f64; 2]) -> f64 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

/// Closest contact between the finger axis (pivot `p`, tip `t`) and the bump centred at `b`.
pub fn contact(p: [f64; 2], t: [f64; 2], b: f64) -> Contact {
    // Cap (the whole disc: its lower half lies inside the block).
    let cc = [b, BUMP_BLOCK_H];
    let q = closest_on_segment(p, t, cc);
    let dv = [q[0] - cc[0], q[1] - cc[1]];
    let dd = norm(dv).max(1e-15);
    let n = [dv[0] / dd, dv[1] / dd];
    let mut best = Contact { dist: dd - BUMP_R, point: [cc[0] + BUMP_R * n[0], cc[1] + BUMP_R * n[1]], normal: n };
    // Block sides: tip against a side, and the bottom corners against the axis.
    for side in [-1.0, 1.0] {
        let yf = b + side * BUMP_R;
        // Tip vs side segment {yf} × [0, h].
        let fp = [yf, t[1].clamp(0.0, BUMP_BLOCK_H)];
        let inside_block = (t[0] - b).abs() < BUMP_R && t[1] < BUMP_BLOCK_H && t[1] > 0.0;
        let cand = if inside_block {
            // The tip is inside the block: negative distance to the nearer side.
            let depth = BUMP_R - (t[0] - b).abs();
            let s = if t[0] >= b { 1.0 } else { -1.0 };
            Contact { dist: -depth, point: [b + s * BUMP_R, t[1]], normal: [s, 0.0] }
        } else {
            let dv = [t[0] - fp[0], t[1] - fp[1]];
            let d = norm(dv).max(1e-15);
            Contact { dist: d, point: fp, normal: [dv[0] / d, dv[1] / d] }
        };
        if cand.dist < best.dist - 1e-12 {
            best = cand;
        }
        // Bottom corner vs the axis.
        let corner = [yf, 0.0];
        let q = closest_on_segment(p, t, corner);
        let dv = [q[0] - corner[0], q[1] - corner[1]];
        let d = norm(dv).max(1e-15);
        if d < best.dist - 1e-12 {
            best = Contact { dist: d, point: corner, normal: [dv[0] / d, dv[1] / d] };
        }
    }
    best
}

/// Whether a servo of stiffness `s` pressing through `c` (pivot `p`) slides the bump.
#[inline]
pub fn slides(c: &Contact, p: [f64; 2], s: f64) -> bool {
    let [ny, nz] = c.normal;
    let effective = ny.abs() - FRICTION * nz;
    if effective <= 0.0 {
        return false;
    }
    let lever = ((c.point[0] - p[0]) * nz - (c.point[1] - p[1]) * ny).abs();
    if lever < 1e-12 {
        return false;
    }
    s / lever * effective > SLIDE_FORCE
}

/// The physical state of the task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scene {
    pub pivot: f64,
    pub phi: f64,
    pub bumps: [f64; 2],
    pub stiffness: f64,
}

impl Scene {
    #[inline]
    fn contact_with(&self, phi: f64, i: usize) -> Contact {
        let (p, t) = finger(self.pivot, phi);
        contact(p, t, self.bumps[i])
    }

    /// Minimum over bumps of the clearance (distance − finger radius) at angle φ.
    #[inline]
    fn clearance(&self, phi: f64) -> (f64, usize) {
        let c0 = self.contact_with(phi, 0).dist;
        let c1 = self.contact_with(phi, 1).dist;
        if c0 <= c1 {
            (c0 - FINGER_RADIUS, 0)
        } else {
            (c1 - FINGER_RADIUS, 1)
        }
    }

    #[inline]
    fn clear(&self, phi: f64) -> bool {
        self.clearance(phi).0 >= -EPS
    }

    /// The scene of a full state (`state()`'s layout, 8 values), `None` for any other length.
    pub fn from_state(state: &[f64]) -> Option<Scene> {
        match *state {
            [pivot, phi, b1, b2, _, _, _, stiffness] => Some(Scene { pivot, phi, bumps: [b1, b2], stiffness }),
            _ => None,
        }
    }

    /// Whether the finger touches bump 1 and bump 2 (clearance under `TOUCH`): the contact
    /// events the paper marks on its memory figure.
    pub fn touching(&self) -> [bool; 2] {
        [0, 1].map(|i| self.contact_with(self.phi, i).dist - FINGER_RADIUS < TOUCH)
    }

    /// Tip y.
    pub fn tip_y(&self) -> f64 {
        self.pivot + FINGER_LEN * self.phi.sin()
    }

    /// Move bump `i` away from the finger (direction `dir`) just enough to clear it.
    fn push_bump(&mut self, i: usize, dir: f64, phi: f64) {
        let b0 = self.bumps[i];
        let clear_at = |s: &mut Self, d: f64| {
            s.bumps[i] = b0 + dir * d;
            s.contact_with(phi, i).dist - FINGER_RADIUS >= -EPS
        };
        let mut hi = 0.002;
        while !clear_at(self, hi) && hi < 1.0 {
            hi *= 2.0;
        }
        let mut lo = 0.0;
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if clear_at(self, mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        self.bumps[i] = b0 + dir * hi;
    }

    /// Resolve a penetration after the carriage moved: push the bump or deflect the finger.
    fn resolve(&mut self) {
        for _ in 0..16 {
            let (cl, i) = self.clearance(self.phi);
            if cl >= -EPS {
                return;
            }
            let (p, t) = finger(self.pivot, self.phi);
            let c = contact(p, t, self.bumps[i]);
            let away = if c.normal[0] != 0.0 {
                c.normal[0].signum()
            } else if t[0] >= self.bumps[i] {
                1.0
            } else {
                -1.0
            };
            if slides(&c, p, self.stiffness) {
                self.push_bump(i, -away, self.phi);
                continue;
            }
            // Yield: rotate the finger in direction `away` until clear.
            let mut lo = self.phi;
            let mut hi = self.phi;
            let mut found = false;
            loop {
                let next = hi + away * DPHI * 0.25;
                if next.abs() > JOINT_LIMIT {
                    break;
                }
                hi = next;
                if self.clear(hi) {
                    found = true;
                    break;
                }
                lo = hi;
            }
            if !found {
                // At the joint limit the finger is rigid: the bump is pushed.
                self.push_bump(i, -away, self.phi);
                continue;
            }
            for _ in 0..30 {
                let mid = 0.5 * (lo + hi);
                if self.clear(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            self.phi = hi;
        }
    }

    /// The servo returns the finger towards φ = 0 until it touches a bump (pushing it if stiff).
    fn relax(&mut self) {
        for _ in 0..400 {
            if self.phi == 0.0 {
                return;
            }
            let step = self.phi.abs().min(DPHI);
            let next = self.phi - self.phi.signum() * step;
            if self.clear(next) {
                self.phi = next;
                continue;
            }
            // Blocked between phi (clear) and next: find the touching angle.
            let (mut lo, mut hi) = (self.phi, next); // lo clear, hi blocked
            for _ in 0..30 {
                let mid = 0.5 * (lo + hi);
                if self.clear(mid) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let (_, i) = self.clearance(hi);
            let (p, t) = finger(self.pivot, hi);
            let c = contact(p, t, self.bumps[i]);
            if slides(&c, p, self.stiffness) {
                let away = c.normal[0].signum();
                self.push_bump(i, -away, next);
                // The finger can now reach `next` (unless the other bump blocks: loop again).
                if self.clear(next) {
                    self.phi = next;
                    continue;
                }
            }
            self.phi = lo;
            return;
        }
    }

    /// Settle after a change (carriage moved or stiffness changed).
    fn settle(&mut self) {
        self.resolve();
        self.relax();
        self.resolve();
    }

    /// Carry out one move of `dy` metres with the current stiffness (the reference's stop rule:
    /// stop at the target or as soon as the carriage leaves ±0.38).
    pub fn do_move(&mut self, dy: f64) {
        self.settle();
        let dir = dy.signum();
        let mut remaining = dy.abs();
        while remaining > 1e-12 {
            if dir * self.pivot >= Y_LIMIT {
                break;
            }
            let mut inc = remaining.min(INCREMENT);
            if self.phi == 0.0 {
                // A vertical finger touches nothing until it is within R + w of a bump's centre:
                // jump straight there.
                let mut free = remaining;
                for &b in &self.bumps {
                    // Bumps whose centre is ahead of the finger (touching ones included).
                    if dir * (b - self.pivot) > 0.0 {
                        let gap = dir * (b - self.pivot) - (BUMP_R + FINGER_RADIUS);
                        free = free.min(gap.max(0.0));
                    }
                }
                inc = inc.max(free - INCREMENT).min(remaining);
            }
            // Do not jump past the ±0.38 stop.
            if dir * self.pivot < Y_LIMIT {
                inc = inc.min(Y_LIMIT - dir * self.pivot + INCREMENT);
            }
            self.pivot += dir * inc;
            remaining -= inc;
            self.settle();
        }
    }
}

/// Geometric inverse used by the scripted policy: given an observation `(y_g, θ)` showing a
/// deflected finger, the centre of the bump that holds it (on the +y side of the finger when
/// θ > 0, on the −y side when θ < 0). `None` when the finger is not deflected.
pub fn bump_from_observation(y_g: f64, theta: f64) -> Option<f64> {
    if theta.abs() < 1e-6 {
        return None;
    }
    let phi = -theta;
    let pivot = y_g - FINGER_LEN * phi.sin();
    let (p, t) = finger(pivot, phi);
    let side = theta.signum(); // +1: bump on the +y side
                               // Clearance as a function of the bump centre b, moving away from the tip on `side`.
    let clearance = |b: f64| contact(p, t, b).dist - FINGER_RADIUS;
    let mut near = t[0];
    let mut far = t[0] + side * 0.25;
    if clearance(near) > 0.0 {
        // The closest bump position is not under the tip: scan for a penetrating start.
        let mut found = false;
        for k in 1..=50 {
            let b = t[0] + side * 0.005 * k as f64;
            if clearance(b) <= 0.0 {
                near = b;
                found = true;
                break;
            }
        }
        if !found {
            return None;
        }
    }
    // Find the contact position beyond which the bump no longer penetrates.
    if clearance(far) <= 0.0 {
        far += side * 0.25;
    }
    for _ in 0..50 {
        let mid = 0.5 * (near + far);
        if clearance(mid) <= 0.0 {
            near = mid;
        } else {
            far = mid;
        }
    }
    Some(0.5 * (near + far))
}

/// The push-r-bump env.
pub struct PushRBump {
    spec: &'static EnvSpec,
    rng: Rng,
    clock: Clock,
    scene: Scene,
    origin: [f64; 2],
    case: u8,
    forced_case: Option<u8>,
}

impl PushRBump {
    pub fn new(spec: &'static EnvSpec, seed: u64) -> Self {
        PushRBump {
            spec,
            rng: Rng::new(seed),
            clock: Clock::new(spec.max_steps),
            scene: Scene { pivot: 0.0, phi: 0.0, bumps: [-0.08, 0.08], stiffness: LOW_STIFFNESS },
            origin: [-0.08, 0.08],
            case: 2,
            forced_case: None,
        }
    }

    /// Force the case (1, 2 or 3) of later resets (`None`: drawn uniformly, as the reference).
    /// The random draws are the same either way, so a seed gives the same offsets.
    pub fn force_case(&mut self, case: Option<u8>) {
        assert!(case.is_none_or(|k| (1..=3).contains(&k)), "case must be 1, 2 or 3");
        self.forced_case = case;
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn case(&self) -> u8 {
        self.case
    }

    /// Bump positions at reset.
    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }

    #[inline]
    fn write_obs(&self, obs: &mut [f64]) {
        obs[0] = self.scene.tip_y();
        obs[1] = -self.scene.phi;
    }
}

impl Env for PushRBump {
    fn spec(&self) -> &EnvSpec {
        self.spec
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError> {
        check_obs(self.spec, obs)?;
        reseed(&mut self.rng, seed);
        let r = &mut self.rng;
        let drawn = r.int_inclusive(1, 3) as u8;
        let k = self.forced_case.unwrap_or(drawn);
        let interval = 0.8 / 5.0;
        let b1 = -0.4 + interval * k as f64 + r.uniform_range(-0.03, 0.03);
        let b2 = -0.4 + interval * (k as f64 + 1.0) + r.uniform_range(-0.03, 0.03);
        let y0 = r.uniform_range(-0.03, 0.03);
        self.case = k;
        self.scene = Scene { pivot: y0, phi: 0.0, bumps: [b1, b2], stiffness: LOW_STIFFNESS };
        self.scene.settle();
        self.origin = self.scene.bumps;
        self.clock.reset();
        self.write_obs(obs);
        Ok(())
    }

    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError> {
        let a = parse_action::<2>(self.spec.id, action)?;
        check_obs(self.spec, obs)?;
        self.clock.begin(self.spec.id)?;
        self.scene.stiffness = stiffness(a[1]);
        self.scene.do_move(a[0] * STEP_LEN);
        let y_g = self.scene.tip_y();
        let [b1, b2] = self.scene.bumps;
        let mut reward = 0.0;
        if b2 - self.origin[1] > 0.01 && y_g < b2 {
            reward = 1.0;
        }
        if (b1 - self.origin[0]).abs() > 0.001 || b2 - self.origin[1] < -0.001 {
            reward = -1.0;
        }
        let terminated = reward != 0.0 || y_g <= -Y_LIMIT || y_g >= Y_LIMIT;
        self.write_obs(obs);
        let truncated = self.clock.end(terminated);
        Ok(StepOut { reward, terminated, truncated, info: Info { success: Some(reward > 0.0), final_pos: None } })
    }

    fn state(&self) -> Vec<f64> {
        let s = &self.scene;
        vec![s.pivot, s.phi, s.bumps[0], s.bumps[1], self.origin[0], self.origin[1], self.case as f64, s.stiffness]
    }

    fn state_names(&self) -> &'static [&'static str] {
        &["pivot_y", "phi", "bump1", "bump2", "bump1_0", "bump2_0", "case", "stiffness"]
    }

    fn elapsed_steps(&self) -> usize {
        self.clock.t
    }
}

/// Scan-then-push from observations only.
///
/// 1. Sweep left with a soft finger to y ≈ −0.33, then right, gliding over bumps; every deflected
///    observation locates the bump that holds the finger ([`bump_from_observation`]).
/// 2. As soon as two bumps are known, the right one is bump 2: glide (soft) to 1 cm left of its
///    side; if the finger is still riding the left bump there, creep right until it hangs free.
/// 3. With the finger hanging free left of bump 2, push right with a stiff finger by 3 cm.
#[derive(Clone, Debug, Default)]
pub struct BumpScanPush {
    bumps: Vec<f64>,
    phase: u8,
    push_target: f64,
}

impl BumpScanPush {
    pub fn reset(&mut self) {
        self.bumps.clear();
        self.phase = 0;
        self.push_target = 0.0;
    }

    /// Bump centres located so far.
    pub fn located(&self) -> &[f64] {
        &self.bumps
    }

    fn note(&mut self, b: f64) {
        if let Some(k) = self.bumps.iter_mut().find(|k| (**k - b).abs() < 0.03) {
            *k = b;
        } else {
            self.bumps.push(b);
        }
    }

    pub fn action(&mut self, obs: &[f64]) -> [f64; 2] {
        const SOFT: f64 = -1.0;
        const STIFF: f64 = 1.0;
        const SWEEP_END: f64 = 0.33;
        let (y_g, theta) = (obs[0], obs[1]);
        let pivot = y_g + FINGER_LEN * theta.sin();
        let held = bump_from_observation(y_g, theta);
        if let Some(b) = held {
            self.note(b);
        }
        let towards = |goal: f64| ((goal - pivot) / STEP_LEN).clamp(-1.0, 1.0);
        if self.bumps.len() >= 2 && self.phase < 2 {
            self.phase = 2;
        }
        if self.phase == 0 {
            if pivot > -SWEEP_END + 1e-6 {
                return [towards(-SWEEP_END), SOFT];
            }
            self.phase = 1;
        }
        if self.phase == 1 {
            if pivot < SWEEP_END - 1e-6 {
                return [towards(SWEEP_END), SOFT];
            }
            // The sweep ended with fewer than two bumps: push the rightmost one known.
            self.phase = 2;
        }
        if self.phase == 2 {
            let b2 = self.bumps.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            if !b2.is_finite() {
                return [0.0, SOFT];
            }
            let left = self.bumps.iter().cloned().filter(|&b| b < b2 - 0.03).fold(f64::NEG_INFINITY, f64::max);
            let contact_y = b2 - BUMP_R - FINGER_RADIUS;
            let start = contact_y - 0.01;
            let free = theta.abs() < 1e-6;
            if free && pivot <= contact_y + 1e-9 && pivot >= left + BUMP_R + FINGER_RADIUS - 1e-9 {
                self.phase = 3;
                self.push_target = contact_y + 0.03;
                return [towards(self.push_target), STIFF];
            }
            let riding_left = held.is_some_and(|b| (b - b2).abs() >= 0.03);
            if !free && pivot < b2 && (riding_left || (pivot - start).abs() < 1e-4) && pivot >= start - 1e-4 {
                // Still riding the left bump at the start point: creep right until free.
                return [0.004 / STEP_LEN, SOFT];
            }
            return [towards(start), SOFT];
        }
        // Phase 3: push (and keep pushing if the first move fell short).
        let goal = if pivot >= self.push_target - 1e-4 { pivot + 0.01 } else { self.push_target };
        [towards(goal), STIFF]
    }
}
