//! `rocp-gpu sweep status DIR`: every task's state (done, running, stopped, failed, not
//! started), the steps its seeds reached and their last evaluation return.

use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::Serialize;

use super::task::{lock_held, seed_state, SeedState, TaskRecord, STALE_S};
use super::{format_seeds, hostname, now_unix, signals, Plan};

/// One run of a task.
#[derive(Clone, Debug, Serialize)]
pub struct SeedStatus {
    pub seed: u64,
    pub dir: PathBuf,
    /// `done`, `started` or `new`.
    pub state: String,
    /// The last step the metrics or a checkpoint reached.
    pub step: u64,
    /// The run's `steps`.
    pub steps: u64,
    /// The step of the newest valid checkpoint.
    pub checkpoint: Option<u64>,
    /// The last evaluation: its step and mean return.
    pub last_eval_step: Option<u64>,
    pub last_eval_return: Option<f64>,
}

/// One task.
#[derive(Clone, Debug, Serialize)]
pub struct TaskStatus {
    pub id: usize,
    pub algo: String,
    pub env: String,
    /// `done`, `running`, `stopped` (started, not running now: resumable), `failed`, `not started`.
    pub state: String,
    pub attempts: u32,
    /// Where it runs or ran: host and pid.
    pub host: Option<String>,
    pub pid: Option<u32>,
    pub slurm_job: Option<String>,
    pub exit_code: Option<i32>,
    pub message: Option<String>,
    /// A run of the task being trained by a process outside the sweep (a `train --resume` of
    /// its folder by hand): that run's folder and its run lock's holder.
    pub outside: Option<String>,
    pub seeds: Vec<SeedStatus>,
}

fn seed_status(sweep: &Path, plan: &Plan, task: &super::Task, seed: u64) -> SeedStatus {
    let dir = Plan::run_dir(sweep, task, seed);
    let plan_steps = plan.run_config(task, seed).map(|c| c.steps).unwrap_or(0);
    let (state, steps) = seed_state(&dir, plan_steps);
    let (mut step, checkpoint, st) = match state {
        SeedState::New => (0, None, "new"),
        SeedState::Started(s) => (s, Some(s), "started"),
        SeedState::Finished(s) => (s, Some(s), "done"),
    };
    let (mut last_eval_step, mut last_eval_return) = (None, None);
    if let Ok((msgs, _)) = crate::metrics::read(&dir.join("metrics.mcap")) {
        for m in &msgs {
            let s = m.get("step").unwrap_or(0.0) as u64;
            step = step.max(s);
            if m.topic == "/eval" {
                last_eval_step = Some(s);
                last_eval_return = m.get("eval_return_mean");
            }
        }
    }
    let state = if st == "new" && step > 0 { "started" } else { st };
    SeedStatus { seed, dir, state: state.into(), step, steps, checkpoint, last_eval_step, last_eval_return }
}

/// The first of the task's runs whose run lock a process holds, with the holder: a task whose
/// own lock is free is then being trained outside the sweep.
pub(crate) fn trained_outside(sweep: &Path, task: &super::Task) -> Option<String> {
    task.seeds.iter().find_map(|&seed| {
        let lock = Plan::run_dir(sweep, task, seed).join(crate::train::RUN_LOCK);
        (crate::lock::is_held(&lock) == Some(true)).then(|| {
            let who = crate::lock::holder(&lock).unwrap_or_else(|| "holder unknown".into());
            format!("{} trained outside the sweep ({who})", Plan::run_dir(sweep, task, seed).display())
        })
    })
}

