//! `rocp-gpu sweep run DIR --task N`: run one task of a sweep, idempotently. A finished seed is
//! skipped, a started one (a valid checkpoint below its `steps`) resumes, a new one starts (a
//! run folder without a valid checkpoint starts over). The task's state goes to
//! `tasks/task-N.json`, the training output to `tasks/task-N.log`; `tasks/task-N.lock` is held
//! while it runs, so a second `sweep run` of the same task refuses to start.
//!
//! Exit status: 0 every seed finished; 75 stopped by SIGTERM/SIGINT (or the training process
//! was), resumable; 1 a seed failed (the others still ran) or the task could not run.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::{format_seeds, format_utc, hostname, now_unix, signals, task_file, write_atomic, Plan, Task, EXIT_STOPPED};
use crate::train::checkpoint;
use crate::train::eval::SAVED_EVAL_FILE;

/// Seconds between heartbeats (rewrites of `tasks/task-N.json`) while a task runs.
const HEARTBEAT_S: u64 = 30;
/// A running task whose heartbeat is older than this (on another machine) is taken as gone.
pub(crate) const STALE_S: u64 = 120;
/// A signal that reached this process but not (apparently) its training process is passed on
/// after this long. Slurm (`scancel --signal`, `--signal=TERM@120`, preemption) and a terminal's
/// Ctrl-C signal every process of the task at once; this covers `kill PID` of this process.
pub(crate) const FORWARD_AFTER: Duration = Duration::from_secs(10);

/// `tasks/task-N.json`: the task's last known state.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    pub task: usize,
    /// `running`, `done`, `stopped` (by a signal: resumable) or `failed`.
    pub state: String,
    /// Starts of this task so far (a Slurm requeue is a start).
    pub attempts: u32,
    pub host: String,
    pub pid: u32,
    /// `ARRAYJOB_TASK` (or the job id) and restart count when Slurm runs the task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slurm_job: Option<String>,
    /// Unix times: this attempt's start, the last heartbeat, the end.
    pub started: u64,
    pub updated: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ended: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exit_code: Option<i32>,
    /// Why the task failed or stopped: the seed, the exit status, the training's error line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
}

impl TaskRecord {
    pub fn load(sweep: &Path, id: usize) -> Option<TaskRecord> {
        let text = std::fs::read_to_string(task_file(sweep, id, "json")).ok()?;
        serde_json::from_str(&text).ok()
    }

    fn save(&self, sweep: &Path) -> Result<()> {
        write_atomic(&task_file(sweep, self.task, "json"), serde_json::to_string_pretty(self)?.as_bytes())
    }
}

/// Where a run stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeedState {
    /// No valid checkpoint (or no run folder): start it (over).
    New,
    /// A valid checkpoint at this step, below the run's `steps`: resume it.
    Started(u64),
    /// The newest valid checkpoint is at (or past) the run's `steps`.
    Finished(u64),
}

/// The state of the run in `dir` and its step budget (its `config.toml`'s `steps`, else
/// `plan_steps`).
pub fn seed_state(dir: &Path, plan_steps: u64) -> (SeedState, u64) {
    let cfg = dir.join("config.toml");
    let budget = if cfg.is_file() {
        crate::train::Config::resolve(None, None, Some(&cfg), &[]).map(|c| c.steps).unwrap_or(plan_steps)
    } else {
        plan_steps
    };
    if !cfg.is_file() || !dir.join("checkpoints").is_dir() {
        return (SeedState::New, budget);
    }
    match checkpoint::latest_valid(dir) {
        Ok((_, step)) if step >= budget => (SeedState::Finished(step), budget),
        Ok((_, step)) => (SeedState::Started(step), budget),
        Err(_) => (SeedState::New, budget),
    }
}

/// Take the task's lock (waiting a moment for a `sweep status` that holds it to look); None
/// when another process holds it.
pub(crate) fn try_lock(sweep: &Path, id: usize) -> Result<Option<File>> {
    crate::lock::try_lock(&task_file(sweep, id, "lock"), crate::lock::LOOK_WAIT)
}

/// Whether a process holds the task's lock: None when that cannot be told (no locks here).
pub(crate) fn lock_held(sweep: &Path, id: usize) -> Option<bool> {
    crate::lock::is_held(&task_file(sweep, id, "lock"))
}

/// What a task's seeds came to.
enum Outcome {
    Done,
    Stopped(String),
    Failed(String),
}

/// A running task: its plan, log and record.
struct Ctx<'a> {
    sweep: &'a Path,
    plan: &'a Plan,
    task: &'a Task,
    exe: PathBuf,
    log: File,
    log_path: PathBuf,
    rec: TaskRecord,
    last_beat: Instant,
}

