//! The paper's training loop: random warm-up, then one update per environment step;
//! every `eval_every` steps, `eval_episodes` deterministic episodes on a separate environment
//! instance with its own seed stream, and one line of statistics. Several seeds run in one
//! process in lockstep (`train --seeds`): one environment step of every seed, then one batched
//! update of every seed; each seed keeps its own environments, replay, generators, schedule and
//! run directory.

pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod status;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use config::Config;

use crate::algo::agent::{SeedUpdate, UpdateStats};
use crate::algo::{Acting, ActingDevice, Agent, Learners};
use crate::backend::Backend;
use crate::metrics::MetricsWriter;
use crate::nn::HostRng;
use crate::replay::{Batch, EpisodeBuffer, TransitionBuffer};

/// One evaluation window's statistics (the /eval, /update and /perf messages).
#[derive(Clone, Debug, Default)]
pub struct Record {
    pub step: u64,
    pub wall_s: f64,
    pub train_return: Option<f64>,
    pub train_length: Option<f64>,
    pub eval_return_mean: f64,
    pub eval_return_min: f64,
    pub eval_return_max: f64,
    pub eval_length: f64,
    pub success_rate: Option<f64>,
    pub updates: u64,
    pub qf1_values: Option<f64>,
    pub qf2_values: Option<f64>,
    pub qf_corr: Option<f64>,
    pub qf1_loss: Option<f64>,
    pub qf2_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub alpha: Option<f64>,
    pub alpha_loss: Option<f64>,
    pub entropy: Option<f64>,
    pub env_steps_per_s: f64,
    pub updates_per_s: f64,
    pub ms_per_update: Option<f64>,
}

fn log_record(m: &mut MetricsWriter, r: &Record) -> Result<()> {
    let (s, w) = (r.step, r.wall_s);
    m.log(
        "/eval",
        s,
        w,
        &[
            ("eval_return_mean", Some(r.eval_return_mean)),
            ("eval_return_min", Some(r.eval_return_min)),
            ("eval_return_max", Some(r.eval_return_max)),
            ("eval_length", Some(r.eval_length)),
            ("success_rate", r.success_rate),
        ],
    )?;
    m.log(
        "/update",
        s,
        w,
        &[
            ("updates", Some(r.updates as f64)),
            ("qf1_values", r.qf1_values),
            ("qf2_values", r.qf2_values),
            ("qf_corr", r.qf_corr),
            ("qf1_loss", r.qf1_loss),
            ("qf2_loss", r.qf2_loss),
            ("actor_loss", r.actor_loss),
            ("alpha", r.alpha),
            ("alpha_loss", r.alpha_loss),
            ("entropy", r.entropy),
        ],
    )?;
    m.log(
        "/perf",
        s,
        w,
        &[
            ("env_steps_per_s", Some(r.env_steps_per_s)),
            ("updates_per_s", Some(r.updates_per_s)),
            ("ms_per_update", r.ms_per_update),
        ],
    )
}

/// Mean of the `Some` values of a field over a window's updates.
enum Replay {
    Episodes(EpisodeBuffer),
    Transitions(TransitionBuffer),
}

/// Seed of training episode `i` (every episode is reseeded, so a resumed run replays exactly).
fn episode_seed(seed: u64, i: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(i.wrapping_mul(0xBF58_476D_1CE4_E5B9)) ^ 0x7EA1
}

/// Seed of episode `j` of evaluation `k`: a stream of its own, apart from training's.
fn eval_seed(seed: u64, k: u64, j: u64) -> u64 {
    episode_seed(seed ^ 0x5EED_E7A1_0000_0001, k.wrapping_mul(1 << 20).wrapping_add(j))
}

/// One deterministic episode from `seed` (the policy's state reset first): return, length and
/// whether it succeeded (None when the env has no success signal). A recorder `on_step(t, obs,
/// state, action, step, policy, env)` sees each step with the env's state before it; without
/// one, no state is read.
pub(crate) type OnStep<'a, B> =
    dyn FnMut(usize, &[f64], Vec<f64>, &[f64], &rocp_envs::Step, &Acting<B>, &dyn rocp_envs::Env) -> Result<()> + 'a;

pub(crate) fn eval_episode<B: Backend>(
    be: &B,
    agent: &mut Agent<B>,
    policy: &mut Acting<B>,
    env: &mut dyn rocp_envs::Env,
    seed: u64,
    mut on_step: Option<&mut OnStep<'_, B>>,
) -> Result<(f64, usize, Option<bool>)> {
    let mut obs = env.reset(Some(seed));
    policy.reset(be, agent);
    let (mut ret, mut len, mut success) = (0.0, 0usize, None);
    loop {
        let state = on_step.is_some().then(|| env.state());
        let a = policy.act(be, agent, &obs, true);
        let st = env.step(&a).map_err(|e| anyhow!("evaluation: {e}"))?;
        if let (Some(f), Some(state)) = (on_step.as_mut(), state) {
            f(len, &obs, state, &a, &st, policy, &*env)?;
        }
        ret += st.reward;
        len += 1;
        if let Some(s) = st.info.success {
            success = Some(success.unwrap_or(false) | s);
        }
        obs = st.obs;
        if st.terminated || st.truncated {
            return Ok((ret, len, success));
        }
    }
}

