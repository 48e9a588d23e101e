//! # rocp-envs: native environments of the recurrent off-policy baselines paper
//!
//! Every domain of Yang & Nguyen (2021), re-implemented in Rust with `f64` physics and no MuJoCo,
//! dm_control or PyBullet, following `shared/docs/reference-spec.md` §1 (constants, equations,
//! rewards, initial states, observation indices, episode lengths). Deliberate departures from the
//! reference code are the bugs that spec lists: the time limit is reported as **truncation**, never
//! as termination (the reference stored cartpole's 200th transition as terminal), and seeds are
//! honoured everywhere (the reference fixed cartpole's seed at 1 and seeded nothing else).
//!
//! | id | obs | act | steps | module |
//! |---|---|---|---|---|
//! | `pendulum`, `pendulum-p`, `pendulum-v` | 3 / 2 / 2 | 1 | 200 | [`pendulum`] |
//! | `cartpole-balance(-p,-v)`, `cartpole-swingup(-p,-v)` | 5 / 3 / 3 | 1 | 200 | [`cartpole`] |
//! | `reacher` (goal visible), `reacher-pomdp` | 11 / 13 | 2 | 50 | [`reacher`] |
//! | `watermaze` (POMDP), `watermaze-mdp` | 3 / 5 | 2 | 200 | [`watermaze`] |
//! | `push-r-bump` | 2 | 2 | 50 | [`bumps`] |
//!
//! The API is gymnasium-like: [`make`] an env by id and seed, [`Env::reset`], then [`Env::step`]
//! with an action in `[-1, 1]^A` (clipped; NaN is an error). Each env owns its [`Rng`]: a seed gives
//! the same episode on every machine. [`Env::state`] exposes the full physical state (the -p/-v
//! observations are exact functions of it). Scripted controllers ([`scripted_policy`]) show each
//! task is solvable; [`render_episode`] draws an episode; [`bench_envs`] measures steps/s.
//!
//! See `envs/README.md` for the push-r-bump quasi-static model and its constants.

use std::fmt;

pub mod bumps;
pub mod cartpole;
pub mod pendulum;
pub mod policy;
pub mod reacher;
pub mod rk4;
pub mod soft_limit;
pub mod watermaze;

mod bench;
pub mod render;
mod rng;

pub use bench::{bench_envs, bench_table, BenchRow};
pub use policy::{random_policy, random_return, run_episode, scripted_policy, EpisodeRecord, Policy};
pub use render::{render_episode, render_record, RenderSummary};
pub use rng::Rng;

/// Static description of an environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    /// The name users type (`pendulum-p`, `push-r-bump`, ...).
    pub id: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Time limit: the step with index `max_steps` (1-based) reports `truncated = true`.
    pub max_steps: usize,
    pub description: &'static str,
    /// The reference implementation's gym id (for the record).
    pub reference_id: &'static str,
}

/// Extra per-step information.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Info {
    /// push-r-bump: `Some(true)` on the step that earns +1 (that step also terminates the
    /// episode), `Some(false)` on every other step. `None` for the other domains.
    pub success: Option<bool>,
    /// watermaze: on a teleport step, the position before the teleport (the reference's
    /// `info['final_pos']`); `None` otherwise and for the other domains.
    pub final_pos: Option<[f64; 2]>,
}

/// What [`Env::step`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    /// The MDP ended (push-r-bump only: ±1 or a y limit). Never set by the time limit.
    pub terminated: bool,
    /// The time limit was reached (and the episode did not terminate on that step).
    pub truncated: bool,
    pub info: Info,
}

/// What [`Env::step_into`] returns (the observation goes to the caller's buffer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOut {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

