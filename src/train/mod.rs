//! The paper's training loop: random warm-up, then one update per environment step;
//! every `eval_every` steps, `eval_episodes` deterministic episodes on a separate environment
//! instance with its own seed stream, and one line of statistics.

pub mod checkpoint;
pub mod config;
pub mod eval;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};

pub use config::Config;

use crate::algo::agent::UpdateStats;
use crate::algo::{Acting, ActingDevice, Agent};
use crate::backend::Backend;
use crate::metrics::MetricsWriter;
use crate::nn::HostRng;
use crate::replay::{EpisodeBuffer, TransitionBuffer};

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
fn mean_of(stats: &[UpdateStats], f: impl Fn(&UpdateStats) -> Option<f64>) -> Option<f64> {
    let v: Vec<f64> = stats.iter().filter_map(&f).filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

enum Replay {
    Episodes(EpisodeBuffer),
    Transitions(TransitionBuffer),
}

/// What a run ends with.
pub struct Outcome {
    pub records: Vec<Record>,
    pub out_dir: Option<PathBuf>,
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
fn evaluate<B: Backend>(
    be: &B,
    agent: &mut Agent<B>,
    env: &mut dyn rocp_envs::Env,
    seed: u64,
    k: u64,
    episodes: usize,
    acting: ActingDevice,
) -> Result<(f64, f64, f64, f64, Option<f64>)> {
    let mut policy = Acting::new(be, agent, acting);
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

/// The loop's own state at an episode boundary (what a checkpoint's state.json holds besides
/// the agent and the replay buffer).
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
    win_stats: Vec<UpdateStats>,
    win_steps: u64,
    win_update_s: f64,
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

/// Train with `cfg` on backend `be`. With `out`, the resolved config (`config.toml`), the
/// metrics (`metrics.mcap`) and checkpoints are written there. `progress` shows a live bar.
pub fn train<B: Backend>(be: &B, cfg: &Config, out: Option<&Path>, progress: bool) -> Result<Outcome> {
    run(be, cfg, out, progress, false)
}

/// Continue the run in `run_dir` from its newest valid checkpoint, to its configured `steps`.
/// Metrics logged after that checkpoint (by a killed process) are dropped and logged again.
pub fn resume<B: Backend>(be: &B, run_dir: &Path, progress: bool) -> Result<Outcome> {
    let cfg = Config::resolve(None, None, Some(&run_dir.join("config.toml")), &[])?;
    run(be, &cfg, Some(run_dir), progress, true)
}

fn run<B: Backend>(be: &B, cfg: &Config, out: Option<&Path>, progress: bool, resuming: bool) -> Result<Outcome> {
    let acfg = cfg.agent()?;
    let mut env = rocp_envs::make(&cfg.env, cfg.seed).map_err(|e| anyhow!("{e}"))?;
    let mut eval_env = rocp_envs::make(&cfg.env, cfg.seed ^ 0x5EED_E7A1_0000_0001).map_err(|e| anyhow!("{e}"))?;
    let spec = env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let recurrent = acfg.recurrent();
    let t_max = if recurrent { spec.max_steps } else { 1 };
    let mut agent =
        Agent::new(be, acfg, od, ad, t_max, cfg.batch_size, cfg.seed.wrapping_mul(0x9E37_79B9).wrapping_add(17));
    let mut replay = if recurrent {
        Replay::Episodes(EpisodeBuffer::new(cfg.buffer_capacity, od, ad, cfg.episode_sampling))
    } else {
        Replay::Transitions(TransitionBuffer::new(cfg.buffer_capacity, od, ad))
    };
    let mut ls = LoopState {
        replay_rng: HostRng::new(cfg.seed ^ 0xB0FF_E125).position(),
        warm_rng: HostRng::new(cfg.seed ^ 0x0A11_D0FF).position(),
        ..Default::default()
    };
    let mut metrics = None;
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("metrics.mcap");
        if resuming {
            let (ckpt, step) = checkpoint::latest_valid(dir)?;
            agent.load(be, &ckpt)?;
            replay.load(&ckpt.join("replay.safetensors"))?;
            ls = serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json"))?)
                .with_context(|| format!("{}: malformed state.json", ckpt.display()))?;
            anyhow::ensure!(ls.step == step, "{}: state.json disagrees with the manifest", ckpt.display());
            // keep the metrics logged up to the checkpoint, drop what a killed run logged after it
            let (old, _) = crate::metrics::read(&path).unwrap_or_default();
            let mut m = MetricsWriter::create(&path, run_metadata(be, cfg))?;
            for msg in old.iter().filter(|m| m.get("step").map(|s| s as u64 <= step).unwrap_or(false)) {
                let fields: Vec<(&str, Option<f64>)> = msg
                    .fields
                    .iter()
                    .filter(|(k, _)| *k != "step" && *k != "wall_s")
                    .map(|(k, v)| (k.as_str(), v.as_f64()))
                    .collect();
                m.log(&msg.topic, msg.get("step").unwrap() as u64, msg.get("wall_s").unwrap_or(0.0), &fields)?;
            }
            m.flush()?;
            eprintln!("resuming {} from {} (step {step})", dir.display(), ckpt.display());
            metrics = Some(m);
        } else {
            std::fs::write(dir.join("config.toml"), cfg.to_toml())?;
            metrics = Some(MetricsWriter::create(&path, run_metadata(be, cfg))?);
        }
    }
    let mut rng = HostRng::restore(ls.replay_rng.0, ls.replay_rng.1, ls.replay_rng.2);
    let mut warm_rng = HostRng::restore(ls.warm_rng.0, ls.warm_rng.1, ls.warm_rng.2);
    let bar = if progress {
        let b = indicatif::ProgressBar::new(cfg.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(ls.step);
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let mut policy = Acting::new(be, &agent, cfg.acting_device);
    if progress {
        eprintln!("acting on: {}", policy.describe(be));
    }
    let mut obs = env.reset(Some(episode_seed(cfg.seed, ls.episodes)));
    let (mut ep_ret, mut ep_len) = (0.0, 0usize);
    let mut records = Vec::new();
    let start = Instant::now() - std::time::Duration::from_secs_f64(ls.wall_s);
    let mut win_start = Instant::now();
    let mut next_checkpoint = (ls.step / cfg.checkpoint_every.max(1) + 1) * cfg.checkpoint_every.max(1);
    while ls.step < cfg.steps {
        let step = ls.step;
        let a: Vec<f64> = if step < cfg.warmup_steps {
            (0..ad).map(|_| 2.0 * warm_rng.unit() - 1.0).collect()
        } else {
            policy.act(be, &mut agent, &obs, false)
        };
        let st = env.step(&a).map_err(|e| anyhow!("training step {step}: {e}"))?;
        ep_ret += if spec.id == "push-r-bump" { (st.reward > 0.0) as u8 as f64 } else { st.reward };
        ep_len += 1;
        let end = st.terminated || st.truncated;
        let (o32, a32, n32): (Vec<f32>, Vec<f32>, Vec<f32>) = (
            obs.iter().map(|&x| x as f32).collect(),
            a.iter().map(|&x| x as f32).collect(),
            st.obs.iter().map(|&x| x as f32).collect(),
        );
        match &mut replay {
            Replay::Episodes(r) => r.push(&o32, &a32, st.reward as f32, &n32, st.terminated, end),
            Replay::Transitions(r) => r.push(&o32, &a32, st.reward as f32, &n32, st.terminated),
        }
        obs = st.obs;
        if end {
            if let Some(m) = metrics.as_mut() {
                let fields = [("episodic_return", Some(ep_ret)), ("episodic_length", Some(ep_len as f64))];
                m.log("/train/episode", step + 1, start.elapsed().as_secs_f64(), &fields)?;
            }
            ls.win_rets.push(ep_ret);
            ls.win_lens.push(ep_len as f64);
            ep_ret = 0.0;
            ep_len = 0;
            ls.episodes += 1;
            obs = env.reset(Some(episode_seed(cfg.seed, ls.episodes)));
        }
        if step >= cfg.warmup_steps {
            let batch = match &replay {
                Replay::Episodes(r) if r.episodes() > 0 => Some(r.sample(cfg.batch_size, &mut rng)),
                Replay::Transitions(r) if !r.is_empty() => Some(r.sample(cfg.batch_size, &mut rng)),
                _ => None,
            };
            if let Some(batch) = batch {
                let t0 = Instant::now();
                ls.win_stats.push(agent.update(be, &batch)?);
                ls.win_update_s += t0.elapsed().as_secs_f64();
            }
        }
        // MLP agents act with the current weights; recurrent agents with a copy refreshed at
        // episode ends (the reference's acting copy, fixed within an episode). The refresh
        // follows this step's update, so a checkpoint at an episode end holds the acting weights.
        if end || !recurrent {
            policy.refresh(be, &agent);
        }
        bar.inc(1);
        ls.win_steps += 1;
        ls.step += 1;
        if ls.step.is_multiple_of(cfg.eval_every) || ls.step == cfg.steps {
            agent.parameter_check(be)?;
            let (mean, min, max, len, succ) =
                evaluate(be, &mut agent, eval_env.as_mut(), cfg.seed, ls.evals, cfg.eval_episodes, cfg.acting_device)?;
            ls.evals += 1;
            let win = win_start.elapsed().as_secs_f64().max(1e-9);
            let stats = &ls.win_stats;
            let nu = stats.len();
            let rec = Record {
                step: ls.step,
                wall_s: start.elapsed().as_secs_f64(),
                train_return: (!ls.win_rets.is_empty())
                    .then(|| ls.win_rets.iter().sum::<f64>() / ls.win_rets.len() as f64),
                train_length: (!ls.win_lens.is_empty())
                    .then(|| ls.win_lens.iter().sum::<f64>() / ls.win_lens.len() as f64),
                eval_return_mean: mean,
                eval_return_min: min,
                eval_return_max: max,
                eval_length: len,
                success_rate: succ,
                updates: agent.updates,
                qf1_values: mean_of(stats, |s| Some(s.qf1_values)),
                qf2_values: mean_of(stats, |s| s.qf2_values),
                qf_corr: mean_of(stats, |s| s.qf_corr),
                qf1_loss: mean_of(stats, |s| Some(s.qf1_loss)),
                qf2_loss: mean_of(stats, |s| s.qf2_loss),
                actor_loss: mean_of(stats, |s| s.actor_loss),
                alpha: mean_of(stats, |s| s.alpha),
                alpha_loss: mean_of(stats, |s| s.alpha_loss),
                entropy: mean_of(stats, |s| s.entropy),
                env_steps_per_s: ls.win_steps as f64 / win,
                updates_per_s: nu as f64 / win,
                ms_per_update: (nu > 0).then(|| 1e3 * ls.win_update_s / nu as f64),
            };
            bar.set_message(format!("eval {mean:.1}"));
            if progress {
                bar.println(format!(
                    "step {:>8}  eval {:>9.2} [{:.1}, {:.1}]  train {:>9}  q1 {:>8}  {:.0} steps/s  {} ms/update",
                    rec.step,
                    mean,
                    min,
                    max,
                    rec.train_return.map(|r| format!("{r:.2}")).unwrap_or("-".into()),
                    rec.qf1_values.map(|q| format!("{q:.2}")).unwrap_or("-".into()),
                    rec.env_steps_per_s,
                    rec.ms_per_update.map(|m| format!("{m:.2}")).unwrap_or("-".into())
                ));
            }
            if let Some(m) = metrics.as_mut() {
                log_record(m, &rec)?;
                m.flush()?;
            }
            records.push(rec);
            ls.win_rets.clear();
            ls.win_lens.clear();
            ls.win_stats.clear();
            ls.win_update_s = 0.0;
            ls.win_steps = 0;
            win_start = Instant::now();
        }
        // checkpoints at episode boundaries, so no environment state needs saving
        let at_boundary = ep_len == 0;
        if let Some(dir) = out.filter(|_| at_boundary && (ls.step >= next_checkpoint || ls.step == cfg.steps)) {
            // the metrics reach the disk before the checkpoint does: a run killed after it
            // resumes with every message logged up to it
            if let Some(m) = metrics.as_mut() {
                m.flush()?;
            }
            ls.wall_s = start.elapsed().as_secs_f64();
            ls.replay_rng = rng.position();
            ls.warm_rng = warm_rng.position();
            let tmp = checkpoint::begin(dir)?;
            agent.save(be, &tmp)?;
            replay.save(&tmp.join("replay.safetensors"))?;
            std::fs::write(tmp.join("state.json"), serde_json::to_string(&ls)?)?;
            checkpoint::commit(dir, &tmp, ls.step)?;
            while next_checkpoint <= ls.step {
                next_checkpoint += cfg.checkpoint_every.max(1);
            }
        }
    }
    bar.finish_and_clear();
    if let Some(m) = metrics {
        m.finish()?;
    }
    Ok(Outcome { records, out_dir: out.map(Path::to_path_buf) })
}