/// Deterministic evaluation `k`: `episodes` episodes of the current actor; (mean, min, max
/// return, mean length, success rate).
#[allow(clippy::too_many_arguments)]
fn evaluate<B: Backend>(
    be: &B,
    agent: &mut Agent<B>,
    s: usize,
    env: &mut dyn rocp_envs::Env,
    seed: u64,
    k: u64,
    episodes: usize,
    acting: ActingDevice,
) -> Result<(f64, f64, f64, f64, Option<f64>)> {
    let mut policy = Acting::new(be, agent, s, acting);
    let (mut rets, mut lens, mut succ, mut has_succ) = (vec![], vec![], 0usize, false);
    for j in 0..episodes {
        let (ret, len, ok) = eval_episode(be, agent, &mut policy, env, eval_seed(seed, k, j as u64), None)?;
        has_succ |= ok.is_some();
        succ += ok.unwrap_or(false) as usize;
        rets.push(ret);
        lens.push(len as f64);
    }
    let n = rets.len().max(1) as f64;
    Ok((
        rets.iter().sum::<f64>() / n,
        rets.iter().cloned().fold(f64::INFINITY, f64::min),
        rets.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        lens.iter().sum::<f64>() / n,
        has_succ.then(|| succ as f64 / n),
    ))
}

/// The loop's own state for one seed (what a checkpoint's state.json holds besides the agent
/// and the replay buffer). Checkpoints may fall inside an episode: the open episode's actions
/// are kept so a resume replays the environment (episodes are reseeded, so this is exact).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct LoopState {
    /// Environment steps taken.
    step: u64,
    /// Training episodes finished.
    episodes: u64,
    /// Evaluations done.
    evals: u64,
    wall_s: f64,
    replay_rng: (u64, u64, usize),
    warm_rng: (u64, u64, usize),
    /// The open statistics window.
    win_rets: Vec<f64>,
    win_lens: Vec<f64>,
    /// Updates in the open window (their statistics accumulate on the device: `Agent::take_stats`).
    #[serde(default)]
    win_updates: u64,
    win_steps: u64,
    win_update_s: f64,
    /// The open episode: its return so far and the actions taken (empty at a boundary).
    #[serde(default)]
    ep_ret: f64,
    #[serde(default)]
    ep_actions: Vec<Vec<f64>>,
}

impl Replay {
    fn save(&self, path: &Path) -> Result<()> {
        match self {
            Replay::Episodes(r) => r.save(path),
            Replay::Transitions(r) => r.save(path),
        }
    }
    fn load(&mut self, path: &Path) -> Result<()> {
        match self {
            Replay::Episodes(r) => r.load(path),
            Replay::Transitions(r) => r.load(path),
        }
    }
}

/// Where one seed stands.
#[derive(Clone, Debug, PartialEq)]
pub enum SeedStatus {
    Running,
    /// Reached its step budget.
    Finished,
    /// Stopped by a signal, with a checkpoint at the step it reached.
    Stopped,
    /// Stopped by a non-finite loss or parameter: the message, and the last good checkpoint.
    Diverged(String, Option<PathBuf>),
}

/// What a run ends with, per seed.
pub struct Outcome {
    pub seed: u64,
    pub records: Vec<Record>,
    pub out_dir: Option<PathBuf>,
    pub status: SeedStatus,
    /// The final actor's evaluation (`final_eval_episodes`), kept in the run's `final-eval.json`.
    pub final_eval: Option<eval::SavedEval>,
}

/// Set by SIGINT/SIGTERM (see `main.rs`): the loop finishes the current step, checkpoints every
/// seed, flushes the metrics and returns with [`SeedStatus::Stopped`].
pub static STOP: std::sync::LazyLock<std::sync::Arc<std::sync::atomic::AtomicBool>> =
    std::sync::LazyLock::new(Default::default);

fn stop_requested() -> bool {
    STOP.load(std::sync::atomic::Ordering::SeqCst)
}

/// Name of a batched run's seed folder inside its parent.
pub fn seed_dir_name(seed: u64) -> String {
    format!("seed-{seed}")
}

/// The seed folders trained together with `dir` (its `batch.json`), else just `dir`.
fn batch_members(dir: &Path) -> Vec<PathBuf> {
    let listed =
        std::fs::read_to_string(dir.join("batch.json")).ok().and_then(|t| serde_json::from_str::<Vec<String>>(&t).ok());
    match (listed, dir.parent()) {
        (Some(names), Some(parent)) if names.len() > 1 => names.iter().map(|n| parent.join(n)).collect(),
        _ => vec![dir.to_path_buf()],
    }
}

/// Everything one seed owns: its environments, replay, generators, acting copy, loop
/// counters and outputs.
struct SeedRun<B: Backend> {
    cfg: Config,
    dir: Option<PathBuf>,
    env: Box<dyn rocp_envs::Env>,
    eval_env: Box<dyn rocp_envs::Env>,
    replay: Replay,
    replay_rng: HostRng,
    warm_rng: HostRng,
    policy: Acting<B>,
    obs: Vec<f64>,
    ls: LoopState,
    metrics: Option<MetricsWriter>,
    records: Vec<Record>,
    status: SeedStatus,
    /// The last episode ended at this step (the acting copy refreshes after the update).
    episode_ended: bool,
    win_start: Instant,
}

