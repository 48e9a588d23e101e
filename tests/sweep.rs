//! `rocp-gpu sweep`: planning (sweep.toml, the Slurm job array script), `sweep run` of single
//! tasks (idempotent; a second runner refused), `--local`, and `sweep status` in every state:
//! not started, done, failed (a diverging config), running, stopped by SIGTERM (then resumed to
//! the same metrics as an uninterrupted run, recurrent agent). Tiny networks on the CPU backend.
//! The same against a real Slurm: tests/slurm/run.sh (run by .ci/run).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use rocp_gpu::metrics;
use rocp_gpu::sweep::status::{status, TaskStatus};
use rocp_gpu::sweep::{format_seeds, parse_seeds, Plan};

const BIN: &str = env!("CARGO_BIN_EXE_rocp-gpu");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-sweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn rocp(args: &[&str]) -> Output {
    Command::new(BIN).args(args).env("RAYON_NUM_THREADS", "1").stdin(Stdio::null()).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = rocp(args);
    assert!(o.status.success(), "rocp-gpu {args:?}: {}\n{}", o.status, String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).to_string()
}

const TINY: &[&str] = &[
    "--device",
    "cpu",
    "--set",
    "mlp_hidden=[8]",
    "--set",
    "rnn_hidden=8",
    "--set",
    "rnn_layers=1",
    "--set",
    "warmup_steps=200",
    "--set",
    "eval_every=100",
    "--set",
    "eval_episodes=1",
    "--set",
    "checkpoint_every=200",
    "--set",
    "batch_size=4",
];

fn plan_args<'a>(algos: &'a str, out: &'a str, steps: &'a str) -> Vec<&'a str> {
    let mut v =
        vec!["sweep", "--algos", algos, "--envs", "pendulum-p", "--seeds", "0-1", "--steps", steps, "--out", out];
    v.extend_from_slice(TINY);
    v
}

fn state(dir: &Path, id: usize) -> TaskStatus {
    status(dir).unwrap().into_iter().nth(id).unwrap()
}

/// Every message but /perf, without wall time.
fn content(run: &Path) -> Vec<metrics::MessageContent> {
    let (v, complete) = metrics::deterministic_content(&run.join("metrics.mcap")).unwrap();
    assert!(complete, "{}: metrics not finished", run.display());
    v
}

