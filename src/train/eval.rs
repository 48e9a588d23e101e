//! `rocp-gpu eval --checkpoint RUN_DIR`: run the deterministic actor of a run's newest valid
//! checkpoint, optionally recording every step.
//!
//! Recording format (`--record FILE`, MCAP, one message per step on channel `/eval/step`,
//! JSON, schema `EvalStep`): `episode`, `t` (step in the episode), `obs` (the observation the
//! action was chosen from), `action`, `reward`, `terminated`, `truncated`, `success` (push-r-bump)
//! and, for recurrent agents, `h` and `c`: the summarizer's hidden and cell states after
//! reading `obs`, one array per layer (`c` arrays are empty for GRU and VRNN). The env's full
//! physical state before the step is in `state` (names in the Metadata record `eval`); the last
//! step of each episode also holds `next_obs` and `next_state` (after it), and a watermaze
//! teleport step holds `final_pos` (the position before the teleport), so trajectories can be
//! drawn whole without re-simulating.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{anyhow, Result};

use super::{checkpoint, eval_episode, eval_seed, Config};
use crate::algo::{Acting, Agent};
use crate::backend::Backend;

pub struct EvalSummary {
    /// The step of the checkpoint that was evaluated.
    pub checkpoint_step: u64,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    pub successes: Option<usize>,
    /// Per episode: whether it succeeded (envs with a success signal) and its case (envs whose
    /// state names a `case`: push-r-bump).
    pub success: Vec<Option<bool>>,
    pub cases: Vec<Option<i64>>,
}

impl EvalSummary {
    /// Successes and episodes per case, in case order (empty without cases or successes).
    pub fn success_by_case(&self) -> Vec<(i64, usize, usize)> {
        success_by_case(self.cases.iter().copied().zip(self.success.iter().copied()))
    }

    /// This evaluation of the run in `run_dir` on `be` with seed stream `eval_seed`, as
    /// `eval --save` keeps it.
    pub fn to_saved<B: Backend>(&self, be: &B, run_dir: &Path, eval_seed: u64) -> Result<SavedEval> {
        let cfg = Config::of_run(run_dir)?;
        Ok(SavedEval {
            env: cfg.env,
            algo: cfg.algo,
            run_seed: cfg.seed,
            checkpoint_step: self.checkpoint_step,
            eval_seed,
            device: be.describe(),
            rocp_gpu: format!("{} ({})", env!("CARGO_PKG_VERSION"), env!("ROCP_GIT_REV")),
            returns: self.returns.clone(),
            lengths: self.lengths.clone(),
            success: self.success.clone(),
            cases: self.cases.clone(),
        })
    }
}

/// Where `eval --save` keeps its episodes: in the run directory, beside `metrics.mcap`, so that
/// `report` and `scripts/collect-results.sh` find it.
pub const SAVED_EVAL_FILE: &str = "final-eval.json";

/// An evaluation of a run's newest checkpoint as `eval --save` writes it (`final-eval.json`):
/// every episode's return, length and success, and what produced them. Many more episodes than
/// the 5-10 of a training evaluation give the final actor's return without their noise.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SavedEval {
    pub env: String,
    pub algo: String,
    /// The training seed of the run (its `seed` key).
    pub run_seed: u64,
    pub checkpoint_step: u64,
    /// `eval --seed`: the evaluation's seed stream (apart from every training evaluation's).
    pub eval_seed: u64,
    /// The backend the evaluation ran on (the actor's steps run where the run's `acting_device`
    /// puts them: the CPU backend by default when that is a GPU).
    pub device: String,
    /// Version and git revision of the binary that evaluated.
    pub rocp_gpu: String,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    /// Per episode; `None` for envs without a success signal.
    pub success: Vec<Option<bool>>,
    /// Per episode; `None` for envs without cases (all but push-r-bump).
    pub cases: Vec<Option<i64>>,
}

impl SavedEval {
    pub fn mean_return(&self) -> f64 {
        self.returns.iter().sum::<f64>() / self.returns.len().max(1) as f64
    }