impl<B: Backend> SeedRun<B> {
    fn new(be: &B, agent: &Agent<B>, s: usize, cfg: Config, dir: Option<PathBuf>) -> Result<Self> {
        let env = rocp_envs::make(&cfg.env, cfg.seed).map_err(|e| anyhow!("{e}"))?;
        let eval_env = rocp_envs::make(&cfg.env, cfg.seed ^ 0x5EED_E7A1_0000_0001).map_err(|e| anyhow!("{e}"))?;
        let (od, ad) = (env.spec().obs_dim, env.spec().act_dim);
        let replay = if agent.cfg.recurrent() {
            Replay::Episodes(EpisodeBuffer::new(cfg.buffer_capacity, od, ad, cfg.episode_sampling))
        } else {
            Replay::Transitions(TransitionBuffer::new(cfg.buffer_capacity, od, ad))
        };
        let ls = LoopState {
            replay_rng: HostRng::new(cfg.seed ^ 0xB0FF_E125).position(),
            warm_rng: HostRng::new(cfg.seed ^ 0x0A11_D0FF).position(),
            ..Default::default()
        };
        Ok(SeedRun {
            replay_rng: HostRng::restore(ls.replay_rng.0, ls.replay_rng.1, ls.replay_rng.2),
            warm_rng: HostRng::restore(ls.warm_rng.0, ls.warm_rng.1, ls.warm_rng.2),
            policy: Acting::new(be, agent, s, cfg.acting_device),
            obs: Vec::new(),
            ls,
            metrics: None,
            records: Vec::new(),
            status: SeedStatus::Running,
            episode_ended: false,
            win_start: Instant::now(),
            cfg,
            dir,
            env,
            eval_env,
            replay,
        })
    }

    fn running(&self) -> bool {
        self.status == SeedStatus::Running
    }

    /// A new run's outputs: config.toml, metrics.mcap, and batch.json for batched seeds.
    fn create_outputs(&mut self, be: &B, batch: &[String]) -> Result<()> {
        let Some(dir) = &self.dir else { return Ok(()) };
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.toml"), self.cfg.to_toml())
            .with_context(|| format!("writing {}", dir.join("config.toml").display()))?;
        if batch.len() > 1 {
            std::fs::write(dir.join("batch.json"), serde_json::to_string(batch)?)?;
        }
        self.metrics = Some(MetricsWriter::create(&dir.join("metrics.mcap"), run_metadata(be, &self.cfg))?);
        Ok(())
    }

    /// Restore seed `s` from checkpoint `ckpt`: the agent's part, the replay, the counters;
    /// then replay the open episode's actions through a freshly reseeded environment and the
    /// acting copy, so the run continues exactly. Metrics logged after the checkpoint (by a
    /// killed process) are dropped.
    fn restore(&mut self, be: &B, agent: &mut Agent<B>, s: usize, ckpt: &Path, step: u64) -> Result<()> {
        let dir = self.dir.clone().expect("resuming needs a run directory");
        agent.load_seed(be, s, ckpt)?;
        self.replay.load(&ckpt.join("replay.safetensors"))?;
        self.ls = serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json"))?)
            .with_context(|| format!("{}: malformed state.json", ckpt.display()))?;
        anyhow::ensure!(self.ls.step == step, "{}: state.json disagrees with the manifest", ckpt.display());
        self.replay_rng = HostRng::restore(self.ls.replay_rng.0, self.ls.replay_rng.1, self.ls.replay_rng.2);
        self.warm_rng = HostRng::restore(self.ls.warm_rng.0, self.ls.warm_rng.1, self.ls.warm_rng.2);
        self.policy = Acting::new(be, agent, s, self.cfg.acting_device);
        let acting = ckpt.join("acting.safetensors");
        if acting.exists() {
            self.policy.load_weights(be, &acting)?;
        }
        self.obs = self.env.reset(Some(episode_seed(self.cfg.seed, self.ls.episodes)));
        let first = self.ls.step - self.ls.ep_actions.len() as u64;
        for (j, a) in self.ls.ep_actions.clone().iter().enumerate() {
            if first + j as u64 >= self.cfg.warmup_steps {
                self.policy.observe(be, agent, &self.obs, a);
            }
            let st = self.env.step(a).map_err(|e| anyhow!("{}: replaying the open episode: {e}", ckpt.display()))?;
            self.obs = st.obs;
        }
        // the kept messages go to a new file that replaces the old one only once it holds them
        // all (a failed write leaves the old metrics in place)
        let path = dir.join("metrics.mcap");
        let tmp = dir.join("metrics.mcap.tmp");
        let old = self.kept_metrics(&path, step)?;
        let mut m = MetricsWriter::create(&tmp, run_metadata(be, &self.cfg))?;
        for msg in old.iter().filter(|m| m.get("step").map(|s| s as u64 <= step).unwrap_or(false)) {
            let fields: Vec<(&str, Option<f64>)> = msg
                .fields
                .iter()
                .filter(|(k, _)| *k != "step" && *k != "wall_s")
                .map(|(k, v)| (k.as_str(), v.as_f64()))
                .collect();
            m.log(&msg.topic, msg.get("step").unwrap() as u64, msg.get("wall_s").unwrap_or(0.0), &fields)?;
        }
        m.sync()?;
        std::fs::rename(&tmp, &path).with_context(|| format!("replacing {} with {}", path.display(), tmp.display()))?;
        crate::store::sync_dir(&dir)?;
        m.path = path;
        eprintln!("resuming {} from {} (step {step})", dir.display(), ckpt.display());
        self.metrics = Some(m);
        Ok(())
    }