/// `sweep run DIR --task ID` in a process group of its own (signalled as a whole, as Slurm and
/// Ctrl-C do), its training held after step `hold` (`ROCP_HOLD`).
fn start_task(dir: &str, id: usize, hold: u64) -> std::process::Child {
    use std::os::unix::process::CommandExt;
    Command::new(BIN)
        .args(["sweep", "run", dir, "--task", &id.to_string()])
        .env("RAYON_NUM_THREADS", "1")
        .env("ROCP_HOLD", hold.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap()
}

/// SIGKILL a task started by `start_task` with its training process (a node failure, an
/// out-of-memory kill), and wait until that process is gone too: it is the runner's child, not
/// ours, and lets go of the run lock of `run` as it exits.
fn kill_task(mut child: std::process::Child, run: &Path) {
    // SAFETY: kill(2) on the process group the test started
    assert_eq!(unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) }, 0);
    child.wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while rocp_gpu::lock::is_held(&run.join(rocp_gpu::train::RUN_LOCK)) == Some(true) {
        assert!(Instant::now() < deadline, "the killed training process still holds {}", run.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A planned sweep of one task, SAC on pendulum, seed 0, 400 steps (tiny networks): its
/// folder, that as a string, and the task's run folder.
fn one_sac_task(name: &str) -> (PathBuf, String, PathBuf) {
    let d = tmp(name);
    let ds = d.display().to_string();
    let mut plan =
        vec!["sweep", "--algos", "sac", "--envs", "pendulum", "--seeds", "0", "--steps", "400", "--out", &ds];
    plan.extend_from_slice(TINY);
    ok(&plan);
    let run = d.join("pendulum/sac/seed-0");
    (d, ds, run)
}

/// Set task `id`'s own overrides in DIR/sweep.toml (what a user may edit).
fn set_task_overrides(dir: &Path, id: usize, sets: &[&str]) {
    let path = dir.join("sweep.toml");
    let mut plan: Plan = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    plan.tasks[id].set = sets.iter().map(|s| s.to_string()).collect();
    std::fs::write(&path, toml::to_string(&plan).unwrap()).unwrap();
}

#[test]
fn seeds_parse() {
    assert_eq!(parse_seeds("0-4").unwrap(), vec![0, 1, 2, 3, 4]);
    assert_eq!(parse_seeds("0,3,7").unwrap(), vec![0, 3, 7]);
    assert_eq!(parse_seeds("0-2, 5").unwrap(), vec![0, 1, 2, 5]);
    for bad in ["3-1", "a", "1,1", "", "0-"] {
        assert!(parse_seeds(bad).is_err(), "{bad}");
    }
    assert_eq!(format_seeds(&[0, 1, 2, 3, 5, 7, 8]), "0-3,5,7,8");
}

#[test]
fn plan_and_slurm_script() {
    let d = tmp("plan");
    let ds = d.display().to_string();
    let mut args = vec![
        "sweep",
        "--algos",
        "sac,td3",
        "--envs",
        "pendulum,pendulum-p",
        "--seeds",
        "0-2",
        "--out",
        &ds,
        "--slurm",
        "--partition",
        "gpu",
        "--time",
        "04:00:00",
        "--cpus",
        "4",
        "--gpus",
        "1",
        "--mem",
        "8G",
        "--max-parallel",
        "2",
        "--sbatch=--account=proj",
    ];
    args.extend_from_slice(TINY);
    let out = ok(&args);
    assert!(out.contains("sbatch"), "{out}");
    let plan = Plan::load(&d).unwrap();
    let tasks: Vec<(usize, &str, &str, &str, Vec<u64>)> =
        plan.tasks.iter().map(|t| (t.id, t.algo.as_str(), t.env.as_str(), t.dir.as_str(), t.seeds.clone())).collect();
    assert_eq!(
        tasks,
        vec![
            (0, "sac", "pendulum", "pendulum/sac", vec![0, 1, 2]),
            (1, "td3", "pendulum", "pendulum/td3", vec![0, 1, 2]),
            (2, "sac", "pendulum-p", "pendulum-p/sac", vec![0, 1, 2]),
            (3, "td3", "pendulum-p", "pendulum-p/td3", vec![0, 1, 2]),
        ]
    );
    let cfg = plan.run_config(&plan.tasks[3], 2).unwrap();
    assert_eq!(
        (cfg.algo.as_str(), cfg.env.as_str(), cfg.seed, cfg.mlp_hidden.clone()),
        ("td3", "pendulum-p", 2, vec![8])
    );
    assert_eq!(cfg.device, "cpu");

    let script = std::fs::read_to_string(d.join("sweep.sbatch")).unwrap();
    let canon = std::fs::canonicalize(&d).unwrap().display().to_string();
    for line in [
        "#SBATCH --array=0-3%2".to_string(),
        "#SBATCH --requeue".into(),
        "#SBATCH --signal=TERM@120".into(),
        "#SBATCH --partition=gpu".into(),
        "#SBATCH --time=04:00:00".into(),
        "#SBATCH --cpus-per-task=4".into(),
        "#SBATCH --gres=gpu:1".into(),
        "#SBATCH --mem=8G".into(),
        "#SBATCH --account=proj".into(),
        "#SBATCH --open-mode=append".into(),
        format!("#SBATCH --output={canon}/tasks/task-%a.slurm.out"),
        format!("SWEEP=\"{canon}\""),
    ] {
        assert!(script.lines().any(|l| l == line), "no line '{line}' in\n{script}");
    }
    assert!(script.contains("sweep run \"$SWEEP\" --task \"$SLURM_ARRAY_TASK_ID\""), "{script}");
    assert!(script.contains("scontrol requeue \"$SLURM_JOB_ID\""), "{script}");
    assert!(script.starts_with("#!/bin/bash\n"));
    // bash accepts it
    let st = Command::new("bash").arg("-n").arg(d.join("sweep.sbatch")).status().unwrap();
    assert!(st.success());

    // the same command again continues the sweep; another plan in the same folder is an error
    ok(&args);
    let mut other = args.clone();
    other[6] = "0-3";
    let o = rocp(&other);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("different plan"));
    // one task per seed
    let d2 = tmp("plan-split");
    let d2s = d2.display().to_string();
    ok(&["sweep", "--algos", "sac", "--envs", "pendulum", "--seeds", "3,5", "--split-seeds", "--out", &d2s]);
    let p2 = Plan::load(&d2).unwrap();
    assert_eq!(p2.tasks.iter().map(|t| t.seeds.clone()).collect::<Vec<_>>(), vec![vec![3], vec![5]]);
    // a bad key, algorithm or environment fails at planning, naming it
    let d3 = tmp("plan-bad");
    let d3s = d3.display().to_string();
    for (a, e, set, what) in [
        ("sac", "pendulum", "lerning_rate=1", "lerning_rate"),
        ("sax", "pendulum", "lr=1e-3", "sax"),
        ("sac", "pendulm", "lr=1e-3", "pendulm"),
        ("sac", "pendulum", "seed=3", "--seeds"),
    ] {
        let o = rocp(&["sweep", "--algos", a, "--envs", e, "--seeds", "0", "--set", set, "--out", &d3s]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(what), "{a} {e} {set}: {err}");
        assert!(!d3.join("sweep.toml").exists());
    }
    // a paper config file gives the algorithm and environment
    let d4 = tmp("plan-config");
    let d4s = d4.display().to_string();
    let cfg_file = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/pendulum-p/rsac.toml");
    ok(&["sweep", "--config", cfg_file.to_str().unwrap(), "--seeds", "0-4", "--out", &d4s]);
    let p4 = Plan::load(&d4).unwrap();
    assert_eq!((p4.tasks.len(), p4.tasks[0].algo.as_str(), p4.tasks[0].env.as_str()), (1, "rsac", "pendulum-p"));
    for d in [d, d2, d3, d4] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn run_local_and_status_in_every_state() {
    let d = tmp("local");
    let ds = d.display().to_string();
    // task 0: sac; task 1: td3, diverging (lr 1e38); task 2: rsac, stopped by SIGTERM and resumed
    ok(&plan_args("sac,td3,rsac", &ds, "600"));
    set_task_overrides(&d, 1, &["lr=1e38"]);
    // evaluations (metrics flushes) off the checkpoint steps: a run killed after a checkpoint
    // still has every message up to it
    set_task_overrides(&d, 2, &["steps=1400", "eval_every=300"]);
    let s = status(&d).unwrap();
    assert!(s.iter().all(|t| t.state == "not started" && t.seeds.iter().all(|s| s.step == 0)), "{s:?}");
    let table = ok(&["sweep", "status", &ds]);
    assert!(table.contains("3 tasks: 3 not started"), "{table}");

    // done
    ok(&["sweep", "run", &ds, "--task", "0"]);
    let t0 = state(&d, 0);
    assert_eq!((t0.state.as_str(), t0.attempts), ("done", 1));
    assert!(t0.seeds.iter().all(|s| s.step == 600 && s.checkpoint == Some(600) && s.last_eval_return.is_some()));
    // idempotent: a finished task is not run again
    let run0 = d.join("pendulum-p/sac/seed-0/metrics.mcap");
    let before = std::fs::read(&run0).unwrap();
    ok(&["sweep", "run", &ds, "--task", "0"]);
    assert_eq!(std::fs::read(&run0).unwrap(), before);
    assert_eq!(state(&d, 0).attempts, 1);

    // failed: exit status 1, the training's error in the status
    let o = rocp(&["sweep", "run", &ds, "--task", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    let t1 = state(&d, 1);
    assert_eq!(t1.state, "failed");
    let msg = t1.message.clone().unwrap();
    assert!(msg.contains("seed 0") && msg.contains("seed 1") && msg.contains("NaN"), "{msg}");
    assert_eq!(state(&d, 2).state, "not started");

    // running, then stopped by SIGTERM to its process group (as Slurm and Ctrl-C signal)
    // held after step 450, past the checkpoint at 400, until the SIGTERM below: it cannot
    // finish before it is stopped, however fast the machine
    let mut child = start_task(&ds, 2, 450);
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let t = state(&d, 2);
        if t.state == "running" && t.seeds[0].checkpoint.is_some() {
            assert_eq!(t.pid, Some(child.id()));
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "task 2 ended before it could be stopped");
        assert!(Instant::now() < deadline, "task 2 not running with a checkpoint after 120 s: {t:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY (each kill): kill(2) on the process group the test started
    let signal = |sig: i32| assert_eq!(unsafe { libc::kill(-(child.id() as i32), sig) }, 0, "signal {sig}");
    // paused (SIGSTOP) while it is looked at: it keeps its lock (a second runner waits 2 s for
    // it), and the hold keeps it from finishing
    signal(libc::SIGSTOP);
    let table = ok(&["sweep", "status", &ds]);
    assert!(table.lines().any(|l| l.starts_with("2 ") && l.contains(" running ")), "{table}");
    // a second runner of the same task is refused
    let o = rocp(&["sweep", "run", &ds, "--task", "2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("already running"), "{err}");
    // SIGTERM waits while it is stopped, and is handled first once it continues
    signal(libc::SIGTERM);
    signal(libc::SIGCONT);
    let code = child.wait().unwrap().code();
    assert_eq!(code, Some(75), "a stopped task exits 75");
    let t2 = state(&d, 2);
    assert_eq!(t2.state, "stopped", "{t2:?}");
    // the task's seeds train batched in one process: both stopped at the same step
    assert!(t2.seeds.iter().all(|s| s.state == "started" && s.step < 1400), "{t2:?}");
    assert_eq!(t2.seeds[0].step, t2.seeds[1].step, "{t2:?}");
    let table = ok(&["sweep", "status", &ds]);
    assert!(table.contains("3 tasks: 1 done, 1 stopped, 1 failed"), "{table}");

    // --local: skips task 0, retries task 1 (fails again), resumes task 2 to its end
    let o = rocp(&["sweep", "run", &ds, "--local", "2"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("3 tasks: 2 done, 1 failed"), "{out}");
    let t2 = state(&d, 2);
    assert!(t2.state == "done" && t2.attempts == 2 && t2.seeds.iter().all(|s| s.step == 1400), "{t2:?}");
    assert_eq!(state(&d, 1).attempts, 2);
    let log = std::fs::read_to_string(d.join("tasks/task-2.log")).unwrap();
    assert!(log.contains("seed 0: resuming") && log.contains("(and its batch)"), "{log}");
    // the stopped and resumed run has the metrics of an uninterrupted one
    let run2 = d.join("pendulum-p/rsac/seed-0");
    let reference = tmp("local-ref");
    ok(&["train", "--config", run2.join("config.toml").to_str().unwrap(), "--out", reference.to_str().unwrap()]);
    assert_eq!(content(&run2), content(&reference));

    // a failed task with its config fixed (and its runs deleted) runs again
    set_task_overrides(&d, 1, &[]);
    std::fs::remove_dir_all(d.join("pendulum-p/td3")).unwrap();
    let out = ok(&["sweep", "run", &ds]);
    assert!(out.contains("3 tasks: 3 done"), "{out}");
    // report reads the sweep folder as a folder of runs
    let rep = tmp("local-report");
    let out = ok(&["report", &ds, "--out", rep.to_str().unwrap()]);
    assert!(out.starts_with("6 runs in 3 experiments"), "{out}");
    for p in [d, reference, rep] {
        let _ = std::fs::remove_dir_all(p);
    }
}

#[test]
fn a_task_killed_before_its_first_checkpoint_starts_over() {
    let (d, ds, run) = one_sac_task("early-kill");
    // held at step 50, in the warm-up, long before the first checkpoint (200); then SIGKILL
    // to the runner and its training process, as a node failure or an out-of-memory kill
    let mut child = start_task(&ds, 0, 50);
    let deadline = Instant::now() + Duration::from_secs(120);
    while !run.join("held").exists() {
        assert!(child.try_wait().unwrap().is_none(), "the task ended before step 50");
        assert!(Instant::now() < deadline, "not held at step 50 after 120 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    kill_task(child, &run);
    assert!(run.join("config.toml").exists() && !run.join("checkpoints/step-0000000200").exists());
    // the retry clears what the killed run left and trains it from the start
    ok(&["sweep", "run", &ds, "--task", "0"]);
    let t = state(&d, 0);
    assert_eq!(t.state, "done", "{t:?}");
    let log = std::fs::read_to_string(d.join("tasks/task-0.log")).unwrap();
    assert!(log.contains("no valid checkpoint") && log.contains("starting over"), "{log}");
    let reference = tmp("early-kill-ref");
    ok(&["train", "--config", run.join("config.toml").to_str().unwrap(), "--out", reference.to_str().unwrap()]);
    assert_eq!(content(&run), content(&reference));
    for p in [d, reference] {
        let _ = std::fs::remove_dir_all(p);
    }
}

#[test]
fn a_run_trained_outside_the_sweep_shows_running_and_is_left_to_its_process() {
    let (d, ds, run) = one_sac_task("outside");
    let wait_held = |child: &mut std::process::Child, step: u64| {
        let deadline = Instant::now() + Duration::from_secs(120);
        while std::fs::read_to_string(run.join("held")).ok().as_deref() != Some(&step.to_string()) {
            assert!(child.try_wait().unwrap().is_none(), "ended before step {step}");
            assert!(Instant::now() < deadline, "not held at step {step} after 120 s");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // the task reaches its checkpoint at 200 and is killed (a node failure)
    let mut task = start_task(&ds, 0, 250);
    wait_held(&mut task, 250);
    kill_task(task, &run);
    assert_eq!(state(&d, 0).state, "stopped");
    let record = std::fs::read_to_string(d.join("tasks/task-0.json")).unwrap();
    // then someone resumes the run by hand, outside the sweep
    let mut by_hand = Command::new(BIN)
        .args(["train", "--resume", run.to_str().unwrap()])
        .env("RAYON_NUM_THREADS", "1")
        .env("ROCP_HOLD", "300")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_held(&mut by_hand, 300);
    let t = state(&d, 0);
    assert_eq!(t.state, "running", "{t:?}");
    let note = t.outside.clone().expect("the outside process is named");
    assert!(note.contains("outside the sweep") && note.contains(&format!("pid {}", by_hand.id())), "{note}");
    let table = ok(&["sweep", "status", &ds]);
    assert!(table.contains("running") && table.contains(&format!("pid {}", by_hand.id())), "{table}");
    // the sweep refuses to train it a second time, and leaves its record as it was
    let o = rocp(&["sweep", "run", &ds, "--task", "0"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("trained outside the sweep") && err.contains(&format!("pid {}", by_hand.id())), "{err}");
    assert_eq!(std::fs::read_to_string(d.join("tasks/task-0.json")).unwrap(), record);
    // `--local` leaves it alone too, naming the process
    let o = rocp(&["sweep", "run", &ds, "--local", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("already running") && err.contains("outside the sweep"), "{err}");
    // once that process stops, the task is the sweep's again and finishes
    // SAFETY: kill(2) on the child the test started
    assert_eq!(unsafe { libc::kill(by_hand.id() as i32, libc::SIGTERM) }, 0);
    assert_eq!(by_hand.wait().unwrap().code(), Some(75));
    assert_eq!(state(&d, 0).state, "stopped");
    ok(&["sweep", "run", &ds, "--task", "0"]);
    let t = state(&d, 0);
    assert_eq!((t.state.as_str(), t.seeds[0].step), ("done", 400), "{t:?}");
    let _ = std::fs::remove_dir_all(d);
}