impl Ctx<'_> {
    /// A line for the log (timestamped) and stderr.
    fn say(&mut self, msg: &str) {
        let line = format!("[sweep {}] task {}: {msg}", format_utc(now_unix()), self.task.id);
        eprintln!("{line}");
        let _ = writeln!(self.log, "{line}");
    }

    fn beat(&mut self) {
        if self.last_beat.elapsed() >= Duration::from_secs(HEARTBEAT_S) {
            self.last_beat = Instant::now();
            self.rec.updated = now_unix();
            if let Err(e) = self.rec.save(self.sweep) {
                eprintln!("warning: {e:#}");
            }
        }
    }

    /// Run one training process (output appended to the log) until it exits; a caught signal
    /// is passed on to it if it is still running `FORWARD_AFTER` later.
    fn run_child(&mut self, mut cmd: Command) -> Result<ExitStatus> {
        cmd.stdin(Stdio::null()).stdout(self.log.try_clone()?).stderr(self.log.try_clone()?);
        let mut child = cmd.spawn().with_context(|| format!("starting {}", self.exe.display()))?;
        let (mut since, mut forwarded) = (None::<Instant>, false);
        loop {
            if let Some(st) = child.try_wait()? {
                return Ok(st);
            }
            if let Some(sig) = signals::caught() {
                let t0 = *since.get_or_insert_with(Instant::now);
                if !forwarded && t0.elapsed() >= FORWARD_AFTER {
                    forwarded = true;
                    self.say(&format!("training (pid {}) still running: passing signal {sig} on", child.id()));
                    signals::send(child.id(), sig);
                }
            }
            self.beat();
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// How a training process ended.
enum Exit {
    Ok,
    Stopped(String),
    Failed(String),
}

fn classify(st: ExitStatus) -> Exit {
    if st.success() {
        return Exit::Ok;
    }
    #[cfg(unix)]
    let sig = std::os::unix::process::ExitStatusExt::signal(&st);
    #[cfg(not(unix))]
    let sig: Option<i32> = None;
    let how = match (st.code(), sig) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(s)) => format!("killed by signal {s}"),
        (None, None) => "ended abnormally".to_string(),
    };
    // 75: stopped cleanly, resumable; SIGTERM/SIGINT: a training process without a handler.
    // Whatever ends a process once this one has caught a signal counts as the stop too: a real
    // failure shows again when the task resumes.
    if st.code() == Some(EXIT_STOPPED) || matches!(sig, Some(2) | Some(15)) || signals::caught().is_some() {
        Exit::Stopped(how)
    } else {
        Exit::Failed(how)
    }
}

/// The training's error message in the log written since `offset`: its last `error:` line,
/// else its last line.
fn error_line(path: &Path, offset: u64) -> String {
    let mut text = String::new();
    if let Ok(mut f) = File::open(path) {
        let _ = f.seek(SeekFrom::Start(offset));
        let _ = f.take(1 << 20).read_to_string(&mut text);
    }
    let lines: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with("[sweep ")).collect();
    let line = lines.iter().rev().find(|l| l.starts_with("error:")).or(lines.last()).copied().unwrap_or("no output");
    line.chars().take(400).collect()
}

/// The config keys in which a run's `config.toml` differs from `cfg`.
fn config_differences(dir: &Path, cfg: &crate::train::Config) -> Vec<String> {
    let Ok(run) = crate::train::Config::resolve(None, None, Some(&dir.join("config.toml")), &[]) else {
        return Vec::new();
    };
    let (Ok(a), Ok(b)) = (toml::Table::try_from(&run), toml::Table::try_from(cfg)) else {
        return Vec::new();
    };
    let keys: std::collections::BTreeSet<&String> =
        a.keys().chain(b.keys()).filter(|k| a.get(*k) != b.get(*k)).collect();
    keys.into_iter().cloned().collect()
}

/// Remove what a run that never reached a valid checkpoint left (its config, metrics, partial
/// checkpoints), so that it starts over cleanly: `train --out` refuses a folder that holds any
/// of them. A run whose lock a process holds is left alone.
fn clear_partial(dir: &Path) -> Result<bool> {
    if crate::lock::is_held(&dir.join(crate::train::RUN_LOCK)) == Some(true) {
        let who = crate::lock::holder(&dir.join(crate::train::RUN_LOCK)).unwrap_or_default();
        bail!("{} is being trained by another process ({who}) outside this sweep", dir.display());
    }
    let mut removed = false;
    for name in ["metrics.mcap", "metrics.mcap.tmp", "checkpoints", "config.toml", "batch.json", SAVED_EVAL_FILE] {
        let p = dir.join(name);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
            removed = true;
        } else if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
            removed = true;
        }
    }
    Ok(removed)
}