    /// The messages of `path` a resume from the checkpoint at `step` keeps. Nothing is lost
    /// unread: a file that cannot be read is moved aside, and one that lacks the evaluation just
    /// before the checkpoint (flushed before it was taken, so there unless the file was damaged)
    /// is copied aside, both with a warning; what is readable of it is kept.
    fn kept_metrics(&self, path: &Path, step: u64) -> Result<Vec<crate::metrics::Message>> {
        let aside = || path.with_extension(format!("mcap.unreadable-{}", crate::sweep::now_unix()));
        let old = match crate::metrics::read(path) {
            Ok((old, _)) => old,
            Err(_) if !path.exists() => {
                eprintln!("warning: {} is missing: the resumed metrics start at step {step}", path.display());
                return Ok(Vec::new());
            }
            Err(e) => {
                let to = aside();
                std::fs::rename(path, &to)
                    .with_context(|| format!("{e:#}; and moving it to {} failed", to.display()))?;
                eprintln!("warning: {e:#}; kept as {}, and the resumed metrics start at step {step}", to.display());
                return Ok(Vec::new());
            }
        };
        let last_eval = step.checked_div(self.cfg.eval_every).unwrap_or(0) * self.cfg.eval_every;
        if last_eval > 0 && !old.iter().any(|m| m.topic == "/eval" && m.get("step") == Some(last_eval as f64)) {
            let to = aside();
            std::fs::copy(path, &to).with_context(|| format!("copying {} to {}", path.display(), to.display()))?;
            eprintln!(
                "warning: {} lacks the evaluation at step {last_eval}, before the checkpoint at {step} (a damaged \
                 file?): its readable part is kept, the whole file copied to {}",
                path.display(),
                to.display()
            );
        }
        Ok(old)
    }

    /// Act (uniform random during warm-up), step the environment, store the transition; at an
    /// episode end log it and reset with the next episode's seed.
    fn act_and_store(
        &mut self,
        be: &B,
        agent: &mut Agent<B>,
        s: usize,
        spec: &rocp_envs::EnvSpec,
        wall_s: f64,
    ) -> Result<()> {
        let step = self.ls.step;
        let a: Vec<f64> = if step < self.cfg.warmup_steps {
            (0..spec.act_dim).map(|_| 2.0 * self.warm_rng.unit() - 1.0).collect()
        } else {
            self.policy.act(be, agent, &self.obs, false)
        };
        if a.iter().any(|x| !x.is_finite()) {
            // the updates diverged since the flags were last read: stop with their message
            let msg = agent
                .divergences(be)
                .swap_remove(s)
                .unwrap_or_else(|| format!("the actor's action is {a:?} at step {step}: training diverged"));
            self.diverge(msg);
            return Ok(());
        }
        let st = self.env.step(&a).map_err(|e| anyhow!("seed {}, training step {step}: {e}", self.cfg.seed))?;
        self.ls.ep_ret += if spec.id == "push-r-bump" { (st.reward > 0.0) as u8 as f64 } else { st.reward };
        self.ls.ep_actions.push(a.clone());
        let end = st.terminated || st.truncated;
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let (o32, a32, n32) = (f32s(&self.obs), f32s(&a), f32s(&st.obs));
        match &mut self.replay {
            Replay::Episodes(r) => r.push(&o32, &a32, st.reward as f32, &n32, st.terminated, end),
            Replay::Transitions(r) => r.push(&o32, &a32, st.reward as f32, &n32, st.terminated),
        }
        self.obs = st.obs;
        self.episode_ended = end;
        if end {
            let len = self.ls.ep_actions.len() as f64;
            if let Some(m) = self.metrics.as_mut() {
                let fields = [("episodic_return", Some(self.ls.ep_ret)), ("episodic_length", Some(len))];
                m.log("/train/episode", step + 1, wall_s, &fields)?;
            }
            self.ls.win_rets.push(self.ls.ep_ret);
            self.ls.win_lens.push(len);
            self.ls.ep_ret = 0.0;
            self.ls.ep_actions.clear();
            self.ls.episodes += 1;
            self.obs = self.env.reset(Some(episode_seed(self.cfg.seed, self.ls.episodes)));
        }
        Ok(())
    }

    /// A replay batch, once there is something to sample.
    fn sample(&mut self) -> Option<Batch> {
        let bs = self.cfg.batch_size;
        match &self.replay {
            Replay::Episodes(r) if r.episodes() > 0 => Some(r.sample(bs, &mut self.replay_rng)),
            Replay::Transitions(r) if !r.is_empty() => Some(r.sample(bs, &mut self.replay_rng)),
            _ => None,
        }
    }

    /// Stop this seed: a divergence, with the newest valid checkpoint it keeps.
    fn diverge(&mut self, msg: String) {
        let ckpt = self.dir.as_deref().and_then(|d| checkpoint::latest_valid(d).ok()).map(|(p, _)| p);
        let keep = ckpt.as_ref().map(|p| format!("; last good checkpoint: {}", p.display())).unwrap_or_default();
        eprintln!("seed {} stopped at step {}: {msg}{keep}", self.cfg.seed, self.ls.step);
        if let Some(dir) = &self.dir {
            let _ = std::fs::write(dir.join("failed.txt"), format!("step {}: {msg}\n", self.ls.step));
        }
        self.status = SeedStatus::Diverged(msg, ckpt);
    }

