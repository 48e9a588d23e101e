//! dm_control cartpole, balance and swing-up (reference-spec §1.2 and its Addendum).
//!
//! Cart 1.0 kg on a slider (damping 5e-4, soft limit ±1.8 with solref (0.08, 1) and default
//! solimp), pole a 0.1 kg capsule (length 1, radius 0.045, centre of mass at 0.5,
//! `I_hinge = I_com + m l² = 0.0344246`, hinge damping 2e-6), motor gear 10 (F = 10u),
//! gravity 9.81. θ = 0 is upright and positive θ tips the pole towards +x:
//!
//! ```text
//! (M+m)·ẍ + m l cosθ·θ̈ − m l sinθ·θ̇² = 10u − 5e-4·ẋ + f_limit
//! m l cosθ·ẍ + I_hinge·θ̈ − m g l sinθ    = −2e-6·θ̇
//! ```
//!
//! RK4 at dt = 0.01 with the limit force evaluated at every stage; one agent step holds u for 5
//! physics steps. The reward is dm_control's, computed after **each** physics step and summed over
//! the 5 (so a step gives [0, 5] and a 200-step episode at most 1000):
//! `upright·small_control·small_velocity·centered` with upright = (cos θ + 1)/2,
//! centered = (1 + 0.1^((x/2)²))/2, small_control = (4 + max(0, 1 − u²))/5,
//! small_velocity = (1 + 0.1^((θ̇/5)²))/2.
//!
//! Initial state: balance x ~ U(−0.1, 0.1), θ ~ U(−0.034, 0.034); swing-up x ~ 0.01·N(0,1),
//! θ = π + 0.01·N(0,1); both q̇ ~ 0.01·N(0,1)². No termination; the 200th step is a truncation
//! (the reference wrongly stored it as terminal). Seeded per env (the reference fixed seed 1).
//!
//! Observations: full `[x, cos θ, sin θ, ẋ, θ̇]`; `-p` `[x, cos θ, sin θ]`; `-v` `[ẋ, θ̇, u_prev]`
//! (u_prev the previous clipped action, 0 at reset). Full state: `[x, θ, ẋ, θ̇, u_prev]`.

use crate::soft_limit::{SoftLimit, DEFAULT_SOLIMP};
use crate::{check_obs, parse_action, reseed, Clock, Env, EnvError, EnvSpec, Info, Rng, StepOut, Variant};

/// Mass and transverse moment of inertia about the centre of a MuJoCo capsule of the given radius
/// and cylinder length, with total mass fixed (MuJoCo's capsule formula: cylinder plus two
/// hemispheres offset along the axis).
pub fn capsule_inertia(mass: f64, radius: f64, length: f64) -> f64 {
    let vc = std::f64::consts::PI * radius * radius * length;
    let vs = 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3);
    let rho = mass / (vc + vs);
    let mc = rho * vc;
    let ms = rho * vs;
    mc * (3.0 * radius * radius + length * length) / 12.0
        + ms * (2.0 * radius * radius / 5.0 + length * length / 4.0 + 3.0 * length * radius / 8.0)
}

/// Physical parameters (dm_control's by default; tests switch damping and the limit off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    pub cart_mass: f64,
    pub pole_mass: f64,
    /// Hinge to pole centre of mass.
    pub com: f64,
    /// Pole inertia about the hinge.
    pub i_hinge: f64,
    pub gravity: f64,
    pub slider_damping: f64,
    pub hinge_damping: f64,
    pub gear: f64,
    pub limit: Option<SoftLimit>,
}

/// The physics time step (s).
pub const DT: f64 = 0.01;
/// Physics steps per agent step.
pub const FRAME_SKIP: usize = 5;
/// Slider range.
pub const SLIDER_LIMIT: f64 = 1.8;

impl Default for Params {
    fn default() -> Self {
        let (m_cart, m_pole, l) = (1.0, 0.1, 0.5);
        let i_com = capsule_inertia(m_pole, 0.045, 1.0);
        let i_hinge = i_com + m_pole * l * l;
        // invweight0 = (M⁻¹)_xx at qpos0 (θ = 0).
        let (a, b, c) = (m_cart + m_pole, m_pole * l, i_hinge);
        let invweight0 = c / (a * c - b * b);
        Params {
            cart_mass: m_cart,
            pole_mass: m_pole,
            com: l,
            i_hinge,
            gravity: 9.81,
            slider_damping: 5e-4,
            hinge_damping: 2e-6,
            gear: 10.0,
            limit: Some(SoftLimit {
                lower: -SLIDER_LIMIT,
                upper: SLIDER_LIMIT,
                timeconst: 0.08,
                dampratio: 1.0,
                solimp: DEFAULT_SOLIMP,
                invweight0,
            }),
        }
    }
}

