//! The paper's training loop: random warm-up, then one update per environment step;
//! every `eval_every` steps, `eval_episodes` deterministic episodes on a separate environment
//! instance with its own seed stream, and one line of statistics.

pub mod config;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context, Result};

pub use config::Config;

use crate::algo::agent::{Policy, UpdateStats};
use crate::algo::Agent;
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
        &[("env_steps_per_s", Some(r.env_steps_per_s)), ("updates_per_s", Some(r.updates_per_s)), ("ms_per_update", r.ms_per_update)],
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

/// Deterministic evaluation: `episodes` episodes of the current actor; (mean, min, max return,
/// mean length, success rate).
fn evaluate<B: Backend>(
    be: &B,
    agent: &mut Agent<B>,
    env: &mut dyn rocp_envs::Env,
    episodes: usize,
) -> Result<(f64, f64, f64, f64, Option<f64>)> {
    let mut policy: Policy<B> = agent.policy(be);
    let (mut rets, mut lens, mut succ, mut has_succ) = (vec![], vec![], 0usize, false);
    for _ in 0..episodes {
        let mut obs = env.reset(None);
        agent.reset(be, &mut policy);
        let (mut ret, mut len, mut ok) = (0.0, 0usize, false);
        loop {
            let a = agent.act(be, &mut policy, &obs, true);
            let st = env.step(&a).map_err(|e| anyhow!("evaluation: {e}"))?;
            ret += st.reward;
            len += 1;
            if let Some(s) = st.info.success {
                has_succ = true;
                ok |= s;
            }
            obs = st.obs;
            if st.terminated || st.truncated {
                break;
            }
        }
        succ += ok as usize;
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

/// Train with `cfg` on backend `be`. With `out`, the resolved config (`config.toml`) and the
/// metrics (`metrics.mcap`) are written there. `progress` shows a live bar on a terminal.
pub fn train<B: Backend>(be: &B, cfg: &Config, out: Option<&Path>, progress: bool) -> Result<Outcome> {
    let acfg = cfg.agent()?;
    let mut env = rocp_envs::make(&cfg.env, cfg.seed).map_err(|e| anyhow!("{e}"))?;
    // The evaluation instance has its own seed stream.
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
    let mut rng = HostRng::new(cfg.seed ^ 0xB0FF_E125);
    let mut warm_rng = HostRng::new(cfg.seed ^ 0x0A11_D0FF);
    let mut metrics = match out {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            std::fs::write(dir.join("config.toml"), cfg.to_toml())?;
            let meta: std::collections::BTreeMap<String, String> = [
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
            .collect();
            Some(MetricsWriter::create(&dir.join("metrics.mcap"), meta)?)
        }
        None => None,
    };
    let bar = if progress {
        let b = indicatif::ProgressBar::new(cfg.steps);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let mut policy = agent.policy(be);
    let mut obs = env.reset(Some(cfg.seed));
    let (mut ep_ret, mut ep_len) = (0.0, 0usize);
    let (mut win_rets, mut win_lens, mut win_stats) = (vec![], vec![], vec![]);
    let mut records = Vec::new();
    let start = Instant::now();
    let (mut win_start, mut win_update_s, mut win_steps) = (Instant::now(), 0.0f64, 0u64);
    for step in 0..cfg.steps {
        let a: Vec<f64> = if step < cfg.warmup_steps {
            (0..ad).map(|_| 2.0 * warm_rng.unit() - 1.0).collect()
        } else {
            agent.act(be, &mut policy, &obs, false)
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
            win_rets.push(ep_ret);
            win_lens.push(ep_len as f64);
            ep_ret = 0.0;
            ep_len = 0;
            obs = env.reset(None);
        }
        // acting weights: refreshed at episode ends for recurrent agents (the reference's
        // acting copy, fixed within an episode), after every update for MLP agents
        if end {
            agent.refresh(be, &mut policy);
        }
        if step >= cfg.warmup_steps {
            let batch = match &replay {
                Replay::Episodes(r) if r.episodes() > 0 => Some(r.sample(cfg.batch_size, &mut rng)),
                Replay::Transitions(r) if !r.is_empty() => Some(r.sample(cfg.batch_size, &mut rng)),
                _ => None,
            };
            if let Some(batch) = batch {
                let t0 = Instant::now();
                win_stats.push(agent.update(be, &batch)?);
                win_update_s += t0.elapsed().as_secs_f64();
                if !recurrent {
                    agent.refresh(be, &mut policy);
                }
            }
        }
        bar.inc(1);
        win_steps += 1;
        if (step + 1) % cfg.eval_every == 0 || step + 1 == cfg.steps {
            agent.parameter_check(be)?;
            let (mean, min, max, len, succ) = evaluate(be, &mut agent, eval_env.as_mut(), cfg.eval_episodes)?;
            let win = win_start.elapsed().as_secs_f64().max(1e-9);
            let nu = win_stats.len();
            let rec = Record {
                step: step + 1,
                wall_s: start.elapsed().as_secs_f64(),
                train_return: (!win_rets.is_empty()).then(|| win_rets.iter().sum::<f64>() / win_rets.len() as f64),
                train_length: (!win_lens.is_empty()).then(|| win_lens.iter().sum::<f64>() / win_lens.len() as f64),
                eval_return_mean: mean,
                eval_return_min: min,
                eval_return_max: max,
                eval_length: len,
                success_rate: succ,
                updates: agent.updates,
                qf1_values: mean_of(&win_stats, |s| Some(s.qf1_values)),
                qf2_values: mean_of(&win_stats, |s| s.qf2_values),
                qf_corr: mean_of(&win_stats, |s| s.qf_corr),
                qf1_loss: mean_of(&win_stats, |s| Some(s.qf1_loss)),
                qf2_loss: mean_of(&win_stats, |s| s.qf2_loss),
                actor_loss: mean_of(&win_stats, |s| s.actor_loss),
                alpha: mean_of(&win_stats, |s| s.alpha),
                alpha_loss: mean_of(&win_stats, |s| s.alpha_loss),
                entropy: mean_of(&win_stats, |s| s.entropy),
                env_steps_per_s: win_steps as f64 / win,
                updates_per_s: nu as f64 / win,
                ms_per_update: (nu > 0).then(|| 1e3 * win_update_s / nu as f64),
            };
            bar.set_message(format!("eval {mean:.1}"));
            let line = format!(
                "step {:>8}  eval {:>9.2} [{:.1}, {:.1}]  train {:>9}  q1 {:>8}  {:.0} steps/s  {} ms/update",
                rec.step,
                mean,
                min,
                max,
                rec.train_return.map(|r| format!("{r:.2}")).unwrap_or("-".into()),
                rec.qf1_values.map(|q| format!("{q:.2}")).unwrap_or("-".into()),
                rec.env_steps_per_s,
                rec.ms_per_update.map(|m| format!("{m:.2}")).unwrap_or("-".into())
            );
            if progress {
                bar.println(line);
            }
            if let Some(m) = metrics.as_mut() {
                log_record(m, &rec)?;
                m.flush()?;
            }
            records.push(rec);
            win_rets.clear();
            win_lens.clear();
            win_stats.clear();
            win_start = Instant::now();
            win_update_s = 0.0;
            win_steps = 0;
        }
    }
    bar.finish_and_clear();
    if let Some(m) = metrics {
        m.finish()?;
    }
    Ok(Outcome { records, out_dir: out.map(Path::to_path_buf) })
}
