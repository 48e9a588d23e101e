//! `--slurm`: `DIR/sweep.sbatch`, one Slurm array task per sweep task.
//!
//! Each array task runs `rocp-gpu sweep run DIR --task $SLURM_ARRAY_TASK_ID` as a job step
//! (`srun`), so `--signal=TERM@120` (120 s before the time limit), `scancel --signal=TERM` and
//! preemption reach the training process. A task stopped that way checkpoints and exits 75; the
//! script then requeues its job (`scontrol requeue`), and the next start resumes from the
//! checkpoint. A task that failed otherwise is not requeued: `sweep status` shows why.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::{Plan, EXIT_STOPPED};

/// Resources and options of the job array.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// Time limit per task (`--time`, e.g. `12:00:00`).
    pub time: Option<String>,
    /// CPUs per task (`--cpus-per-task`).
    pub cpus: Option<u32>,
    /// GPUs per task (`--gres=gpu:N`).
    pub gpus: Option<u32>,
    /// Memory per task (`--mem`, e.g. `8G`).
    pub mem: Option<String>,
    /// At most this many tasks at once (`--array=0-N%K`).
    pub max_parallel: Option<usize>,
    pub job_name: Option<String>,
    /// More `#SBATCH` options, verbatim (`--account=x`, `--qos=y`, `--constraint=z`).
    pub extra: Vec<String>,
    /// The rocp-gpu binary the tasks run (default: this one).
    pub bin: Option<PathBuf>,
}

/// The job array script for the sweep in `sweep` (an absolute path).
pub fn sbatch_script(sweep: &Path, plan: &Plan, opts: &SlurmOptions) -> Result<String> {
    let n = plan.tasks.len();
    if n == 0 {
        bail!("the sweep has no tasks");
    }
    let bin = match &opts.bin {
        Some(b) => b.clone(),
        None => std::env::current_exe().context("locating the rocp-gpu binary")?,
    };
    let dir = sweep.display().to_string();
    let bin = bin.display().to_string();
    for (what, s) in [("sweep folder", &dir), ("binary path", &bin)] {
        if s.chars().any(|c| c.is_whitespace() || "\"'$`\\".contains(c)) {
            bail!("the {what} '{s}' has whitespace, quotes, $, ` or \\, which the job script cannot carry");
        }
    }
    let mut d: Vec<String> = Vec::new();
    d.push(format!(
        "--job-name={}",
        opts.job_name.clone().unwrap_or_else(|| {
            format!("rocp-{}", sweep.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or("sweep".into()))
        })
    ));
    let throttle = opts.max_parallel.map(|k| format!("%{k}")).unwrap_or_default();
    d.push(format!("--array=0-{}{throttle}", n - 1));
    d.push("--requeue".into());
    d.push("--signal=TERM@120".into());
    d.push("--open-mode=append".into());
    d.push(format!("--output={dir}/tasks/task-%a.slurm.out"));
    d.push("--ntasks=1".into());
    d.push(format!("--cpus-per-task={}", opts.cpus.unwrap_or(1)));
    if let Some(p) = &opts.partition {
        d.push(format!("--partition={p}"));
    }
    if let Some(t) = &opts.time {
        d.push(format!("--time={t}"));
    }
    if let Some(g) = opts.gpus.filter(|&g| g > 0) {
        d.push(format!("--gres=gpu:{g}"));
    }
    if let Some(m) = &opts.mem {
        d.push(format!("--mem={m}"));
    }
    for e in &opts.extra {
        let e = e.trim();
        d.push(if e.starts_with('-') { e.to_string() } else { format!("--{e}") });
    }
    let directives: String = d.iter().map(|x| format!("#SBATCH {x}\n")).collect();
    Ok(format!(
        r#"#!/bin/bash
# rocp-gpu sweep: {n} tasks ({dir}/sweep.toml), one array task each.
# Submit: sbatch {dir}/sweep.sbatch    Progress: rocp-gpu sweep status {dir}
{directives}
# A task stopped by SIGTERM (preemption, `scancel --signal=TERM`, or --signal=TERM@120 before the
# time limit) checkpoints and exits {EXIT_STOPPED}; this script then requeues the job, and its next start
# resumes from the checkpoint. Any other failure is recorded in tasks/task-N.json, not retried.
set -u
BIN="${{ROCP_GPU_BIN:-{bin}}}"
SWEEP="{dir}"
# the CPU backend's threads: this task's CPUs, not the whole node's
export RAYON_NUM_THREADS="${{RAYON_NUM_THREADS:-${{SLURM_CPUS_PER_TASK:-1}}}}"
# the batch shell outlives a SIGTERM sent to it, to requeue the job after the task has stopped
trap 'echo "sweep.sbatch: SIGTERM, waiting for the task to stop"' TERM
echo "sweep.sbatch: task $SLURM_ARRAY_TASK_ID, job ${{SLURM_ARRAY_JOB_ID:-?}}_$SLURM_ARRAY_TASK_ID (id $SLURM_JOB_ID), restart ${{SLURM_RESTART_COUNT:-0}}, on $(hostname), $(date '+%F %T')"
srun --ntasks=1 --cpus-per-task="${{SLURM_CPUS_PER_TASK:-1}}" "$BIN" sweep run "$SWEEP" --task "$SLURM_ARRAY_TASK_ID"
rc=$?
case $rc in
  0) echo "sweep.sbatch: task $SLURM_ARRAY_TASK_ID finished" ;;
  {EXIT_STOPPED}|143)
    echo "sweep.sbatch: task $SLURM_ARRAY_TASK_ID stopped (exit $rc), requeueing job $SLURM_JOB_ID"
    scontrol requeue "$SLURM_JOB_ID" || echo "sweep.sbatch: requeue failed: resume with sbatch --array=$SLURM_ARRAY_TASK_ID $SWEEP/sweep.sbatch"
    ;;
  *) echo "sweep.sbatch: task $SLURM_ARRAY_TASK_ID failed (exit $rc): rocp-gpu sweep status $SWEEP" ;;
esac
exit $rc
"#
    ))
}

/// Write `sweep/sweep.sbatch`.
pub fn write_sbatch(sweep: &Path, plan: &Plan, opts: &SlurmOptions) -> Result<PathBuf> {
    let path = sweep.join("sweep.sbatch");
    super::write_atomic(&path, sbatch_script(sweep, plan, opts)?.as_bytes())?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755))?;
    }
    Ok(path)
}

/// `sbatch --parsable sweep.sbatch`: the array's job id.
pub fn submit(script: &Path) -> Result<String> {
    let out = std::process::Command::new("sbatch")
        .arg("--parsable")
        .arg(script)
        .output()
        .context("running sbatch (is Slurm installed here?)")?;
    if !out.status.success() {
        bail!("sbatch {} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr).trim());
    }
    let id = String::from_utf8_lossy(&out.stdout).trim().to_string();
    Ok(id.split(';').next().unwrap_or(&id).to_string())
}