/// Errors of this crate.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvError {
    /// No env has this id; `valid` lists them all.
    UnknownEnv { id: String, valid: Vec<&'static str> },
    /// An action component is NaN.
    NanAction { env: &'static str, index: usize },
    /// The action has the wrong number of components.
    ActionDim { env: &'static str, expected: usize, got: usize },
    /// `step` was called before the first `reset` or after the episode ended.
    NeedsReset { env: &'static str },
    /// An observation buffer of the wrong size was passed to `reset_into`/`step_into`.
    ObsDim { env: &'static str, expected: usize, got: usize },
    /// Unknown policy name (render).
    UnknownPolicy { name: String },
    /// Writing a picture failed.
    Render(String),
}

impl fmt::Display for EnvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EnvError::UnknownEnv { id, valid } => {
                write!(f, "unknown env '{id}'; valid ids: {}", valid.join(", "))
            }
            EnvError::NanAction { env, index } => {
                write!(f, "{env}: action component {index} is NaN")
            }
            EnvError::ActionDim { env, expected, got } => {
                write!(f, "{env}: action has {got} components, expected {expected}")
            }
            EnvError::NeedsReset { env } => {
                write!(f, "{env}: step called before reset or after the episode ended; call reset first")
            }
            EnvError::ObsDim { env, expected, got } => {
                write!(f, "{env}: observation buffer has {got} entries, expected {expected}")
            }
            EnvError::UnknownPolicy { name } => {
                write!(f, "unknown policy '{name}'; valid policies: random, scripted")
            }
            EnvError::Render(msg) => write!(f, "render failed: {msg}"),
        }
    }
}

impl std::error::Error for EnvError {}

/// A gymnasium-like environment. Actions are in `[-1, 1]^A` (out-of-range components are clipped,
/// NaN is an error); the env maps them to its own units.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Start an episode into `obs` (length `obs_dim`). `Some(seed)` reseeds the env's own RNG (so
    /// `reset_into(Some(s))` on any env of this id gives the same episode); `None` continues its
    /// stream (the first `reset(None)` after [`make`]`(id, s)` equals `reset(Some(s))`).
    fn reset_into(&mut self, seed: Option<u64>, obs: &mut [f64]) -> Result<(), EnvError>;

    /// One agent step; the observation is written to `obs` (length `obs_dim`). No allocation.
    fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOut, EnvError>;

    /// The full physical state (see [`Env::state_names`]); -p/-v observations are exact
    /// functions of it.
    fn state(&self) -> Vec<f64>;

    /// Names of the entries of [`Env::state`].
    fn state_names(&self) -> &'static [&'static str];

    /// Steps taken in the current episode.
    fn elapsed_steps(&self) -> usize;

    /// Start an episode and return its first observation (see [`Env::reset_into`]).
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        let mut obs = vec![0.0; self.spec().obs_dim];
        self.reset_into(seed, &mut obs).expect("buffer has obs_dim entries");
        obs
    }

    /// One agent step (see [`Env::step_into`]).
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let mut obs = vec![0.0; self.spec().obs_dim];
        let out = self.step_into(action, &mut obs)?;
        Ok(Step { obs, reward: out.reward, terminated: out.terminated, truncated: out.truncated, info: out.info })
    }
}

/// Which observation an env emits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// The full (MDP) observation.
    Full,
    /// Positions only (`-p`).
    P,
    /// Velocities plus the previous action (`-v`).
    V,
}

macro_rules! spec {
    ($id:expr, $o:expr, $a:expr, $t:expr, $ref:expr, $d:expr) => {
        EnvSpec { id: $id, obs_dim: $o, act_dim: $a, max_steps: $t, description: $d, reference_id: $ref }
    };
}

static REGISTRY: [EnvSpec; 14] = [
    spec!("pendulum", 3, 1, 200, "pendulum-v0", "gym Pendulum swing-up, full state [cos th, sin th, th_dot]"),
    spec!("pendulum-p", 2, 1, 200, "pendulum-p-v0", "pendulum, positions only [cos th, sin th]"),
    spec!("pendulum-v", 2, 1, 200, "pendulum-va-v0", "pendulum, velocity + previous torque [th_dot, u_prev]"),
    spec!(
        "cartpole-balance",
        5,
        1,
        200,
        "dmc-cartpole-balance-v0",
        "dm_control cartpole balance, full [x, cos, sin, x_dot, th_dot]"
    ),
    spec!(
        "cartpole-balance-p",
        3,
        1,
        200,
        "dmc-cartpole-balance-p-v0",
        "cartpole balance, positions only [x, cos th, sin th]"
    ),
    spec!(
        "cartpole-balance-v",
        3,
        1,
        200,
        "dmc-cartpole-balance-va-v0",
        "cartpole balance, velocities + previous action [x_dot, th_dot, u_prev]"
    ),
    spec!(
        "cartpole-swingup",
        5,
        1,
        200,
        "dmc-cartpole-swingup-v0",
        "dm_control cartpole swing-up, full [x, cos, sin, x_dot, th_dot]"
    ),
    spec!(
        "cartpole-swingup-p",
        3,
        1,
        200,
        "dmc-cartpole-swingup-p-v0",
        "cartpole swing-up, positions only [x, cos th, sin th]"
    ),
    spec!(
        "cartpole-swingup-v",
        3,
        1,
        200,
        "dmc-cartpole-swingup-va-v0",
        "cartpole swing-up, velocities + previous action [x_dot, th_dot, u_prev]"
    ),
    spec!("reacher", 11, 2, 50, "reacher-mdp-v0", "two-link planar reacher, goal always visible"),
    spec!(
        "reacher-pomdp",
        13,
        2,
        50,
        "reacher-pomdp-v0",
        "reacher, goal only in the reset observation (2 dead action dims kept)"
    ),
    spec!(
        "watermaze",
        3,
        2,
        200,
        "water-maze-simple-pomdp-v0",
        "Morris water maze, [x, y, on-platform]; find and revisit a hidden platform"
    ),
    spec!(
        "watermaze-mdp",
        5,
        2,
        200,
        "water-maze-simple-mdp-v0",
        "water maze with the platform centre visible [x, y, on, cx, cy]"
    ),
    spec!(
        "push-r-bump",
        2,
        2,
        50,
        "pbc-bumps-normal-test-v0",
        "sense two bumps with a compliant finger, push the right one right [y, angle]"
    ),
];