/// The status of every task of the sweep in `sweep`.
pub fn status(sweep: &Path) -> Result<Vec<TaskStatus>> {
    let plan = Plan::load(sweep)?;
    let host = hostname();
    let mut out = Vec::new();
    for task in &plan.tasks {
        let seeds: Vec<SeedStatus> = task.seeds.iter().map(|&s| seed_status(sweep, &plan, task, s)).collect();
        let rec = TaskRecord::load(sweep, task.id);
        // running: its lock is held; else (a filesystem that does not share locks between
        // machines) its record says so, with the process alive here or a recent heartbeat
        let running = match (lock_held(sweep, task.id), rec.as_ref().filter(|r| r.state == "running")) {
            (Some(true), _) => true,
            (_, None) => false,
            (Some(false), Some(r)) if r.host == host => false,
            (None, Some(r)) if r.host == host => signals::alive(r.pid),
            (_, Some(r)) => now_unix().saturating_sub(r.updated) < STALE_S,
        };
        let outside = if running { None } else { trained_outside(sweep, task) };
        let running = running || outside.is_some();
        let all_done = seeds.iter().all(|s| s.state == "done");
        let any_started = seeds.iter().any(|s| s.state != "new");
        let rstate = rec.as_ref().map(|r| r.state.as_str());
        let state = if running {
            "running"
        } else if all_done {
            "done"
        } else if rstate == Some("failed") {
            "failed"
        } else if any_started || rec.is_some() {
            "stopped"
        } else {
            "not started"
        };
        let mut message = rec.as_ref().and_then(|r| r.message.clone());
        if state == "stopped" && rstate == Some("running") {
            message = Some("the task's process is gone (killed?)".into());
        }
        if state == "done" || state == "running" {
            message = None;
        }
        out.push(TaskStatus {
            id: task.id,
            algo: task.algo.clone(),
            env: task.env.clone(),
            state: state.into(),
            attempts: rec.as_ref().map(|r| r.attempts).unwrap_or(0),
            host: rec.as_ref().map(|r| r.host.clone()),
            pid: rec.as_ref().map(|r| r.pid),
            slurm_job: rec.as_ref().and_then(|r| r.slurm_job.clone()),
            exit_code: rec.as_ref().and_then(|r| r.exit_code).filter(|_| state != "running"),
            message,
            outside,
            seeds,
        });
    }
    Ok(out)
}

/// The steps column: `400/400`, or each seed's step when they differ (`400,250,0/400`).
fn steps_cell(seeds: &[SeedStatus]) -> String {
    let budget = seeds.iter().map(|s| s.steps).max().unwrap_or(0);
    let steps: Vec<u64> = seeds.iter().map(|s| s.step).collect();
    if steps.windows(2).all(|w| w[0] == w[1]) {
        format!("{}/{budget}", steps.first().copied().unwrap_or(0))
    } else {
        format!("{}/{budget}", steps.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(","))
    }
}

/// A table of the tasks and a summary line.
pub fn table(tasks: &[TaskStatus]) -> String {
    let mut rows = vec![["task", "algo", "env", "seeds", "state", "steps", "last eval", "note"].map(String::from)];
    for t in tasks {
        let evals: Vec<f64> = t.seeds.iter().filter_map(|s| s.last_eval_return).collect();
        let eval = if evals.is_empty() {
            "-".to_string()
        } else {
            let mean = evals.iter().sum::<f64>() / evals.len() as f64;
            if evals.len() < t.seeds.len() {
                format!("{mean:.2} ({} seeds)", evals.len())
            } else {
                format!("{mean:.2}")
            }
        };
        let mut note = match t.state.as_str() {
            "running" => match &t.outside {
                Some(o) => o.clone(),
                None => format!(
                    "{}pid {}",
                    t.host.as_ref().map(|h| format!("{h} ")).unwrap_or_default(),
                    t.pid.unwrap_or(0)
                ),
            },
            _ => t.message.clone().unwrap_or_default(),
        };
        if t.attempts > 1 {
            note = format!("{} starts{}{note}", t.attempts, if note.is_empty() { "" } else { "; " });
        }
        let seeds: Vec<u64> = t.seeds.iter().map(|s| s.seed).collect();
        rows.push([
            t.id.to_string(),
            t.algo.clone(),
            t.env.clone(),
            format_seeds(&seeds),
            t.state.clone(),
            steps_cell(&t.seeds),
            eval,
            note,
        ]);
    }
    let widths: Vec<usize> = (0..8).map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0)).collect();
    let mut out = String::new();
    for r in &rows {
        let cells: Vec<String> = (0..8).map(|c| format!("{:<w$}", r[c], w = widths[c])).collect();
        out += cells.join("  ").trim_end();
        out.push('\n');
    }
    let count = |s: &str| tasks.iter().filter(|t| t.state == s).count();
    let mut parts = Vec::new();
    for s in ["done", "running", "stopped", "failed", "not started"] {
        if count(s) > 0 {
            parts.push(format!("{} {s}", count(s)));
        }
    }
    out += &format!("{} tasks: {}\n", tasks.len(), parts.join(", "));
    out
}
