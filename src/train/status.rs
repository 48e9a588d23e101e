//! `rocp-gpu status DIR...`: where every run below DIR stands. Running (a process holds its
//! `run.lock`), done, stopped (resumable from a valid checkpoint), diverged or without a
//! checkpoint; the step it reached, its last and best evaluation (and its final actor's, from
//! `final-eval.json`), its speed and, while it runs, the time left at that speed.

use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::Serialize;

use super::{checkpoint, RUN_LOCK};
use crate::report::runs::{find_run_dirs, load_run};

/// One run directory's state.
#[derive(Clone, Debug, Serialize)]
pub struct RunStatus {
    pub dir: PathBuf,
    pub algo: String,
    pub env: String,
    pub seed: u64,
    /// `running`, `done`, `stopped`, `diverged`, `no checkpoint` (stopped before its first), or
    /// `running?` (no lock file: started by a rocp-gpu from before run locks, its metrics written
    /// in the last 10 minutes).
    pub state: String,
    /// The last step its metrics or checkpoints reached, and its budget (`steps`).
    pub step: u64,
    pub steps: Option<u64>,
    /// The step of its newest checkpoint (not verified while the run is running: it may be
    /// replacing it).
    pub checkpoint: Option<u64>,
    pub last_eval_step: Option<u64>,
    pub last_eval_return: Option<f64>,
    pub best_eval_return: Option<f64>,
    /// The final actor's mean return and episodes (`final-eval.json`), where the run has one.
    pub final_eval_return: Option<f64>,
    pub final_eval_episodes: Option<usize>,
    /// Environment steps per second over the last logging window, and the time left at that
    /// speed (running runs only).
    pub env_steps_per_s: Option<f64>,
    pub eta_s: Option<f64>,
    /// Training wall time so far (summed over resumes).
    pub wall_s: Option<f64>,
    /// Seconds since its metrics were last written.
    pub updated_s_ago: Option<u64>,
    /// Who holds the lock (running), why it diverged, or how to continue it.
    pub note: Option<String>,
}

/// The status of every run found below `inputs` (run directories, folders holding them,
/// patterns), sorted by directory; unreadable ones are reported in `warnings`.
pub fn status(inputs: &[String], warnings: &mut Vec<String>) -> Result<Vec<RunStatus>> {
    let mut out = Vec::new();
    for dir in find_run_dirs(inputs, warnings)? {
        match load_run(&dir) {
            Ok(run) => out.push(of_run(&dir, &run)),
            Err(e) => warnings.push(format!("{e:#}")),
        }
    }
    Ok(out)
}

fn of_run(dir: &Path, run: &crate::report::runs::Run) -> RunStatus {
    let newest = checkpoint_steps(dir).last().copied();
    // a checkpoint taken mid-episode (a stop) may be past the last logged step
    let step = run.last_step().max(newest.unwrap_or(0));
    let evals = run.series("/eval", "eval_return_mean");
    let last_eval = evals.last().copied();
    let best = evals.iter().map(|e| e.1).reduce(f64::max);
    let speed = run.series("/perf", "env_steps_per_s").last().map(|p| p.1).filter(|v| *v > 0.0);
    let updated_s_ago = std::fs::metadata(dir.join("metrics.mcap"))
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .map(|d| d.as_secs());
    let lock = dir.join(RUN_LOCK);
    let running = crate::lock::is_held(&lock) == Some(true);
    let finished = run.complete && run.budget.is_some_and(|b| step >= b);
    let (state, checkpoint, note) = if running {
        ("running", newest, crate::lock::holder(&lock))
    } else if dir.join("failed.txt").exists() {
        let why = std::fs::read_to_string(dir.join("failed.txt")).unwrap_or_default();
        ("diverged", newest, Some(why.trim().to_string()))
    } else if !lock.exists() && newest.is_some() && updated_s_ago.is_some_and(|a| a < 600) && !finished {
        // trained by a rocp-gpu from before run locks: only its files tell
        ("running?", newest, Some("no run.lock (an older rocp-gpu): running if its metrics keep changing".into()))
    } else if finished && newest.is_none() {
        // a finished run copied without its checkpoints (results/)
        ("done", None, None)
    } else {
        match checkpoint::latest_valid(dir) {
            Ok((_, s)) if run.budget.is_some_and(|b| s >= b) => ("done", Some(s), None),
            Ok((_, s)) => ("stopped", Some(s), None),
            Err(_) if newest.is_some() => ("stopped", None, Some("every checkpoint is corrupt: start it over".into())),
            Err(_) => ("no checkpoint", None, Some("stopped before its first checkpoint: start it over".into())),
        }
    };
    let final_eval = run.final_eval.as_deref().and_then(|p| super::eval::SavedEval::read(p).ok());
    let eta_s = match (state.starts_with("running"), speed, run.budget) {
        (true, Some(v), Some(b)) => Some(b.saturating_sub(step) as f64 / v),
        _ => None,
    };
    RunStatus {
        dir: dir.to_path_buf(),
        algo: run.algo.clone(),
        env: run.env.clone(),
        seed: run.seed,
        state: state.into(),
        step,
        steps: run.budget,
        checkpoint,
        last_eval_step: last_eval.map(|e| e.0),
        last_eval_return: last_eval.map(|e| e.1),
        best_eval_return: best,
        final_eval_return: final_eval.as_ref().map(|e| e.mean_return()),
        final_eval_episodes: final_eval.as_ref().map(|e| e.returns.len()),
        env_steps_per_s: speed,
        eta_s,
        wall_s: run.last_wall_s(),
        updated_s_ago,
        note,
    }
}