// ================================================================================================
// run_task_seeds: THE ONE PLACE that runs a task's seeds.
//
// The task's new seeds start together in one `rocp-gpu train --seeds LIST --out <task dir>`
// process (every network of every seed batched; each seed writes `<task dir>/seed-N/`); started
// ones resume together (`train --resume` of one of their folders resumes its batch); finished
// ones are skipped. What the rest of the sweep relies on: every seed's run folder is
// `Plan::run_dir`, a finished run's newest valid checkpoint is at its `steps`, and a training
// process stopped by a signal exits 75 (or dies by SIGTERM/SIGINT) and resumes exactly.
// ================================================================================================
fn run_task_seeds(ctx: &mut Ctx) -> Result<Outcome> {
    let (plan, task) = (ctx.plan, ctx.task);
    let mut failures = Vec::new();
    // at most one pass per seed: each child covers a batch of seeds
    for _ in 0..=task.seeds.len() {
        if let Some(sig) = signals::caught() {
            return Ok(Outcome::Stopped(format!("signal {sig}")));
        }
        let mut started = Vec::new();
        let mut new = Vec::new();
        for &seed in &task.seeds {
            let dir = Plan::run_dir(ctx.sweep, task, seed);
            let cfg = plan.run_config(task, seed)?;
            match seed_state(&dir, cfg.steps) {
                (SeedState::Finished(_), _) => {}
                _ if dir.join("failed.txt").exists() => {}
                (SeedState::Started(step), budget) => started.push((seed, dir, step, budget, cfg)),
                (SeedState::New, _) => new.push((seed, dir)),
            }
        }
        let mut cmd = Command::new(&ctx.exe);
        let what = if let Some((seed, dir, step, budget, cfg)) = started.first() {
            ctx.say(&format!("seed {seed}: resuming {} (and its batch) from step {step} of {budget}", dir.display()));
            let keys = config_differences(dir, cfg);
            if !keys.is_empty() {
                ctx.say(&format!(
                    "seed {seed}: warning: its config.toml differs from the plan in {}; it resumes with its own \
                     (delete the run folder to start it over with the plan's)",
                    keys.join(", ")
                ));
            }
            cmd.arg("train").arg("--resume").arg(dir);
            format!("seed {seed} (resumed)")
        } else if !new.is_empty() {
            for (seed, dir) in &new {
                if clear_partial(dir)? {
                    ctx.say(&format!("seed {seed}: no valid checkpoint in {}: starting over", dir.display()));
                }
            }
            let list: Vec<String> = new.iter().map(|(s, _)| s.to_string()).collect();
            let parent = new[0].1.parent().expect("a run folder has a parent").to_path_buf();
            ctx.say(&format!("seeds {}: starting in {} (one process)", list.join(","), parent.display()));
            cmd.args(["train", "--algo", &task.algo, "--env", &task.env]);
            if new.len() == 1 {
                cmd.args(["--seed", &list[0], "--out"]).arg(&new[0].1);
            } else {
                cmd.args(["--seeds", &list.join(","), "--out"]).arg(&parent);
            }
            for s in plan.run_sets(task) {
                cmd.arg("--set").arg(s);
            }
            format!("seeds {}", list.join(","))
        } else {
            break;
        };
        let offset = std::fs::metadata(&ctx.log_path).map(|m| m.len()).unwrap_or(0);
        let st = ctx.run_child(cmd)?;
        match classify(st) {
            Exit::Ok => {}
            Exit::Stopped(how) => {
                ctx.say(&format!("{what}: stopped ({how}); resumable"));
                return Ok(Outcome::Stopped(format!("{what}: {how}")));
            }
            Exit::Failed(how) => {
                let line = error_line(&ctx.log_path, offset);
                let msg = format!("{what} ({how}): {}", line.strip_prefix("error: ").unwrap_or(&line));
                ctx.say(&format!("failed: {msg}"));
                failures.push(msg);
                // diverged seeds carry failed.txt and are not retried; anything else stops here
                let marked = task.seeds.iter().any(|&s| Plan::run_dir(ctx.sweep, task, s).join("failed.txt").exists());
                if !marked {
                    break;
                }
            }
        }
    }
    for &seed in &task.seeds {
        let dir = Plan::run_dir(ctx.sweep, task, seed);
        let cfg = plan.run_config(task, seed)?;
        match seed_state(&dir, cfg.steps) {
            (SeedState::Finished(step), _) => ctx.say(&format!("seed {seed}: finished at step {step}")),
            (s, budget) => {
                let why = std::fs::read_to_string(dir.join("failed.txt")).unwrap_or_default();
                let msg = format!("seed {seed}: no checkpoint at step {budget} ({s:?}) {}", why.trim());
                if !failures.iter().any(|f| f.contains(&format!("seed {seed}"))) {
                    failures.push(msg.trim().to_string());
                }
            }
        }
    }
    Ok(if failures.is_empty() { Outcome::Done } else { Outcome::Failed(failures.join("; ")) })
}

