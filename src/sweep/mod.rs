//! Sweeps: a grid of (algorithm, environment) tasks, each with its seeds, run as a Slurm job array
//! or on this machine N at a time. Every task is idempotent: a finished seed is skipped, a started
//! one resumes from its newest valid checkpoint, a new one starts; a task stopped by SIGTERM
//! (preemption) exits 75 so that Slurm requeues it.
//!
//! A sweep folder holds
//! - `sweep.toml`: the plan (the sweep's config keys and one `[[task]]` per task; a task may take
//!   its own `set = ["key=value", ...]`, applied after the sweep's),
//! - `sweep.sbatch`: the job array (`--slurm`),
//! - `ENV/ALGO/seed-N/`: the run directories (the usual format: `config.toml`, `metrics.mcap`,
//!   `checkpoints/`), so `rocp-gpu report DIR` reads the whole sweep,
//! - `tasks/task-N.json` (state, attempts, exit code, failure message), `tasks/task-N.log`
//!   (the training output), `tasks/task-N.lock` (held while the task runs),
//!   `tasks/task-N.slurm.out` / `tasks/task-N.out` (the Slurm job's / local runner's output).

pub mod cli;
pub mod local;
pub mod slurm;
pub mod status;
pub mod task;

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::train::Config;

pub const PLAN_FILE: &str = "sweep.toml";
const PLAN_VERSION: u32 = 1;

/// Exit status of a task stopped cleanly by a signal, resumable (EX_TEMPFAIL).
pub const EXIT_STOPPED: i32 = 75;

/// The plan of a sweep (`DIR/sweep.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub version: u32,
    /// `key=value` overrides for every task, after `config` (as `train --set`).
    #[serde(default)]
    pub sets: Vec<String>,
    /// The keys of the `--config` file (without algo, env and seed), before `sets`.
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub config: toml::Table,
    #[serde(rename = "task", default)]
    pub tasks: Vec<Task>,
}

/// One task: an (algorithm, environment) pair and its seeds, run in one process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Task {
    pub id: usize,
    pub algo: String,
    pub env: String,
    pub seeds: Vec<u64>,
    /// Folder of the task's runs, relative to the sweep folder; seed N runs in `dir/seed-N`.
    pub dir: String,
    /// This task's own overrides, after the sweep's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub set: Vec<String>,
}

/// What to plan: the command line of `rocp-gpu sweep`.
#[derive(Clone, Debug, Default)]
pub struct PlanRequest {
    /// Algorithms (empty: the `algo` key of the config file).
    pub algos: Vec<String>,
    /// Environments (empty: the `env` key of the config file).
    pub envs: Vec<String>,
    pub seeds: Vec<u64>,
    pub config: Option<PathBuf>,
    pub sets: Vec<String>,
    /// One task per (algorithm, environment, seed) instead of per (algorithm, environment).
    pub split_seeds: bool,
}

/// Parse a seed list: `0-4`, `0,3,7`, `0-2,5`.
pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let mut out: Vec<u64> = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let num = |x: &str| x.trim().parse::<u64>().map_err(|_| anyhow!("bad seed '{x}' in '{s}' (e.g. 0-4 or 0,3,7)"));
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    bail!("bad seed range '{part}': {a} > {b}");
                }
                out.extend(a..=b);
            }
            None => out.push(num(part)?),
        }
    }
    if out.is_empty() {
        bail!("no seeds in '{s}'");
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(d) = out.iter().find(|s| !seen.insert(**s)) {
        bail!("seed {d} is listed twice");
    }
    Ok(out)
}

/// `0,1,2,3,5` -> `0-3,5`.
pub fn format_seeds(seeds: &[u64]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < seeds.len() {
        let mut j = i;
        while j + 1 < seeds.len() && seeds[j + 1] == seeds[j] + 1 {
            j += 1;
        }
        parts.push(if j > i + 1 {
            format!("{}-{}", seeds[i], seeds[j])
        } else if j == i + 1 {
            format!("{},{}", seeds[i], seeds[j])
        } else {
            seeds[i].to_string()
        });
        i = j + 1;
    }
    parts.join(",")
}