    /// Deterministic evaluation and one line of statistics: the /eval, /update and /perf
    /// messages of the window that ends here.
    fn evaluate_and_log(
        &mut self,
        be: &B,
        agent: &mut Agent<B>,
        s: usize,
        stats: Option<UpdateStats>,
        wall_s: f64,
    ) -> Result<Record> {
        let cfg = &self.cfg;
        let (mean, min, max, len, succ) = evaluate(
            be,
            agent,
            s,
            self.eval_env.as_mut(),
            cfg.seed,
            self.ls.evals,
            cfg.eval_episodes,
            cfg.acting_device,
        )?;
        self.ls.evals += 1;
        let win = self.win_start.elapsed().as_secs_f64().max(1e-9);
        let ls = &self.ls;
        let nu = ls.win_updates as usize;
        let st = stats.as_ref();
        let avg = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let rec = Record {
            step: ls.step,
            wall_s,
            train_return: avg(&ls.win_rets),
            train_length: avg(&ls.win_lens),
            eval_return_mean: mean,
            eval_return_min: min,
            eval_return_max: max,
            eval_length: len,
            success_rate: succ,
            updates: agent.updates,
            qf1_values: st.map(|s| s.qf1_values),
            qf2_values: st.and_then(|s| s.qf2_values),
            qf_corr: st.and_then(|s| s.qf_corr),
            qf1_loss: st.map(|s| s.qf1_loss),
            qf2_loss: st.and_then(|s| s.qf2_loss),
            actor_loss: st.and_then(|s| s.actor_loss),
            alpha: st.and_then(|s| s.alpha),
            alpha_loss: st.and_then(|s| s.alpha_loss),
            entropy: st.and_then(|s| s.entropy),
            env_steps_per_s: ls.win_steps as f64 / win,
            updates_per_s: nu as f64 / win,
            ms_per_update: (nu > 0).then(|| 1e3 * ls.win_update_s / nu as f64),
        };
        if let Some(m) = self.metrics.as_mut() {
            log_record(m, &rec)?;
            m.flush()?;
        }
        self.records.push(rec.clone());
        let ls = &mut self.ls;
        ls.win_rets.clear();
        ls.win_lens.clear();
        ls.win_updates = 0;
        ls.win_update_s = 0.0;
        ls.win_steps = 0;
        self.win_start = Instant::now();
        Ok(rec)
    }

    /// Write seed `s`'s checkpoint at the current step (anywhere in an episode).
    fn checkpoint(&mut self, be: &B, agent: &Agent<B>, s: usize, wall_s: f64) -> Result<()> {
        let Some(dir) = self.dir.clone() else { return Ok(()) };
        // everything logged up to this step must be on disk before the checkpoint that a
        // resume keeps it for (a kill after the checkpoint would lose it otherwise; a power
        // cut too, hence the fsync)
        if let Some(m) = self.metrics.as_mut() {
            m.sync()?;
        }
        self.ls.wall_s = wall_s;
        self.ls.replay_rng = self.replay_rng.position();
        self.ls.warm_rng = self.warm_rng.position();
        let tmp = checkpoint::begin(&dir)?;
        agent.save_seed(be, s, &tmp)?;
        self.replay.save(&tmp.join("replay.safetensors"))?;
        if !self.ls.ep_actions.is_empty() && agent.cfg.recurrent() {
            // inside an episode the recurrent agents act with the copy taken at its start
            self.policy.save_weights(be, &tmp.join("acting.safetensors"))?;
        }
        std::fs::write(tmp.join("state.json"), serde_json::to_string(&self.ls)?)
            .with_context(|| format!("writing {}", tmp.join("state.json").display()))?;
        checkpoint::commit(&dir, &tmp, self.ls.step)?;
        Ok(())
    }
}

/// What a run prints on stderr while it trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// Nothing (tests, library use).
    Quiet,
    /// A line per evaluation: for logs (Slurm's output file, a sweep task's log, `nohup`).
    Lines,
    /// A live bar with the latest evaluations in its message, and a line per evaluation above
    /// it: for a terminal.
    Bar,
}

/// Train with `cfg` on backend `be`. With `out`, the resolved config (`config.toml`), the
/// metrics (`metrics.mcap`) and checkpoints are written there. A divergence is an error (the
/// last checkpoint stays).
pub fn train<B: Backend>(be: &B, cfg: &Config, out: Option<&Path>, progress: Progress) -> Result<Outcome> {
    let mut v = train_seeds(be, cfg, &[cfg.seed], out.map(|o| vec![o.to_path_buf()]), progress)?;
    one_seed(v.remove(0))
}

/// A one-seed outcome, a divergence as an error.
fn one_seed(o: Outcome) -> Result<Outcome> {
    match &o.status {
        SeedStatus::Diverged(msg, _) => bail!("{msg}"),
        _ => Ok(o),
    }
}

/// Train the seeds `seeds` of `cfg` together in lockstep (on a device one agent batches every
/// seed's networks in the module dimension; on the CPU each seed's agent updates side by side
/// with the others on the thread pool: `algo::seeds`), each into its own run directory (`dirs`,
/// one per seed) in the one-seed format. A seed that diverges stops; the others go on.
pub fn train_seeds<B: Backend>(
    be: &B,
    cfg: &Config,
    seeds: &[u64],
    dirs: Option<Vec<PathBuf>>,
    progress: Progress,
) -> Result<Vec<Outcome>> {
    check_seeds(seeds)?;
    let cfgs: Vec<Config> = seeds.iter().map(|&s| Config { seed: s, seeds: None, ..cfg.clone() }).collect();
    let dirs = dirs.map(|d| d.into_iter().map(Some).collect()).unwrap_or_else(|| vec![None; seeds.len()]);
    anyhow::ensure!(dirs.len() == seeds.len(), "one run directory per seed");
    let paths: Vec<PathBuf> = dirs.iter().flatten().cloned().collect();
    let _locks = lock_runs(&paths)?;
    // checked again under the lock: another fresh `train` may have started there meanwhile
    for d in &paths {
        checkpoint::ensure_no_run(d)?;
    }
    let (mut learners, mut runs) = prepare(be, cfgs, dirs)?;
    let names: Vec<String> = runs
        .iter()
        .filter_map(|r| r.dir.as_ref().and_then(|d| d.file_name()).map(|n| n.to_string_lossy().to_string()))
        .collect();
    for r in &mut runs {
        r.create_outputs(be, &names)?;
        r.obs = r.env.reset(Some(episode_seed(r.cfg.seed, 0)));
    }
    run(be, &mut learners, &mut runs, progress)
}