    /// Successful episodes, for envs with a success signal.
    pub fn successes(&self) -> Option<usize> {
        self.success.iter().any(|s| s.is_some()).then(|| self.success.iter().filter(|s| **s == Some(true)).count())
    }

    pub fn success_by_case(&self) -> Vec<(i64, usize, usize)> {
        success_by_case(self.cases.iter().copied().zip(self.success.iter().copied()))
    }

    /// Write it to `run_dir/final-eval.json`, replacing an earlier one whole.
    pub fn save(&self, run_dir: &Path) -> Result<std::path::PathBuf> {
        let path = run_dir.join(SAVED_EVAL_FILE);
        crate::store::write_atomic(&path, serde_json::to_string(self)?.as_bytes())?;
        Ok(path)
    }

    /// Read `path` (a `final-eval.json`); a file that is not one, or whose lists disagree in
    /// length, is an error naming it.
    pub fn read(path: &Path) -> Result<SavedEval> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow!("reading {}: {e}", path.display()))?;
        let s: SavedEval =
            serde_json::from_str(&text).map_err(|e| anyhow!("{}: not an `eval --save` file ({e})", path.display()))?;
        let n = s.returns.len();
        anyhow::ensure!(
            n > 0 && s.lengths.len() == n && s.success.len() == n && s.cases.len() == n,
            "{}: {} returns, {} lengths, {} success flags and {} cases: one of each per episode expected",
            path.display(),
            n,
            s.lengths.len(),
            s.success.len(),
            s.cases.len()
        );
        Ok(s)
    }
}

/// (case, successes, episodes) per case, in case order, from each episode's case and success;
/// episodes lacking either are left out.
pub fn success_by_case(episodes: impl IntoIterator<Item = (Option<i64>, Option<bool>)>) -> Vec<(i64, usize, usize)> {
    let mut by = BTreeMap::<i64, (usize, usize)>::new();
    for (c, ok) in episodes {
        if let (Some(c), Some(ok)) = (c, ok) {
            let e = by.entry(c).or_default();
            e.0 += ok as usize;
            e.1 += 1;
        }
    }
    by.into_iter().map(|(c, (k, n))| (c, k, n)).collect()
}

const SCHEMA: &str = r#"{"type":"object","properties":{"episode":{"type":"number"},"t":{"type":"number"},"obs":{"type":"array","items":{"type":"number"}},"action":{"type":"array","items":{"type":"number"}},"reward":{"type":"number"},"terminated":{"type":"boolean"},"truncated":{"type":"boolean"},"success":{"type":"boolean"},"state":{"type":"array","items":{"type":"number"}},"next_obs":{"type":"array","items":{"type":"number"}},"next_state":{"type":"array","items":{"type":"number"}},"final_pos":{"type":"array","items":{"type":"number"}},"h":{"type":"array","items":{"type":"array","items":{"type":"number"}}},"c":{"type":"array","items":{"type":"array","items":{"type":"number"}}}}}"#;