impl Params {
    /// No damping and no slider limit: a conservative system (energy tests).
    pub fn conservative() -> Self {
        Params { slider_damping: 0.0, hinge_damping: 0.0, limit: None, ..Params::default() }
    }

    /// Accelerations `[ẍ, θ̈]` at state `s = [x, θ, ẋ, θ̇]` under action `u` (clipped already).
    #[inline]
    pub fn accel(&self, s: &[f64; 4], u: f64) -> [f64; 2] {
        let (sin, cos) = s[1].sin_cos();
        let ml = self.pole_mass * self.com;
        let a = self.cart_mass + self.pole_mass;
        let b = ml * cos;
        let c = self.i_hinge;
        let det = a * c - b * b;
        let f1 = self.gear * u - self.slider_damping * s[2] + ml * sin * s[3] * s[3];
        let f2 = ml * self.gravity * sin - self.hinge_damping * s[3];
        let mut xdd = (c * f1 - b * f2) / det;
        let mut tdd = (a * f2 - b * f1) / det;
        if let Some(lim) = &self.limit {
            let a_inv = c / det;
            let fl = lim.force(s[0], s[2], xdd, a_inv);
            if fl != 0.0 {
                // qacc += M⁻¹ [fl, 0]
                xdd += c / det * fl;
                tdd += -b / det * fl;
            }
        }
        [xdd, tdd]
    }

    /// One classic RK4 step of length `dt`.
    #[inline]
    pub fn rk4(&self, s: &mut [f64; 4], u: f64, dt: f64) {
        crate::rk4::rk4_2dof(s, dt, |x| self.accel(x, u));
    }

    /// Total mechanical energy (kinetic + gravitational, pole hinge at height 0).
    pub fn energy(&self, s: &[f64; 4]) -> f64 {
        let ml = self.pole_mass * self.com;
        let cos = s[1].cos();
        let ke = 0.5 * (self.cart_mass + self.pole_mass) * s[2] * s[2]
            + ml * cos * s[2] * s[3]
            + 0.5 * self.i_hinge * s[3] * s[3];
        ke + ml * self.gravity * cos
    }
}

/// dm_control's `rewards.tolerance` with bounds (0, 0) and the gaussian sigmoid,
/// value 0.1 at the margin: `0.1^((x/margin)²)`.
#[inline]
fn gaussian_tol(x: f64, margin: f64) -> f64 {
    if x == 0.0 {
        return 1.0;
    }
    let d = x / margin;
    (std::f64::consts::LN_10 * -(d * d)).exp()
}

/// dm_control's per-physics-step cartpole reward, in [0, 1].
#[inline]
pub fn reward(s: &[f64; 4], u: f64) -> f64 {
    let upright = (s[1].cos() + 1.0) / 2.0;
    let centered = (1.0 + gaussian_tol(s[0], 2.0)) / 2.0;
    let small_control = (4.0 + (1.0 - u * u).max(0.0)) / 5.0;
    let small_velocity = (1.0 + gaussian_tol(s[3], 5.0)) / 2.0;
    upright * small_control * small_velocity * centered
}

/// Balance or swing-up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Task {
    Balance,
    Swingup,
}

/// The cartpole env (six ids).
pub struct Cartpole {
    spec: &'static EnvSpec,
    task: Task,
    variant: Variant,
    params: Params,
    rng: Rng,
    clock: Clock,
    s: [f64; 4],
    u_prev: f64,
}

impl Cartpole {
    pub fn new(spec: &'static EnvSpec, task: Task, variant: Variant, seed: u64) -> Self {
        Cartpole {
            spec,
            task,
            variant,
            params: Params::default(),
            rng: Rng::new(seed),
            clock: Clock::new(spec.max_steps),
            s: [0.0; 4],
            u_prev: 0.0,
        }
    }

    pub fn task(&self) -> Task {
        self.task
    }

    #[inline]
    fn write_obs(&self, obs: &mut [f64]) {
        let s = &self.s;
        match self.variant {
            Variant::Full => {
                let (sin, cos) = s[1].sin_cos();
                obs[0] = s[0];
                obs[1] = cos;
                obs[2] = sin;
                obs[3] = s[2];
                obs[4] = s[3];
            }
            Variant::P => {
                let (sin, cos) = s[1].sin_cos();
                obs[0] = s[0];
                obs[1] = cos;
                obs[2] = sin;
            }
            Variant::V => {
                obs[0] = s[2];
                obs[1] = s[3];
                obs[2] = self.u_prev;
            }
        }
    }
}