impl Plan {
    /// Plan a sweep: one task per (environment, algorithm), environments outer, in the order
    /// given. Every run's config is resolved here, so a bad key fails before anything runs.
    pub fn build(req: &PlanRequest) -> Result<Plan> {
        let mut config = match &req.config {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("reading config {}", p.display()))?;
                text.parse::<toml::Table>().map_err(|e| anyhow!("{}: {e}", p.display()))?
            }
            None => toml::Table::new(),
        };
        let from_file = |key: &str, cli: &[String], config: &toml::Table| -> Result<Vec<String>> {
            if !cli.is_empty() {
                return Ok(cli.to_vec());
            }
            match config.get(key) {
                Some(toml::Value::String(s)) => Ok(vec![s.clone()]),
                _ => bail!("no {key} given: pass --{key}s or set '{key}' in the config file"),
            }
        };
        let algos = from_file("algo", &req.algos, &config)?;
        let envs = from_file("env", &req.envs, &config)?;
        for k in ["algo", "env", "seed"] {
            config.remove(k);
        }
        for (what, list) in [("algorithm", &algos), ("environment", &envs)] {
            let mut seen = std::collections::BTreeSet::new();
            if let Some(d) = list.iter().find(|x| !seen.insert(x.as_str())) {
                bail!("{what} '{d}' is listed twice");
            }
        }
        for s in &req.sets {
            let k = s.split_once('=').map(|(k, _)| k.trim()).unwrap_or(s);
            if k == "seed" {
                bail!("the seeds of a sweep come from --seeds, not --set seed=...");
            }
        }
        if req.seeds.is_empty() {
            bail!("no seeds given (--seeds 0-4)");
        }
        let mut tasks = Vec::new();
        for env in &envs {
            for algo in &algos {
                let groups: Vec<Vec<u64>> = if req.split_seeds {
                    req.seeds.iter().map(|s| vec![*s]).collect()
                } else {
                    vec![req.seeds.clone()]
                };
                for seeds in groups {
                    tasks.push(Task {
                        id: tasks.len(),
                        algo: algo.clone(),
                        env: env.clone(),
                        seeds,
                        dir: format!("{env}/{algo}"),
                        set: Vec::new(),
                    });
                }
            }
        }
        let plan = Plan { version: PLAN_VERSION, sets: req.sets.clone(), config, tasks };
        plan.check()?;
        Ok(plan)
    }

    /// Resolve every run's config (and check task ids and folders).
    pub fn check(&self) -> Result<()> {
        if self.version != PLAN_VERSION {
            bail!("sweep plan version {} (this rocp-gpu reads version {PLAN_VERSION})", self.version);
        }
        let mut runs = std::collections::BTreeSet::new();
        for (i, t) in self.tasks.iter().enumerate() {
            if t.id != i {
                bail!("task {} is listed as number {i}: task ids must be 0, 1, 2, ... in order", t.id);
            }
            if t.seeds.is_empty() {
                bail!("task {i} has no seeds");
            }
            let dir = Path::new(&t.dir);
            if t.dir.is_empty() || dir.is_absolute() || dir.components().any(|c| c.as_os_str() == "..") {
                bail!("task {i}: dir must be a relative path inside the sweep folder, got '{}'", t.dir);
            }
            for &seed in &t.seeds {
                if !runs.insert(format!("{}/seed-{seed}", t.dir)) {
                    bail!("task {i}: run {}/seed-{seed} belongs to two tasks", t.dir);
                }
                self.run_config(t, seed).with_context(|| format!("task {i} ({} on {}, seed {seed})", t.algo, t.env))?;
            }
        }
        Ok(())
    }

    /// The `key=value` overrides of one run: the config file's keys, the sweep's, the task's.
    pub fn run_sets(&self, task: &Task) -> Vec<String> {
        let mut v: Vec<String> = self.config.iter().map(|(k, v)| format!("{k}={v}")).collect();
        v.extend(self.sets.iter().cloned());
        v.extend(task.set.iter().cloned());
        v
    }

    /// The resolved config of one run.
    pub fn run_config(&self, task: &Task, seed: u64) -> Result<Config> {
        let mut sets = self.run_sets(task);
        sets.push(format!("seed={seed}"));
        Config::resolve(Some(&task.algo), Some(&task.env), None, &sets)
    }

    pub fn task(&self, id: usize) -> Result<&Task> {
        self.tasks.get(id).ok_or_else(|| anyhow!("no task {id}: the sweep has tasks 0..{}", self.tasks.len()))
    }

    pub fn load(dir: &Path) -> Result<Plan> {
        let path = dir.join(PLAN_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {} (is {} a sweep folder?)", path.display(), dir.display()))?;
        let plan: Plan = toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        plan.check().with_context(|| format!("{}", path.display()))?;
        Ok(plan)
    }

    /// Write the plan to `dir/sweep.toml`; an existing plan must be the same one (running the
    /// same `rocp-gpu sweep` command again continues the sweep).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir.join("tasks")).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(PLAN_FILE);
        if path.exists() {
            let old = Plan::load(dir)?;
            if old == *self {
                return Ok(());
            }
            bail!(
                "{} holds a different plan: continue it with `rocp-gpu sweep run {}`, or plan into a new folder",
                path.display(),
                dir.display()
            );
        }
        let mut text = String::from(
            "# rocp-gpu sweep plan: one [[task]] per (algorithm, environment) with its seeds; runs in\n\
             # DIR/<dir>/seed-N. Each run's config: the paper's defaults, then [config] (the --config\n\
             # file), then `sets`, then the task's own `set`. `rocp-gpu sweep run DIR --task N` runs task N,\n\
             # `rocp-gpu sweep status DIR` shows progress.\n",
        );
        text += &toml::to_string(self)?;
        write_atomic(&path, text.as_bytes())
    }

    /// A run's directory.
    pub fn run_dir(sweep: &Path, task: &Task, seed: u64) -> PathBuf {
        sweep.join(&task.dir).join(format!("seed-{seed}"))
    }
}