/// Duplicates and empty seed lists are errors.
pub fn check_seeds(seeds: &[u64]) -> Result<()> {
    anyhow::ensure!(!seeds.is_empty(), "no seeds given");
    let mut sorted = seeds.to_vec();
    sorted.sort();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        bail!("seed {} is given twice: every seed of a run must differ", w[0]);
    }
    Ok(())
}

/// The lock file in a run directory, held by the process that trains the run.
pub const RUN_LOCK: &str = "run.lock";

/// Hold each run directory's `run.lock` (creating the directory) for as long as the returned
/// files live, so that no second process writes into a run being trained: a `train --resume` of
/// it, a fresh `train --out` there or a sweep's retry stops with who holds it. The OS releases
/// the locks when the process ends, however it ends.
fn lock_runs(dirs: &[PathBuf]) -> Result<Vec<std::fs::File>> {
    let mut held = Vec::new();
    for d in dirs {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        let path = d.join(RUN_LOCK);
        match crate::lock::try_lock(&path, crate::lock::LOOK_WAIT)? {
            Some(f) => held.push(f),
            None => bail!(
                "{d} is being trained by another process ({who}); `rocp-gpu status {d}` shows how far it is. \
                 Stop that process first (Ctrl-C or SIGTERM: it checkpoints, and `rocp-gpu train --resume {d}` \
                 continues it)",
                d = d.display(),
                who = crate::lock::holder(&path).unwrap_or_else(|| "its pid is not written".into())
            ),
        }
    }
    Ok(held)
}