/// The steps of a run's checkpoints by their folder names, oldest first (nothing is read).
fn checkpoint_steps(dir: &Path) -> Vec<u64> {
    let mut v: Vec<u64> = std::fs::read_dir(dir.join("checkpoints"))
        .map(|it| {
            it.filter_map(|e| e.ok())
                .filter_map(|e| e.file_name().to_string_lossy().strip_prefix("step-")?.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// `1 h 05 min`, `12 min`, `40 s`.
pub fn format_duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match s {
        0..=99 => format!("{s} s"),
        100..=3599 => format!("{} min", (s + 30) / 60),
        _ => {
            let m = (s + 30) / 60;
            format!("{} h {:02} min", m / 60, m % 60)
        }
    }
}

/// A table, one row per run, and a summary line.
pub fn table(runs: &[RunStatus]) -> String {
    let head = ["run", "algo", "env", "seed", "state", "step", "last eval", "best", "speed", "wall", "note"];
    let mut rows = vec![head.map(String::from).to_vec()];
    let num = |v: Option<f64>| v.map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into());
    for r in runs {
        let step = match r.steps {
            Some(b) => format!("{}/{b}", r.step),
            None => r.step.to_string(),
        };
        let eval = match (r.last_eval_return, r.last_eval_step) {
            (Some(v), Some(s)) => format!("{v:.2} @{s}"),
            _ => "-".into(),
        };
        let speed = r.env_steps_per_s.map(|v| format!("{v:.1} steps/s")).unwrap_or_else(|| "-".into());
        let mut note = Vec::new();
        if let Some(eta) = r.eta_s {
            note.push(format!("{} left", format_duration(eta)));
        }
        if r.state != "done" {
            if let Some(c) = r.checkpoint {
                note.push(format!("checkpoint {c}"));
            }
        }
        if let Some(n) = &r.note {
            note.push(n.clone());
        }
        if let (Some(v), Some(n)) = (r.final_eval_return, r.final_eval_episodes) {
            note.push(format!("final actor {v:.2} over {n} episodes"));
        }
        if let Some(a) = r.updated_s_ago.filter(|_| r.state != "done") {
            note.push(format!("written {} ago", format_duration(a as f64)));
        }
        rows.push(vec![
            r.dir.display().to_string(),
            r.algo.clone(),
            r.env.clone(),
            r.seed.to_string(),
            r.state.clone(),
            step,
            eval,
            num(r.best_eval_return),
            speed,
            r.wall_s.map(format_duration).unwrap_or_else(|| "-".into()),
            note.join("; "),
        ]);
    }
    let widths: Vec<usize> =
        (0..head.len()).map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap()).collect();
    let mut out = String::new();
    for r in &rows {
        let cells: Vec<String> = r.iter().zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
        out += cells.join("  ").trim_end();
        out.push('\n');
    }
    let mut parts = Vec::new();
    for s in ["running", "running?", "done", "stopped", "diverged", "no checkpoint"] {
        let n = runs.iter().filter(|r| r.state == s).count();
        if n > 0 {
            parts.push(format!("{n} {s}"));
        }
    }
    let noun = if runs.len() == 1 { "run" } else { "runs" };
    out += &format!("{} {noun}: {}\n", runs.len(), parts.join(", "));
    if runs.iter().any(|r| r.state == "stopped") {
        out += "continue a stopped run (with the seeds batched with it) with `rocp-gpu train --resume RUN`\n";
    }
    out
}

#[cfg(test)]
mod tests {
    use super::format_duration;

    #[test]
    fn durations_read_naturally() {
        assert_eq!(format_duration(40.2), "40 s");
        assert_eq!(format_duration(725.0), "12 min");
        assert_eq!(format_duration(3900.0), "1 h 05 min");
        assert_eq!(format_duration(7170.0), "2 h 00 min");
    }
}