/// Per-task bookkeeping files.
pub fn task_file(sweep: &Path, id: usize, ext: &str) -> PathBuf {
    sweep.join("tasks").join(format!("task-{id}.{ext}"))
}

pub(crate) use crate::store::write_atomic;

/// Seconds since the Unix epoch.
pub(crate) fn now_unix() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// `YYYY-MM-DD HH:MM:SS` (UTC) of a Unix time.
pub(crate) fn format_utc(t: u64) -> String {
    let (days, s) = ((t / 86_400) as i64, t % 86_400);
    // civil-from-days (H. Hinnant)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// This machine's name.
pub(crate) fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::process::Command::new("hostname").output().ok().and_then(|o| String::from_utf8(o.stdout).ok()))
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

/// Signals: a flag set by SIGINT/SIGTERM handlers, and sending a signal to a process.
pub(crate) mod signals {
    use std::sync::atomic::{AtomicI32, Ordering};

    static CAUGHT: AtomicI32 = AtomicI32::new(0);

    #[cfg(unix)]
    mod sys {
        pub const SIGINT: i32 = 2;
        pub const SIGTERM: i32 = 15;
        extern "C" {
            pub fn signal(signum: i32, handler: extern "C" fn(i32)) -> usize;
            pub fn kill(pid: i32, sig: i32) -> i32;
        }
    }

    #[cfg(unix)]
    extern "C" fn on_signal(sig: i32) {
        CAUGHT.store(sig, Ordering::SeqCst);
    }

    /// From now on SIGINT and SIGTERM set the flag instead of ending the process. Child
    /// processes start with the default dispositions again (exec resets caught signals).
    pub fn install() {
        #[cfg(unix)]
        // SAFETY: the handler only stores into an atomic, which is async-signal-safe.
        unsafe {
            sys::signal(sys::SIGINT, on_signal);
            sys::signal(sys::SIGTERM, on_signal);
        }
    }

    /// The last signal caught, if any.
    pub fn caught() -> Option<i32> {
        Some(CAUGHT.load(Ordering::SeqCst)).filter(|&s| s != 0)
    }

    /// Send `sig` to process `pid` (no-op off Unix).
    pub fn send(pid: u32, sig: i32) {
        #[cfg(unix)]
        // SAFETY: kill(2) has no memory-safety preconditions.
        unsafe {
            sys::kill(pid as i32, sig);
        }
        #[cfg(not(unix))]
        let _ = (pid, sig);
    }

    /// Whether process `pid` exists (on this machine).
    pub fn alive(pid: u32) -> bool {
        #[cfg(unix)]
        // SAFETY: as above; signal 0 only checks for existence (EPERM: it exists, not ours).
        unsafe {
            sys::kill(pid as i32, 0) == 0 || std::io::Error::last_os_error().raw_os_error() == Some(1)
        }
        #[cfg(not(unix))]
        {
            let _ = pid;
            false
        }
    }
}