impl Env for Cartpole {
    fn spec(&self) -> &EnvSpec {
        self.spec
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError> {
        check_obs(self.spec, obs)?;
        reseed(&mut self.rng, seed);
        let r = &mut self.rng;
        let (x, th) = match self.task {
            Task::Balance => (r.uniform_range(-0.1, 0.1), r.uniform_range(-0.034, 0.034)),
            Task::Swingup => (0.01 * r.normal(), std::f64::consts::PI + 0.01 * r.normal()),
        };
        let xd = 0.01 * r.normal();
        let thd = 0.01 * r.normal();
        self.s = [x, th, xd, thd];
        self.u_prev = 0.0;
        self.clock.reset();
        self.write_obs(obs);
        Ok(())
    }

    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError> {
        let [u] = parse_action::<1>(self.spec.id, action)?;
        check_obs(self.spec, obs)?;
        self.clock.begin(self.spec.id)?;
        let mut total = 0.0;
        for _ in 0..FRAME_SKIP {
            self.params.rk4(&mut self.s, u, DT);
            total += reward(&self.s, u);
        }
        self.u_prev = u;
        self.write_obs(obs);
        let truncated = self.clock.end(false);
        Ok(StepOut { reward: total, terminated: false, truncated, info: Info::default() })
    }

    fn state(&self) -> Vec<f64> {
        vec![self.s[0], self.s[1], self.s[2], self.s[3], self.u_prev]
    }

    fn state_names(&self) -> &'static [&'static str] {
        &["x", "theta", "x_dot", "theta_dot", "u_prev"]
    }

    fn elapsed_steps(&self) -> usize {
        self.clock.t
    }
}

// ---------------------------------------------------------------------------------------------
// Controllers.

/// Discrete-time LQR gain for the cartpole linearised at upright, for the zero-order-hold agent
/// step of 0.05 s. State `[x, θ, ẋ, θ̇]`, input the agent action `u` (force 10u).
/// `q` is the diagonal state weight and `r` the input weight.
pub fn lqr_gain(params: &Params, q: [f64; 4], r: f64) -> [f64; 4] {
    // Continuous linearisation: M0·[ẍ, θ̈] = [gear·u − d_x ẋ, m g l θ − d_θ θ̇].
    let ml = params.pole_mass * params.com;
    let (a, b, c) = (params.cart_mass + params.pole_mass, ml, params.i_hinge);
    let det = a * c - b * b;
    let inv = [[c / det, -b / det], [-b / det, a / det]];
    let g = ml * params.gravity;
    // Columns: x, θ, ẋ, θ̇.
    let mut ac = [[0.0; 4]; 4];
    ac[0][2] = 1.0;
    ac[1][3] = 1.0;
    for i in 0..2 {
        ac[2 + i][1] = inv[i][1] * g;
        ac[2 + i][2] = -inv[i][0] * params.slider_damping;
        ac[2 + i][3] = -inv[i][1] * params.hinge_damping;
    }
    let bc = [0.0, 0.0, inv[0][0] * params.gear, inv[1][0] * params.gear];
    // Zero-order hold over h: exp of the augmented 5x5 matrix by a Taylor series.
    let h = DT * FRAME_SKIP as f64;
    let mut aug = [[0.0; 5]; 5];
    for i in 0..4 {
        for j in 0..4 {
            aug[i][j] = ac[i][j] * h;
        }
        aug[i][4] = bc[i] * h;
    }
    let mut e = [[0.0; 5]; 5];
    let mut term = [[0.0; 5]; 5];
    for i in 0..5 {
        e[i][i] = 1.0;
        term[i][i] = 1.0;
    }
    for k in 1..30 {
        let mut next = [[0.0; 5]; 5];
        for i in 0..5 {
            for j in 0..5 {
                let mut acc = 0.0;
                for l in 0..5 {
                    acc += term[i][l] * aug[l][j];
                }
                next[i][j] = acc / k as f64;
            }
        }
        term = next;
        for i in 0..5 {
            for j in 0..5 {
                e[i][j] += term[i][j];
            }
        }
    }
    let mut ad = [[0.0; 4]; 4];
    let mut bd = [0.0; 4];
    for i in 0..4 {
        for j in 0..4 {
            ad[i][j] = e[i][j];
        }
        bd[i] = e[i][4];
    }
    // Riccati iteration.
    let mut p = [[0.0; 4]; 4];
    for i in 0..4 {
        p[i][i] = q[i];
    }
    let mut k = [0.0; 4];
    for _ in 0..5000 {
        // pb = P B, s = R + Bᵀ P B, K = (Bᵀ P A)/s
        let mut pb = [0.0; 4];
        for i in 0..4 {
            for j in 0..4 {
                pb[i] += p[i][j] * bd[j];
            }
        }
        let s = r + (0..4).map(|i| bd[i] * pb[i]).sum::<f64>();
        let mut pa = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                for l in 0..4 {
                    pa[i][j] += p[i][l] * ad[l][j];
                }
            }
        }
        let mut bpa = [0.0; 4];
        for j in 0..4 {
            for i in 0..4 {
                bpa[j] += bd[i] * pa[i][j];
            }
        }
        for j in 0..4 {
            k[j] = bpa[j] / s;
        }
        // P = Q + Aᵀ P A − (Aᵀ P B) K
        let mut np = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                let mut acc = 0.0;
                for l in 0..4 {
                    acc += ad[l][i] * pa[l][j];
                }
                np[i][j] = acc - bpa[i] * k[j] + if i == j { q[i] } else { 0.0 };
            }
        }
        // Symmetrise: the antisymmetric rounding error would otherwise grow through the
        // unstable open-loop mode.
        for i in 0..4 {
            for j in 0..4 {
                p[i][j] = 0.5 * (np[i][j] + np[j][i]);
            }
        }
    }
    k
}