/// Continue the run in `run_dir` from its newest valid checkpoint, to its configured `steps`.
/// A seed folder of a batched run resumes all of its seeds together; so does the folder that
/// holds them. Metrics logged after that checkpoint (by a killed process) are dropped and
/// logged again.
pub fn resume<B: Backend>(be: &B, run_dir: &Path, progress: Progress) -> Result<Vec<Outcome>> {
    let mut groups: Vec<Vec<PathBuf>> = Vec::new();
    if run_dir.join("config.toml").exists() {
        groups.push(batch_members(run_dir));
    } else {
        // the parent of batched seed folders: every seed folder, grouped by batch
        let mut subs: Vec<PathBuf> = std::fs::read_dir(run_dir)
            .with_context(|| format!("{}: not a run directory", run_dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("config.toml").exists())
            .collect();
        subs.sort();
        if subs.is_empty() {
            bail!("{}: not a run directory (no config.toml in it or in its subfolders)", run_dir.display());
        }
        for d in subs {
            if !groups.iter().flatten().any(|g| *g == d) {
                groups.push(batch_members(&d));
            }
        }
    }
    let mut all = Vec::new();
    for dirs in groups {
        all.extend(resume_group(be, &dirs, progress)?);
    }
    Ok(all)
}

/// Resume seed folders trained together: each from its checkpoint at the newest step that all
/// of them have (diverged seeds, marked by `failed.txt`, stay stopped).
fn resume_group<B: Backend>(be: &B, dirs: &[PathBuf], progress: Progress) -> Result<Vec<Outcome>> {
    let mut cfgs = Vec::new();
    let mut live_dirs = Vec::new();
    let mut failed = Vec::new();
    for d in dirs {
        let cfg = Config::of_run(d)?;
        if d.join("failed.txt").exists() {
            let why = std::fs::read_to_string(d.join("failed.txt")).unwrap_or_default();
            eprintln!("{}: seed {} diverged earlier ({}); not resumed", d.display(), cfg.seed, why.trim());
            failed.push(Outcome {
                seed: cfg.seed,
                records: vec![],
                out_dir: Some(d.clone()),
                status: SeedStatus::Diverged(why.trim().to_string(), None),
                final_eval: None,
            });
            continue;
        }
        cfgs.push(cfg);
        live_dirs.push(d.clone());
    }
    if cfgs.is_empty() {
        return Ok(failed);
    }
    let _locks = lock_runs(&live_dirs)?;
    let base = Config { seed: 0, ..cfgs[0].clone() };
    for (c, d) in cfgs.iter().zip(&live_dirs) {
        anyhow::ensure!(
            Config { seed: 0, ..c.clone() } == base,
            "{}: its config differs from {} beyond the seed; they cannot resume together",
            d.display(),
            live_dirs[0].display()
        );
    }
    // the newest checkpoint step every seed has
    let mut per_seed = Vec::new();
    for d in &live_dirs {
        per_seed.push(checkpoint::valid_steps(d)?);
    }
    let common = per_seed[0]
        .iter()
        .rev()
        .find(|(s, _)| per_seed.iter().all(|v| v.iter().any(|(t, _)| t == s)))
        .map(|(s, _)| *s)
        .ok_or_else(|| anyhow!("{}: its seeds have no checkpoint step in common", live_dirs[0].display()))?;
    let (mut learners, mut runs) = prepare(be, cfgs, live_dirs.iter().cloned().map(Some).collect())?;
    for (s, r) in runs.iter_mut().enumerate() {
        let ckpt = per_seed[s].iter().find(|(t, _)| *t == common).unwrap().1.clone();
        let (agent, i) = learners.seed_mut(s);
        r.restore(be, agent, i, &ckpt, common)?;
    }
    let mut out = run(be, &mut learners, &mut runs, progress)?;
    out.extend(failed);
    Ok(out)
}

/// The agents of `cfgs` (one config per seed; batched on a device, one per seed on the CPU, see
/// `algo::seeds`) and each seed's state.
fn prepare<B: Backend>(
    be: &B,
    cfgs: Vec<Config>,
    dirs: Vec<Option<PathBuf>>,
) -> Result<(Learners<B>, Vec<SeedRun<B>>)> {
    let acfg = cfgs[0].agent()?;
    let spec = *rocp_envs::spec_of(&cfgs[0].env).map_err(|e| anyhow!("{e}"))?;
    let t_max = if acfg.recurrent() { spec.max_steps } else { 1 };
    let agent_seeds: Vec<u64> = cfgs.iter().map(|c| c.seed.wrapping_mul(0x9E37_79B9).wrapping_add(17)).collect();
    let learners = Learners::new(
        be,
        cfgs[0].seed_layout,
        acfg,
        spec.obs_dim,
        spec.act_dim,
        t_max,
        cfgs[0].batch_size,
        &agent_seeds,
    );
    let mut runs = Vec::new();
    for (s, (cfg, dir)) in cfgs.into_iter().zip(dirs).enumerate() {
        let (agent, i) = learners.seed(s);
        runs.push(SeedRun::new(be, agent, i, cfg, dir)?);
    }
    Ok((learners, runs))
}

/// The paper's protocol over every seed in lockstep: act, store, update, evaluate, checkpoint.
fn run<B: Backend>(
    be: &B,
    learners: &mut Learners<B>,
    runs: &mut [SeedRun<B>],
    progress: Progress,
) -> Result<Vec<Outcome>> {
    let cfg = runs[0].cfg.clone();
    let spec = *runs[0].env.spec();
    let recurrent = learners.cfg().recurrent();
    let mut step = runs[0].ls.step;
    let start = Instant::now() - std::time::Duration::from_secs_f64(runs[0].ls.wall_s);
    let bar = progress_bar(progress == Progress::Bar, cfg.steps, step);
    if progress != Progress::Quiet {
        eprintln!("acting on: {}", runs[0].policy.describe(be));
        if runs.len() > 1 {
            eprintln!("seeds: {} ({})", runs.len(), learners.describe());
        }
    }
    let every = cfg.checkpoint_every.max(1);
    let fault = fault_injection();
    let hold_at = hold_step();
    while step < cfg.steps && runs.iter().any(|r| r.running()) {
        // act and store
        let wall = start.elapsed().as_secs_f64();
        for (s, r) in runs.iter_mut().enumerate().filter(|(_, r)| r.running()) {
            let (agent, i) = learners.seed_mut(s);
            r.act_and_store(be, agent, i, &spec, wall)?;
        }
        // one update of every seed
        if step >= cfg.warmup_steps {
            let batches: Vec<Option<Batch>> =
                runs.iter_mut().map(|r| if r.running() { r.sample() } else { None }).collect();
            let t0 = Instant::now();
            learners.update_seeds(be, &batches.iter().map(Option::as_ref).collect::<Vec<_>>(), true);
            let dt = t0.elapsed().as_secs_f64();
            for (r, _) in runs.iter_mut().zip(&batches).filter(|(_, b)| b.is_some()) {
                r.ls.win_updates += 1;
                r.ls.win_update_s += dt;
            }
        }
        if let Some((seed, at)) = fault.filter(|&(_, at)| at == step) {
            if let Some(s) = runs.iter().position(|r| r.cfg.seed == seed) {
                eprintln!("ROCP_FAULT: poisoning seed {seed}'s critic after step {at}");
                learners.poison_seed(be, s);
            }
        }
        // MLP agents act with the current weights; recurrent agents with a copy refreshed at
        // episode ends (the reference's acting copy, fixed within an episode). The refresh
        // follows this step's update, so a checkpoint holds the acting weights.
        for (s, r) in runs.iter_mut().enumerate().filter(|(_, r)| r.running()) {
            if r.episode_ended || !recurrent {
                r.policy.refresh(be, learners.seed(s).0);
            }
            r.ls.win_steps += 1;
            r.ls.step += 1;
        }
        step += 1;
        bar.inc(1);
        // evaluate
        if step.is_multiple_of(cfg.eval_every) || step == cfg.steps {
            // the window's statistics and divergence flags: the one read of the window
            let window = learners.take_stats(be);
            let bad = learners.parameter_check_seeds(be);
            let wall = start.elapsed().as_secs_f64();
            let several = runs.len() > 1;
            for ((s, r), win) in runs.iter_mut().enumerate().zip(window).filter(|((_, r), _)| r.running()) {
                let stats = match win {
                    SeedUpdate::Diverged(msg) => {
                        r.diverge(msg);
                        continue;
                    }
                    SeedUpdate::Stats(st) => Some(st),
                    SeedUpdate::Skipped => None,
                };
                if let Some(msg) = &bad[s] {
                    r.diverge(msg.clone());
                    continue;
                }
                let (agent, i) = learners.seed_mut(s);
                let rec = r.evaluate_and_log(be, agent, i, stats, wall)?;
                let line = || format_record(&rec, several.then_some(r.cfg.seed));
                match progress {
                    Progress::Bar => bar.println(line()),
                    Progress::Lines => eprintln!("{}", line()),
                    Progress::Quiet => {}
                }
            }
            bar.set_message(eval_message(runs));
        }
        // checkpoint: every `checkpoint_every` steps, at the end, and on a stop signal
        let stop = stop_requested();
        if step.is_multiple_of(every) || step == cfg.steps || stop {
            let wall = start.elapsed().as_secs_f64();
            // a seed that diverged since the last evaluation keeps its previous checkpoint
            for (r, bad) in runs.iter_mut().zip(learners.divergences(be)) {
                if let (Some(msg), true) = (bad, r.running()) {
                    r.diverge(msg);
                }
            }
            for (s, r) in runs.iter_mut().enumerate().filter(|(_, r)| r.running()) {
                let (agent, i) = learners.seed(s);
                r.checkpoint(be, agent, i, wall)?;
            }
        }
        if stop {
            bar.finish_and_clear();
            for r in runs.iter_mut().filter(|r| r.running()) {
                r.status = SeedStatus::Stopped;
                if let Some(dir) = &r.dir {
                    eprintln!("stopped at step {step}: checkpoint and metrics in {}", dir.display());
                }
            }
            if let Some(dir) = runs.iter().find_map(|r| r.dir.as_ref()) {
                let target = if runs.len() > 1 { dir.parent().unwrap_or(dir) } else { dir };
                eprintln!("resume with: rocp-gpu train --resume {}", target.display());
            }
            break;
        }
        if hold_at == Some(step) {
            hold(runs, step);
        }
    }
    bar.finish_and_clear();
    let mut out = Vec::new();
    for r in runs.iter_mut() {
        if r.running() {
            r.status = SeedStatus::Finished;
        }
        if let Some(m) = r.metrics.take() {
            m.finish()?;
        }
        // the final actor over many episodes, from the final checkpoint, as `eval --save` does it
        let final_eval = match (&r.dir, &r.status) {
            (Some(dir), SeedStatus::Finished) if r.cfg.final_eval_episodes > 0 => {
                if !matches!(progress, Progress::Quiet) {
                    eprintln!(
                        "seed {}: evaluating the final actor on {} episodes",
                        r.cfg.seed, r.cfg.final_eval_episodes
                    );
                }
                let n = r.cfg.final_eval_episodes;
                let saved = eval::eval_checkpoint(be, dir, n, 0, None)
                    .and_then(|e| e.to_saved(be, dir, 0))
                    .and_then(|s| s.save(dir).map(|_| s));
                // the run itself is complete: a failed evaluation is a warning, and can be redone
                saved
                    .map_err(|e| {
                        eprintln!(
                            "warning: seed {}: the final evaluation failed: {e:#}; retry it with `rocp-gpu eval --checkpoint {} --episodes {n} --save`",
                            r.cfg.seed,
                            dir.display()
                        )
                    })
                    .ok()
            }
            _ => None,
        };
        out.push(Outcome {
            seed: r.cfg.seed,
            records: std::mem::take(&mut r.records),
            out_dir: r.dir.clone(),
            status: r.status.clone(),
            final_eval,
        });
    }
    Ok(out)
}

/// `ROCP_FAULT=SEED@STEP`: make that seed's critic non-finite after that step (tests of the
/// divergence handling; README "Environment variables").
fn fault_injection() -> Option<(u64, u64)> {
    let v = std::env::var("ROCP_FAULT").ok()?;
    let (s, t) = v.split_once('@')?;
    Some((s.trim().parse().ok()?, t.trim().parse().ok()?))
}

/// `ROCP_HOLD=STEP`: stop working after that step until killed or asked to stop (tests that
/// signal a run at a known point of an episode, however fast the machine; README "Environment
/// variables").
fn hold_step() -> Option<u64> {
    std::env::var("ROCP_HOLD").ok()?.trim().parse().ok()
}

/// Announce the hold with a file `held` in every seed's run folder (what the test waits for),
/// then wait. Nothing is flushed first: a kill finds what it would have found at this step. A
/// stop request (SIGTERM, SIGINT) ends the wait, and the loop stops at the next step.
fn hold<B: Backend>(runs: &[SeedRun<B>], step: u64) {
    for d in runs.iter().filter_map(|r| r.dir.as_ref()) {
        let _ = std::fs::write(d.join("held"), step.to_string());
    }
    eprintln!("ROCP_HOLD: holding after step {step}");
    while !stop_requested() {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

fn progress_bar(show: bool, steps: u64, at: u64) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(steps);
    b.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b.set_position(at);
    b
}

/// The bar's message: the latest evaluation return of every seed.
fn eval_message<B: Backend>(runs: &[SeedRun<B>]) -> String {
    let one = |r: &SeedRun<B>| match (&r.status, r.records.last()) {
        (SeedStatus::Diverged(..), _) => "diverged".to_string(),
        (_, Some(rec)) => format!("{:.1}", rec.eval_return_mean),
        (_, None) => "-".to_string(),
    };
    if runs.len() == 1 {
        format!("eval {}", one(&runs[0]))
    } else {
        let v: Vec<String> = runs.iter().map(|r| format!("s{} {}", r.cfg.seed, one(r))).collect();
        format!("eval {}", v.join(" | "))
    }
}

fn format_record(rec: &Record, seed: Option<u64>) -> String {
    format!(
        "{}step {:>8}  eval {:>9.2} [{:.1}, {:.1}]  train {:>9}  q1 {:>8}  {:.0} steps/s  {} ms/update",
        seed.map(|s| format!("seed {s:<3} ")).unwrap_or_default(),
        rec.step,
        rec.eval_return_mean,
        rec.eval_return_min,
        rec.eval_return_max,
        rec.train_return.map(|r| format!("{r:.2}")).unwrap_or("-".into()),
        rec.qf1_values.map(|q| format!("{q:.2}")).unwrap_or("-".into()),
        rec.env_steps_per_s,
        rec.ms_per_update.map(|m| format!("{m:.2}")).unwrap_or("-".into())
    )
}

fn run_metadata<B: Backend>(be: &B, cfg: &Config) -> std::collections::BTreeMap<String, String> {
    [
        ("config", cfg.to_toml()),
        ("algo", cfg.algo.clone()),
        ("env", cfg.env.clone()),
        ("seed", cfg.seed.to_string()),
        ("device", be.describe()),
        ("version", env!("CARGO_PKG_VERSION").to_string()),
        ("git_revision", env!("ROCP_GIT_REV").to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}
