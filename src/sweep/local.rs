//! `--local N`: the sweep's tasks on this machine, N at a time, each one `rocp-gpu sweep run DIR
//! --task I` process (its output in `tasks/task-I.out`, its training's in `tasks/task-I.log`).
//! Ctrl-C (SIGINT) or SIGTERM stops them all cleanly: nothing new starts, the running tasks
//! checkpoint and stop, and running the same command again continues.

use std::fs::OpenOptions;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use super::{signals, status, task_file, Plan, EXIT_STOPPED};

/// Run every unfinished task of the sweep in `sweep`, `jobs` at a time. Exit status: 0 all done,
/// 1 a task failed, 75 stopped by a signal.
pub fn run_local(sweep: &Path, jobs: usize) -> Result<i32> {
    let plan = Plan::load(sweep)?;
    let jobs = jobs.max(1);
    signals::install();
    let exe = std::env::current_exe().context("locating the rocp-gpu binary")?;
    // the CPU backend's threads: the cores shared out among the tasks running at once
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| (cores / jobs).max(1).to_string());
    let before = status::status(sweep)?;
    let mut pending: std::collections::VecDeque<usize> = before
        .iter()
        .filter(|t| match t.state.as_str() {
            "done" => false,
            "running" => {
                let who = t
                    .outside
                    .clone()
                    .unwrap_or_else(|| format!("pid {} on {}", t.pid.unwrap_or(0), t.host.clone().unwrap_or_default()));
                eprintln!("task {}: already running ({who}), left alone", t.id);
                false
            }
            _ => true,
        })
        .map(|t| t.id)
        .collect();
    let done = before.iter().filter(|t| t.state == "done").count();
    eprintln!(
        "sweep {}: {} tasks, {done} done, {} to run, {jobs} at a time ({threads} CPU threads each)",
        sweep.display(),
        plan.tasks.len(),
        pending.len()
    );
    let (mut running, mut failed, mut stopped): (Vec<(usize, Child, Instant)>, usize, usize) = (vec![], 0, 0);
    let (mut since, mut forwarded) = (None::<Instant>, false);
    loop {
        // a signal that reached only this process is passed on, as `sweep run` does
        if let Some(sig) = signals::caught() {
            if !forwarded && since.get_or_insert_with(Instant::now).elapsed() >= super::task::FORWARD_AFTER {
                forwarded = true;
                for (_, c, _) in &running {
                    signals::send(c.id(), sig);
                }
            }
        }
        while running.len() < jobs && signals::caught().is_none() {
            let Some(id) = pending.pop_front() else { break };
            let t = &plan.tasks[id];
            let out = OpenOptions::new().create(true).append(true).open(task_file(sweep, id, "out"))?;
            let child = Command::new(&exe)
                .args(["sweep", "run"])
                .arg(sweep)
                .args(["--task", &id.to_string()])
                .env("RAYON_NUM_THREADS", &threads)
                .stdin(Stdio::null())
                .stdout(out.try_clone()?)
                .stderr(out)
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?;
            eprintln!("task {id}: {} on {}, seeds {}: started", t.algo, t.env, super::format_seeds(&t.seeds));
            running.push((id, child, Instant::now()));
        }
        if running.is_empty() {
            break;
        }
        let mut i = 0;
        while i < running.len() {
            if let Some(st) = running[i].1.try_wait()? {
                let (id, _, t0) = running.remove(i);
                let secs = t0.elapsed().as_secs_f64();
                match st.code() {
                    Some(0) => eprintln!("task {id}: done in {secs:.1} s"),
                    Some(EXIT_STOPPED) => {
                        stopped += 1;
                        eprintln!("task {id}: stopped after {secs:.1} s (resumable)");
                    }
                    _ => {
                        if signals::caught().is_some() {
                            stopped += 1;
                        } else {
                            failed += 1;
                        }
                        let why = super::task::TaskRecord::load(sweep, id).and_then(|r| r.message).unwrap_or_default();
                        eprintln!(
                            "task {id}: failed ({st}) after {secs:.1} s: {why} (see {})",
                            task_file(sweep, id, "log").display()
                        );
                    }
                }
            } else {
                i += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    print!("{}", status::table(&status::status(sweep)?));
    Ok(if failed > 0 {
        1
    } else if stopped > 0 || signals::caught().is_some() {
        eprintln!("stopped: run the same command (or `rocp-gpu sweep run {}`) to continue", sweep.display());
        EXIT_STOPPED
    } else {
        0
    })
}