/// Linear balance controller `u = −K·[x, θ, ẋ, θ̇]` (θ wrapped to (−π, π]), clipped to [−1, 1].
#[derive(Clone, Debug)]
pub struct CartpoleBalance {
    pub k: [f64; 4],
}

impl Default for CartpoleBalance {
    fn default() -> Self {
        CartpoleBalance { k: lqr_gain(&Params::default(), [1.0, 20.0, 0.5, 0.5], 1.0) }
    }
}

impl CartpoleBalance {
    pub fn action(&self, s: &[f64]) -> f64 {
        let th = crate::pendulum::angle_normalize(s[1]);
        let z = [s[0], th, s[2], s[3]];
        let u: f64 = -(0..4).map(|i| self.k[i] * z[i]).sum::<f64>();
        u.clamp(-1.0, 1.0)
    }
}

/// Energy-pumping swing-up (cart acceleration `ẍ* = k_E·E·θ̇·cos θ − k_x·x − k_v·ẋ`, turned into a
/// force by inverse dynamics) with the LQR balance controller near upright.
#[derive(Clone, Debug)]
pub struct CartpoleSwingUp {
    pub balance: CartpoleBalance,
    pub k_energy: f64,
    pub k_x: f64,
    pub k_v: f64,
    /// Hand over to the balance controller when cos θ exceeds this.
    pub catch_cos: f64,
    params: Params,
}

impl Default for CartpoleSwingUp {
    fn default() -> Self {
        CartpoleSwingUp {
            balance: CartpoleBalance::default(),
            // Grid-searched on 30 seeds (mean return 851; the return is flat within ±1 around
            // these values).
            k_energy: 56.0,
            k_x: 0.4,
            k_v: 6.0,
            catch_cos: 0.4,
            params: Params::default(),
        }
    }
}

impl CartpoleSwingUp {
    pub fn action(&self, s: &[f64]) -> f64 {
        let p = &self.params;
        let st = [s[0], s[1], s[2], s[3]];
        let (sin, cos) = s[1].sin_cos();
        if cos > self.catch_cos {
            return self.balance.action(s);
        }
        let ml = p.pole_mass * p.com;
        // Pole energy relative to upright rest (0 = at the top, at rest).
        let e = 0.5 * p.i_hinge * s[3] * s[3] + ml * p.gravity * (cos - 1.0);
        let xdd = self.k_energy * e * s[3] * cos - self.k_x * s[0] - self.k_v * s[2];
        // Inverse dynamics: θ̈ from the pole equation, then the force.
        let tdd = (ml * p.gravity * sin - ml * cos * xdd) / p.i_hinge;
        let f = (p.cart_mass + p.pole_mass) * xdd + ml * cos * tdd - ml * sin * st[3] * st[3];
        (f / p.gear).clamp(-1.0, 1.0)
    }
}