/// Evaluate `episodes` deterministic episodes of the run in `run_dir` (seed stream `seed`).
pub fn eval_checkpoint<B: Backend>(
    be: &B,
    run_dir: &Path,
    episodes: usize,
    seed: u64,
    record: Option<&Path>,
) -> Result<EvalSummary> {
    let cfg = Config::of_run(run_dir)?;
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    if let Some(p) = record.filter(|p| p.exists()) {
        // any run's metrics, this run's config and checkpoints
        let of_run = |f: &str| match (p.canonicalize(), run_dir.join(f).canonicalize()) {
            (Ok(a), Ok(b)) => a.starts_with(b),
            _ => false,
        };
        anyhow::ensure!(
            !(p.file_name() == Some("metrics.mcap".as_ref()) || of_run("config.toml") || of_run("checkpoints")),
            "--record {}: refusing to overwrite a run's file; record to a new file (e.g. {})",
            p.display(),
            run_dir.join("eval.mcap").display()
        );
    }
    let (ckpt, step) = checkpoint::latest_valid_for(run_dir, "to evaluate")?;
    let mut env = rocp_envs::make(&cfg.env, seed).map_err(|e| anyhow!("{e}"))?;
    let spec = *env.spec();
    let acfg = cfg.agent()?;
    let t_max = if acfg.recurrent() { spec.max_steps } else { 1 };
    let mut agent = Agent::new(be, acfg, spec.obs_dim, spec.act_dim, t_max, cfg.batch_size, 0);
    agent.load(be, &ckpt)?;
    let mut writer = match record {
        Some(p) => {
            let f = std::fs::File::create(p).map_err(|e| anyhow!("creating {}: {e}", p.display()))?;
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile("")
                .create(BufWriter::new(f))?;
            let sid = w.add_schema("EvalStep", "jsonschema", SCHEMA.as_bytes())?;
            let cid = w.add_channel(sid, "/eval/step", "json", &BTreeMap::new())?;
            let meta = BTreeMap::from([
                ("env".to_string(), cfg.env.clone()),
                ("algo".to_string(), cfg.algo.clone()),
                ("checkpoint_step".to_string(), step.to_string()),
                ("state_names".to_string(), env.state_names().join(",")),
                ("seed".to_string(), seed.to_string()),
            ]);
            w.write_metadata(&mcap::records::Metadata { name: "eval".into(), metadata: meta })?;
            Some((w, cid))
        }
        None => None,
    };
    let mut policy = Acting::new(be, &agent, 0, cfg.acting_device);
    let (mut returns, mut lengths) = (vec![], vec![]);
    let (mut success, mut cases) = (vec![], vec![]);
    let case_at = env.state_names().iter().position(|n| *n == "case");
    let mut seq = 0u32;
    let recording = writer.is_some();
    for ep in 0..episodes {
        let mut record = |t: usize,
                          obs: &[f64],
                          state: Vec<f64>,
                          a: &[f64],
                          st: &rocp_envs::Step,
                          policy: &Acting<B>,
                          env: &dyn rocp_envs::Env|
         -> Result<()> {
            let Some((w, cid)) = writer.as_mut() else { return Ok(()) };
            let mem = policy.memory(be);
            let mut msg = serde_json::json!({
                "episode": ep, "t": t, "obs": obs, "action": a, "reward": st.reward,
                "terminated": st.terminated, "truncated": st.truncated, "success": st.info.success.unwrap_or(false),
                "state": state,
                "h": mem.iter().map(|m| m.0.clone()).collect::<Vec<_>>(),
                "c": mem.iter().map(|m| m.1.clone()).collect::<Vec<_>>(),
            });
            if let Some(p) = st.info.final_pos {
                msg["final_pos"] = serde_json::json!(p);
            }
            if st.terminated || st.truncated {
                msg["next_obs"] = serde_json::json!(st.obs);
                msg["next_state"] = serde_json::json!(env.state());
            }
            seq += 1;
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0);
            let header =
                mcap::records::MessageHeader { channel_id: *cid, sequence: seq, log_time: now, publish_time: now };
            w.write_to_known_channel(&header, msg.to_string().as_bytes())?;
            Ok(())
        };
        let seed = eval_seed(seed, u64::MAX, ep as u64);
        let (ret, t, ok) =
            eval_episode(be, &mut agent, &mut policy, env.as_mut(), seed, recording.then_some(&mut record))?;
        success.push(ok);
        cases.push(case_at.and_then(|i| env.state().get(i).map(|c| c.round() as i64)));
        returns.push(ret);
        lengths.push(t);
    }
    if let Some((mut w, _)) = writer {
        w.finish()?;
    }
    let successes = success.iter().any(|s| s.is_some()).then(|| success.iter().filter(|s| **s == Some(true)).count());
    Ok(EvalSummary { checkpoint_step: step, returns, lengths, successes, success, cases })
}
