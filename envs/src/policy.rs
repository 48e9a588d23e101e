//! Policies that drive the envs without learning: uniform random actions and the scripted
//! controllers that show each task is solvable (and that the rewards are wired right).

use crate::bumps::BumpScanPush;
use crate::cartpole::{CartpoleBalance, CartpoleSwingUp};
use crate::pendulum::PendulumSwingUp;
use crate::reacher::ReacherJacobian;
use crate::watermaze::WaterMazeSearch;
use crate::{spec_of, Env, EnvError, Info, Rng};

/// A controller. `obs` is the env's observation; `state` is [`Env::state`] (the full physical
/// state), which the privileged controllers (pendulum, cartpole) read and the others ignore.
pub trait Policy: Send {
    fn name(&self) -> &str;
    /// Called at the start of every episode.
    fn reset(&mut self);
    fn act(&mut self, obs: &[f64], state: &[f64]) -> Vec<f64>;
}

struct RandomPolicy {
    dim: usize,
    rng: Rng,
    seed: u64,
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }
    fn reset(&mut self) {}
    fn act(&mut self, _obs: &[f64], _state: &[f64]) -> Vec<f64> {
        (0..self.dim).map(|_| self.rng.uniform_range(-1.0, 1.0)).collect()
    }
}

/// Uniform random actions in `[-1, 1]^act_dim` from its own seeded stream.
pub fn random_policy(act_dim: usize, seed: u64) -> Box<dyn Policy> {
    // A different stream from the env seeded with the same number.
    let s = seed ^ 0x0005_EED0_FA11_u64;
    Box::new(RandomPolicy { dim: act_dim, rng: Rng::new(s), seed })
}

impl std::fmt::Debug for RandomPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RandomPolicy(dim={}, seed={})", self.dim, self.seed)
    }
}

enum Scripted {
    Pendulum(PendulumSwingUp),
    Balance(CartpoleBalance),
    SwingUp(CartpoleSwingUp),
    Reacher(ReacherJacobian),
    WaterMaze(WaterMazeSearch),
    Bumps(BumpScanPush),
}

struct ScriptedPolicy {
    name: &'static str,
    inner: Scripted,
}

impl Policy for ScriptedPolicy {
    fn name(&self) -> &str {
        self.name
    }
    fn reset(&mut self) {
        match &mut self.inner {
            Scripted::Reacher(p) => p.reset(),
            Scripted::WaterMaze(p) => p.reset(),
            Scripted::Bumps(p) => p.reset(),
            _ => {}
        }
    }
    fn act(&mut self, obs: &[f64], state: &[f64]) -> Vec<f64> {
        match &mut self.inner {
            Scripted::Pendulum(p) => vec![p.action(state[0], state[1])],
            Scripted::Balance(p) => vec![p.action(state)],
            Scripted::SwingUp(p) => vec![p.action(state)],
            Scripted::Reacher(p) => p.action(obs).to_vec(),
            Scripted::WaterMaze(p) => p.action(obs).to_vec(),
            Scripted::Bumps(p) => p.action(obs).to_vec(),
        }
    }
}

/// The scripted controller for env `id`:
/// - pendulum(-p,-v): energy-pumping swing-up + linear catch (full state);
/// - cartpole-balance(-p,-v): discrete LQR (full state);
/// - cartpole-swingup(-p,-v): energy pumping + LQR catch (full state);
/// - reacher, reacher-pomdp: Jacobian transpose, goal remembered from the reset observation;
/// - watermaze(-mdp): search along the platform circle, then return to the remembered platform;
/// - push-r-bump: scan with a soft finger, then push bump 2 with a stiff one (observations only).
pub fn scripted_policy(id: &str) -> Result<Box<dyn Policy>, EnvError> {
    let spec = spec_of(id)?;
    let (name, inner) = if id.starts_with("pendulum") {
        ("energy-pumping swing-up", Scripted::Pendulum(PendulumSwingUp::default()))
    } else if id.starts_with("cartpole-balance") {
        ("LQR balance", Scripted::Balance(CartpoleBalance::default()))
    } else if id.starts_with("cartpole-swingup") {
        ("energy-pumping swing-up + LQR", Scripted::SwingUp(CartpoleSwingUp::default()))
    } else if id.starts_with("reacher") {
        ("Jacobian transpose", Scripted::Reacher(ReacherJacobian::default()))
    } else if id.starts_with("watermaze") {
        ("search then return", Scripted::WaterMaze(WaterMazeSearch::default()))
    } else {
        debug_assert_eq!(spec.id, "push-r-bump");
        ("scan then push", Scripted::Bumps(BumpScanPush::default()))
    };
    Ok(Box::new(ScriptedPolicy { name, inner }))
}

/// One recorded episode.
#[derive(Clone, Debug, Default)]
pub struct EpisodeRecord {
    /// Observations o_0 .. o_T (T + 1 entries).
    pub obs: Vec<Vec<f64>>,
    /// Full states s_0 .. s_T (T + 1 entries).
    pub states: Vec<Vec<f64>>,
    pub actions: Vec<Vec<f64>>,
    pub rewards: Vec<f64>,
    pub infos: Vec<Info>,
    pub episode_return: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// push-r-bump: whether some step succeeded; `None` for the other domains.
    pub success: Option<bool>,
}

impl EpisodeRecord {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// Run one episode of `policy` on `env` from `reset(seed)`.
pub fn run_episode(env: &mut dyn Env, policy: &mut dyn Policy, seed: Option<u64>) -> Result<EpisodeRecord, EnvError> {
    let mut rec = EpisodeRecord::default();
    let mut obs = env.reset(seed);
    policy.reset();
    rec.obs.push(obs.clone());
    rec.states.push(env.state());
    loop {
        let state = env.state();
        let a = policy.act(&obs, &state);
        let st = env.step(&a)?;
        rec.actions.push(a);
        rec.rewards.push(st.reward);
        rec.episode_return += st.reward;
        if let Some(s) = st.info.success {
            rec.success = Some(rec.success.unwrap_or(false) || s);
        }
        rec.infos.push(st.info);
        obs = st.obs;
        rec.obs.push(obs.clone());
        rec.states.push(env.state());
        if st.terminated || st.truncated {
            rec.terminated = st.terminated;
            rec.truncated = st.truncated;
            return Ok(rec);
        }
    }
}

/// Mean return of uniformly random actions over `episodes` episodes of `id` (episode `s` resets
/// with seed `s` and draws its actions from [`random_policy`] seeded `s`): the zero of the
/// reports' scores against full-state SAC.
pub fn random_return(id: &str, episodes: u64) -> Result<f64, EnvError> {
    let mut env = crate::make(id, 0)?;
    let dim = env.spec().act_dim;
    let mut sum = 0.0;
    for s in 0..episodes {
        let mut pol = random_policy(dim, s);
        sum += run_episode(env.as_mut(), pol.as_mut(), Some(s))?.episode_return;
    }
    Ok(sum / episodes.max(1) as f64)
}
