//! The `rocp-gpu sweep` command line.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use super::slurm::SlurmOptions;
use super::{local, parse_seeds, slurm, status, task, Plan, PlanRequest};

/// `rocp-gpu sweep ...`: plan a sweep (and run it locally or write a Slurm job array), or one of
/// `sweep run` / `sweep status`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    pub what: Option<SweepWhat>,
    #[command(flatten)]
    pub plan: PlanArgs,
}

#[derive(clap::Subcommand, Debug)]
pub enum SweepWhat {
    /// Run one task of a sweep (what each Slurm array task does), or all of them here: a finished
    /// seed is skipped, a started one resumes from its checkpoint, a new one starts. Exits 75 when
    /// stopped by SIGTERM/SIGINT (resumable), 1 when a seed failed.
    Run {
        /// the sweep folder (holds sweep.toml)
        dir: PathBuf,
        /// the task number (0-based, as in sweep.toml and $SLURM_ARRAY_TASK_ID)
        #[arg(long, conflicts_with = "local")]
        task: Option<usize>,
        /// without --task: run every unfinished task, N at a time (default 1)
        #[arg(long, value_name = "N")]
        local: Option<usize>,
    },
    /// Every task's state (done, running, stopped, failed, not started), steps reached and last
    /// evaluation return.
    Status {
        /// the sweep folder
        dir: PathBuf,
        /// print JSON (every seed's details) instead of a table
        #[arg(long)]
        json: bool,
    },
}

#[derive(clap::Args, Debug, Default)]
pub struct PlanArgs {
    /// algorithms, comma-separated (default: the config file's `algo`)
    #[arg(long, value_delimiter = ',')]
    pub algos: Vec<String>,
    /// environment ids, comma-separated (default: the config file's `env`)
    #[arg(long, value_delimiter = ',')]
    pub envs: Vec<String>,
    /// seeds of every (algorithm, environment) pair: 0-4, 0,3,7
    #[arg(long)]
    pub seeds: Option<String>,
    /// TOML file with config keys for every run (as `train --config`)
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// override a config key for every run: --set key=value (repeatable)
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// total environment steps of every run
    #[arg(long)]
    pub steps: Option<u64>,
    /// auto, gpu, cpu or software
    #[arg(long)]
    pub device: Option<String>,
    /// one task per seed instead of one per (algorithm, environment)
    #[arg(long)]
    pub split_seeds: bool,
    /// the sweep folder (created; running the same command again continues the sweep)
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// write OUT/sweep.sbatch, a Slurm job array with one array task per task
    #[arg(long, conflicts_with = "local")]
    pub slurm: bool,
    /// run the tasks on this machine, N at a time
    #[arg(long, value_name = "N")]
    pub local: Option<usize>,
    /// --slurm: also submit the script (sbatch)
    #[arg(long, requires = "slurm")]
    pub submit: bool,
    /// --slurm: partition
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// --slurm: time limit per task (e.g. 12:00:00); the task checkpoints and is requeued 120 s before
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// --slurm: CPUs per task (default 1)
    #[arg(long, requires = "slurm")]
    pub cpus: Option<u32>,
    /// --slurm: GPUs per task (--gres=gpu:N)
    #[arg(long, requires = "slurm")]
    pub gpus: Option<u32>,
    /// --slurm: memory per task (e.g. 8G)
    #[arg(long, requires = "slurm")]
    pub mem: Option<String>,
    /// --slurm: at most K tasks at once (--array=0-N%K)
    #[arg(long, value_name = "K", requires = "slurm")]
    pub max_parallel: Option<usize>,
    /// --slurm: job name (default rocp-<folder name>)
    #[arg(long, requires = "slurm")]
    pub job_name: Option<String>,
    /// --slurm: another #SBATCH option, verbatim (repeatable): --sbatch=--account=proj
    #[arg(long = "sbatch", value_name = "OPTION", requires = "slurm", allow_hyphen_values = true)]
    pub sbatch: Vec<String>,
    /// --slurm: the rocp-gpu binary the tasks run (default: this one)
    #[arg(long, requires = "slurm")]
    pub bin: Option<PathBuf>,
}

/// Run a `rocp-gpu sweep` command line; the process exit status.
pub fn run(args: SweepArgs) -> Result<i32> {
    match args.what {
        Some(SweepWhat::Run { dir, task: Some(id), .. }) => task::run_task(&dir, id),
        Some(SweepWhat::Run { dir, task: None, local: jobs }) => local::run_local(&dir, jobs.unwrap_or(1)),
        Some(SweepWhat::Status { dir, json }) => {
            let tasks = status::status(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&tasks)?);
            } else {
                print!("{}", status::table(&tasks));
            }
            Ok(0)
        }
        None => plan(args.plan),
    }
}

fn plan(a: PlanArgs) -> Result<i32> {
    let Some(out) = a.out else { bail!("sweep: --out DIR is required (the sweep folder)") };
    let Some(seeds) = a.seeds else { bail!("sweep: --seeds is required (e.g. --seeds 0-4)") };
    let mut sets = a.sets;
    if let Some(s) = a.steps {
        sets.push(format!("steps={s}"));
    }
    if let Some(d) = a.device {
        sets.push(format!("device=\"{d}\""));
    }
    let req = PlanRequest {
        algos: a.algos,
        envs: a.envs,
        seeds: parse_seeds(&seeds)?,
        config: a.config,
        sets,
        split_seeds: a.split_seeds,
    };
    let plan = Plan::build(&req)?;
    plan.save(&out)?;
    let out = std::fs::canonicalize(&out).with_context(|| format!("resolving {}", out.display()))?;
    let runs: usize = plan.tasks.iter().map(|t| t.seeds.len()).sum();
    eprintln!("planned {} tasks ({runs} runs) in {}", plan.tasks.len(), out.join(super::PLAN_FILE).display());
    if a.slurm {
        let opts = SlurmOptions {
            partition: a.partition,
            time: a.time,
            cpus: a.cpus,
            gpus: a.gpus,
            mem: a.mem,
            max_parallel: a.max_parallel,
            job_name: a.job_name,
            extra: a.sbatch,
            bin: a.bin,
        };
        let script = slurm::write_sbatch(&out, &plan, &opts)?;
        if a.submit {
            let id = slurm::submit(&script)?;
            println!("submitted job array {id} ({} tasks): rocp-gpu sweep status {}", plan.tasks.len(), out.display());
        } else {
            println!("wrote {}: submit it with sbatch {}", script.display(), script.display());
        }
        return Ok(0);
    }
    if let Some(jobs) = a.local {
        return local::run_local(&out, jobs);
    }
    println!(
        "run it with `rocp-gpu sweep run {0} --local N` (N tasks at a time), or write a Slurm job array with --slurm",
        out.display()
    );
    Ok(0)
}