fn slurm_job() -> Option<String> {
    let v = |k: &str| std::env::var(k).ok().filter(|s| !s.is_empty());
    let job = match (v("SLURM_ARRAY_JOB_ID"), v("SLURM_ARRAY_TASK_ID")) {
        (Some(a), Some(t)) => format!("{a}_{t}"),
        _ => v("SLURM_JOB_ID")?,
    };
    Some(match v("SLURM_RESTART_COUNT") {
        Some(r) => format!("{job} (restart {r})"),
        None => job,
    })
}

/// Run task `id` of the sweep in `sweep`; the process exit status (0, 75 or 1, see above).
pub fn run_task(sweep: &Path, id: usize) -> Result<i32> {
    let plan = Plan::load(sweep)?;
    let task = plan.task(id)?;
    std::fs::create_dir_all(sweep.join("tasks"))?;
    let host = hostname();
    let prev = TaskRecord::load(sweep, id);
    let Some(_lock) = try_lock(sweep, id)? else {
        let who = prev.as_ref().map(|r| format!(" (pid {} on {})", r.pid, r.host)).unwrap_or_default();
        bail!("task {id} is already running{who}");
    };
    if let Some(r) = prev.as_ref().filter(|r| r.state == "running" && r.host != host) {
        let age = now_unix().saturating_sub(r.updated);
        if age < STALE_S {
            bail!("task {id} is running on {} (pid {}, heartbeat {age} s ago)", r.host, r.pid);
        }
    }
    // a run of the task trained by hand (`train --resume` of its folder) is left to that process:
    // refused here before anything is written, so the task's record stays as it was (a training
    // process killed a moment ago, with its runner, gets the time to exit and let go of its lock)
    let t0 = Instant::now();
    while let Some(who) = super::status::trained_outside(sweep, task) {
        if t0.elapsed() >= crate::lock::LOOK_WAIT {
            bail!("task {id}: {who}; stop that process first, or let it finish (the task is done when its runs are)");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // a task whose seeds are all finished is done: nothing to start
    let finished = task.seeds.iter().all(|&s| {
        let steps = plan.run_config(task, s).map(|c| c.steps).unwrap_or(u64::MAX);
        matches!(seed_state(&Plan::run_dir(sweep, task, s), steps).0, SeedState::Finished(_))
    });
    let now = now_unix();
    if finished {
        eprintln!("task {id} ({} on {}): every seed finished, nothing to run", task.algo, task.env);
        if prev.as_ref().map(|r| r.state.as_str()) != Some("done") {
            let mut r = prev.unwrap_or(TaskRecord { task: id, host, started: now, ..Default::default() });
            (r.state, r.updated, r.ended, r.exit_code, r.message) = ("done".into(), now, Some(now), Some(0), None);
            r.save(sweep)?;
        }
        return Ok(0);
    }
    signals::install();
    let log_path = task_file(sweep, id, "log");
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let rec = TaskRecord {
        task: id,
        state: "running".into(),
        attempts: prev.map(|r| r.attempts).unwrap_or(0) + 1,
        host: host.clone(),
        pid: std::process::id(),
        slurm_job: slurm_job(),
        started: now,
        updated: now,
        ..Default::default()
    };
    rec.save(sweep)?;
    let exe = std::env::current_exe().context("locating the rocp-gpu binary")?;
    let mut ctx = Ctx { sweep, plan: &plan, task, exe, log, log_path, rec, last_beat: Instant::now() };
    let slurm = ctx.rec.slurm_job.as_ref().map(|j| format!(", Slurm job {j}")).unwrap_or_default();
    ctx.say(&format!(
        "{} on {}, seeds {}: attempt {}, pid {} on {host}{slurm}",
        task.algo,
        task.env,
        format_seeds(&task.seeds),
        ctx.rec.attempts,
        std::process::id()
    ));
    let (state, code, message) = match run_task_seeds(&mut ctx) {
        Ok(Outcome::Done) => ("done", 0, None),
        Ok(Outcome::Stopped(m)) => ("stopped", EXIT_STOPPED, Some(m)),
        Ok(Outcome::Failed(m)) => ("failed", 1, Some(m)),
        Err(e) => ("failed", 1, Some(format!("{e:#}"))),
    };
    ctx.say(&format!("{state}{}", message.as_ref().map(|m| format!(": {m}")).unwrap_or_default()));
    let end = now_unix();
    let r = &mut ctx.rec;
    (r.state, r.updated, r.ended, r.exit_code, r.message) = (state.into(), end, Some(end), Some(code), message);
    ctx.rec.save(sweep)?;
    Ok(code)
}