/// Every environment this crate provides, in table order.
pub fn registry() -> &'static [EnvSpec] {
    &REGISTRY
}

/// The spec of `id`, or an error listing the valid ids.
pub fn spec_of(id: &str) -> Result<&'static EnvSpec, EnvError> {
    REGISTRY
        .iter()
        .find(|s| s.id == id)
        .ok_or_else(|| EnvError::UnknownEnv { id: id.to_string(), valid: REGISTRY.iter().map(|s| s.id).collect() })
}

/// Build the env `id` with its RNG seeded by `seed`. Call [`Env::reset`] before stepping.
pub fn make(id: &str, seed: u64) -> Result<Box<dyn Env>, EnvError> {
    let spec = spec_of(id)?;
    let (domain, variant) = match id {
        "pendulum" | "cartpole-balance" | "cartpole-swingup" => (id, Variant::Full),
        _ if id.ends_with("-p") => (&id[..id.len() - 2], Variant::P),
        _ if id.ends_with("-v") => (&id[..id.len() - 2], Variant::V),
        _ => (id, Variant::Full),
    };
    Ok(match domain {
        "pendulum" => Box::new(pendulum::Pendulum::new(spec, variant, seed)),
        "cartpole-balance" => Box::new(cartpole::Cartpole::new(spec, cartpole::Task::Balance, variant, seed)),
        "cartpole-swingup" => Box::new(cartpole::Cartpole::new(spec, cartpole::Task::Swingup, variant, seed)),
        "reacher" => Box::new(reacher::Reacher::new(spec, false, seed)),
        "reacher-pomdp" => Box::new(reacher::Reacher::new(spec, true, seed)),
        "watermaze" => Box::new(watermaze::WaterMaze::new(spec, false, seed)),
        "watermaze-mdp" => Box::new(watermaze::WaterMaze::new(spec, true, seed)),
        "push-r-bump" => Box::new(bumps::PushRBump::new(spec, seed)),
        _ => unreachable!("registry and make disagree on {id}"),
    })
}

/// The text table `rocp-gpu envs` prints: id, observation dim, action dim, max steps, description.
pub fn envs_table() -> String {
    let w = REGISTRY.iter().map(|s| s.id.len()).max().unwrap_or(2).max(2);
    let mut out = format!("{:<w$}  {:>3}  {:>3}  {:>5}  {}\n", "id", "obs", "act", "steps", "description");
    for s in REGISTRY.iter() {
        out.push_str(&format!(
            "{:<w$}  {:>3}  {:>3}  {:>5}  {}\n",
            s.id, s.obs_dim, s.act_dim, s.max_steps, s.description
        ));
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Shared bookkeeping used by every env.

/// Check an action: length, NaN, then clip every component to [-1, 1].
#[inline]
pub(crate) fn parse_action<const A: usize>(env: &'static str, action: &[f64]) -> Result<[f64; A], EnvError> {
    if action.len() != A {
        return Err(EnvError::ActionDim { env, expected: A, got: action.len() });
    }
    let mut a = [0.0; A];
    for (i, (&x, o)) in action.iter().zip(a.iter_mut()).enumerate() {
        if x.is_nan() {
            return Err(EnvError::NanAction { env, index: i });
        }
        *o = x.clamp(-1.0, 1.0);
    }
    Ok(a)
}

#[inline]
pub(crate) fn check_obs(spec: &EnvSpec, obs: &[f64]) -> Result<(), EnvError> {
    if obs.len() != spec.obs_dim {
        return Err(EnvError::ObsDim { env: spec.id, expected: spec.obs_dim, got: obs.len() });
    }
    Ok(())
}

/// Episode clock: step counting, the time limit, and the reset-before-step rule.
#[derive(Clone, Debug)]
pub(crate) struct Clock {
    pub t: usize,
    pub running: bool,
    pub max_steps: usize,
}

impl Clock {
    pub fn new(max_steps: usize) -> Self {
        Clock { t: 0, running: false, max_steps }
    }
    pub fn reset(&mut self) {
        self.t = 0;
        self.running = true;
    }
    #[inline]
    pub fn begin(&self, env: &'static str) -> Result<(), EnvError> {
        if self.running {
            Ok(())
        } else {
            Err(EnvError::NeedsReset { env })
        }
    }
    /// Advance the clock; returns `truncated` (time limit reached and not terminated).
    #[inline]
    pub fn end(&mut self, terminated: bool) -> bool {
        self.t += 1;
        let truncated = !terminated && self.t >= self.max_steps;
        if terminated || truncated {
            self.running = false;
        }
        truncated
    }
}

/// Seed handling shared by every env: `Some(s)` reseeds, `None` continues.
#[inline]
pub(crate) fn reseed(rng: &mut Rng, seed: Option<u64>) {
    if let Some(s) = seed {
        *rng = Rng::new(s);
    }
}
