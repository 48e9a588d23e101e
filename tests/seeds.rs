//! Several seeds in one run (`train --seeds`): on the CPU backend seed s of a batched run (in
//! both seed layouts: one batched agent, one agent per seed) writes exactly what the one-seed
//! run `--seed s` writes (every metrics message but the timings, every
//! checkpoint tensor); a batched run killed mid-episode and resumed equals the uninterrupted
//! one; SIGTERM stops cleanly (status 75) and resumes exactly; a diverging seed stops while the
//! others finish; every agent and cell runs batched.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rocp_gpu::metrics;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_rocp-gpu");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-seeds-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A small run of `algo` on `env` (pendulum episodes are 200 steps).
fn args(algo: &str, env: &str, steps: u64, seeds: &str, out: &Path) -> Vec<String> {
    let mut v: Vec<String> = ["train", "--algo", algo, "--env", env, "--device", "cpu"].map(String::from).to_vec();
    v.extend(["--steps".into(), steps.to_string()]);
    if seeds.contains(['-', ',']) {
        v.extend(["--seeds".into(), seeds.into()]);
    } else {
        v.extend(["--seed".into(), seeds.into()]);
    }
    for s in [
        "warmup_steps=250",
        "eval_every=150",
        "eval_episodes=1",
        "checkpoint_every=250",
        "mlp_hidden=[16,16]",
        "rnn_hidden=8",
        "rnn_layers=1",
        "batch_size=4",
    ] {
        v.extend(["--set".into(), s.into()]);
    }
    v.extend(["--out".into(), out.display().to_string()]);
    v
}

fn run(a: &[String], env: &[(&str, &str)]) -> Output {
    Command::new(BIN).args(a).envs(env.iter().copied()).output().unwrap()
}

/// The deterministic content of a finished run's metrics (every message but /perf, no wall time).
fn content(dir: &Path) -> Vec<metrics::MessageContent> {
    let (v, complete) = metrics::deterministic_content(&dir.join("metrics.mcap")).unwrap();
    assert!(complete, "{}: run did not finish its metrics", dir.display());
    v
}

fn assert_same_content(a: &Path, b: &Path, what: &str) {
    let (ca, cb) = (content(a), content(b));
    assert!(ca.len() > 5, "{what}: too few messages");
    assert_eq!(ca.len(), cb.len(), "{what}: message counts differ");
    for (i, (x, y)) in ca.iter().zip(&cb).enumerate() {
        assert_eq!(x, y, "{what}: message {i} differs");
    }
}

/// Every tensor and metadata entry of a safetensors file, values as bit patterns (the file's
/// bytes may differ: safetensors writes its metadata map in hash order).
fn tensors(p: &Path) -> Vec<(String, Vec<u64>)> {
    let (arrays, meta) = rocp_gpu::store::read_arrays(p).unwrap();
    let mut v: Vec<(String, Vec<u64>)> =
        arrays.into_iter().map(|(k, a)| (k, a.iter().map(|x| x.to_bits()).collect())).collect();
    v.extend(meta.into_iter().map(|(k, m)| (format!("meta {k}={m}"), vec![])));
    v
}

/// Every checkpoint's tensor files, bit for bit (state.json differs in its wall time).
fn assert_same_checkpoints(a: &Path, b: &Path, what: &str) {
    let list = |d: &Path| {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(d.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).collect();
        v.sort();
        v
    };
    let (la, lb) = (list(a), list(b));
    assert_eq!(
        la.iter().map(|p| p.file_name()).collect::<Vec<_>>(),
        lb.iter().map(|p| p.file_name()).collect::<Vec<_>>()
    );
    for (ca, cb) in la.iter().zip(&lb) {
        let mut n = 0;
        for e in std::fs::read_dir(ca).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "safetensors") {
                let other = cb.join(p.file_name().unwrap());
                assert!(tensors(&p) == tensors(&other), "{what}: {} differs", other.display());
                n += 1;
            }
        }
        assert!(n >= 4, "{what}: {} holds {n} tensor files", ca.display());
    }
}

/// A config.toml's text without its `seed_layout` line (a speed setting).
fn config_text(dir: &Path) -> String {
    let t = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    t.lines().filter(|l| !l.starts_with("seed_layout")).collect::<Vec<_>>().join("\n")
}

/// Seeds 4, 1, 7 in one run, in both layouts (one batched agent; one agent per seed side by
/// side), against the three one-seed runs.
fn batched_equals_single(algo: &str, env: &str) {
    let layouts = ["batched", "per-seed"];
    let dirs: Vec<PathBuf> = layouts.iter().map(|l| tmp(&format!("{algo}-{l}"))).collect();
    for (l, d) in layouts.iter().zip(&dirs) {
        let mut a = args(algo, env, 700, "4,1,7", d);
        a.extend(["--set".into(), format!("seed_layout=\"{l}\"")]);
        let o = run(&a, &[]);
        assert!(o.status.success(), "{algo} {l}: {}", String::from_utf8_lossy(&o.stderr));
    }
    for seed in [4, 1, 7] {
        let one = tmp(&format!("{algo}-single-{seed}"));
        let o = run(&args(algo, env, 700, &seed.to_string(), &one), &[]);
        assert!(o.status.success(), "{algo}: {}", String::from_utf8_lossy(&o.stderr));
        for (l, d) in layouts.iter().zip(&dirs) {
            let batched = d.join(format!("seed-{seed}"));
            let what = format!("{algo} seed {seed} ({l})");
            assert_same_content(&one, &batched, &what);
            assert_same_checkpoints(&one, &batched, &what);
            assert_eq!(config_text(&one), config_text(&batched), "{what}: each seed's config is the one-seed config");
        }
        let _ = std::fs::remove_dir_all(one);
    }
    for d in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn batched_rsac_seeds_equal_single_seed_runs() {
    batched_equals_single("rsac", "pendulum-p");
}

#[test]
fn batched_td3_seeds_equal_single_seed_runs() {
    batched_equals_single("td3", "pendulum");
}

#[test]
fn batched_sac_seeds_equal_single_seed_runs() {
    batched_equals_single("sac", "pendulum");
}

#[test]
fn killed_batched_run_resumes_exactly() {
    let seeds = [0u64, 5];
    let a = tmp("kill-a");
    assert!(run(&args("rsac", "pendulum-p", 1500, "0,5", &a), &[]).status.success());
    let b = tmp("kill-b");
    let dirs: Vec<PathBuf> = seeds.iter().map(|s| b.join(format!("seed-{s}"))).collect();
    // held at 700, past the checkpoint at 500 and the evaluation at 600: killed inside the
    // episode 600..800
    let mut child = common::start_held(&args("rsac", "pendulum-p", 1500, "0,5", &b), 700, &dirs, 500, "batched rsac");
    child.kill().unwrap();
    child.wait().unwrap();
    // resume the batch through the folder that holds its seeds
    let o = Command::new(BIN).args(["train", "--resume"]).arg(&b).output().unwrap();
    assert!(o.status.success(), "resume: {}", String::from_utf8_lossy(&o.stderr));
    for s in seeds {
        let name = format!("seed-{s}");
        assert_same_content(&a.join(&name), &b.join(&name), &format!("resumed seed {s}"));
    }
    for d in [a, b] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn sigterm_checkpoints_and_resumes_exactly() {
    for (algo, env) in [("rsac", "pendulum-p"), ("sac", "pendulum")] {
        let steps = 1500;
        let a = tmp(&format!("term-{algo}-a"));
        assert!(run(&args(algo, env, steps, "2,3", &a), &[]).status.success());
        let b = tmp(&format!("term-{algo}-b"));
        let dirs: Vec<PathBuf> = [2, 3].iter().map(|s| b.join(format!("seed-{s}"))).collect();
        // held at 460, past the checkpoint at 250 and the evaluation at 450
        let child = common::start_held(&args(algo, env, steps, "2,3", &b), 460, &dirs, 250, algo);
        let st = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
        assert!(st.success());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(75), "{algo}: a clean stop exits with 75: {err}");
        assert!(err.contains("resume with: rocp-gpu train --resume"), "{err}");
        // the stop wrote a checkpoint at the step it reached, not at a checkpoint_every multiple
        let (_, at) = rocp_gpu::train::checkpoint::latest_valid(&dirs[0]).unwrap();
        assert!(at > 0 && at < steps, "{algo}: stopped at {at}");
        // resume through one seed's folder: both seeds continue
        let o = Command::new(BIN).args(["train", "--resume"]).arg(&dirs[1]).output().unwrap();
        assert!(o.status.success(), "{algo} resume: {}", String::from_utf8_lossy(&o.stderr));
        for s in [2, 3] {
            let name = format!("seed-{s}");
            assert_same_content(&a.join(&name), &b.join(&name), &format!("{algo} seed {s} after SIGTERM"));
        }
        for d in [a, b] {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

#[test]
fn a_diverging_seed_stops_while_the_others_finish() {
    let d = tmp("diverge");
    let o = run(&args("sac", "pendulum", 1000, "0-2", &d), &[("ROCP_FAULT", "1@600")]);
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert_eq!(o.status.code(), Some(1), "a diverged seed fails the run: {out}{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("seed 1 stopped at step") && err.contains("diverged"), "{err}");
    assert!(err.contains("last good checkpoint") && err.contains("step-0000000500"), "{err}");
    assert!(err.contains("1 of 3 seeds diverged: 1"), "{err}");
    assert!(out.contains("seed 1: FAILED"), "{out}");
    // stderr is a pipe here, as in a log: a line per evaluation of each seed (every 150 steps
    // and at the end; seed 1's last is at 600, before its poisoned update)
    let evals = |s: u64| err.lines().filter(|l| l.starts_with(&format!("seed {s:<3} step"))).count();
    assert_eq!((evals(0), evals(1), evals(2)), (7, 4, 7), "{err}");
    for s in [0, 2] {
        let (_, at) = rocp_gpu::train::checkpoint::latest_valid(&d.join(format!("seed-{s}"))).unwrap();
        assert_eq!(at, 1000, "seed {s} finishes");
    }
    let (_, at) = rocp_gpu::train::checkpoint::latest_valid(&d.join("seed-1")).unwrap();
    assert_eq!(at, 500, "the diverged seed keeps its last good checkpoint");
    // the healthy seeds equal their one-seed runs
    let one = tmp("diverge-single");
    assert!(run(&args("sac", "pendulum", 1000, "2", &one), &[]).status.success());
    assert_same_content(&one, &d.join("seed-2"), "healthy seed 2");
    // resuming the batch leaves the failed seed alone
    let o = Command::new(BIN).args(["train", "--resume"]).arg(&d).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("diverged earlier"), "{err}");
    for x in [d, one] {
        let _ = std::fs::remove_dir_all(x);
    }
}

#[test]
fn seeds_run_with_every_agent_and_cell() {
    let d = tmp("every");
    let mut cases: Vec<(String, String, &str)> = Vec::new();
    for algo in ["ddpg", "td3", "sac"] {
        cases.push((algo.into(), "pendulum".into(), "lstm"));
    }
    for algo in ["rdpg", "rtd3", "rsac", "rsac-share"] {
        for cell in ["lstm", "gru", "vrnn"] {
            cases.push((algo.into(), "pendulum-p".into(), cell));
        }
    }
    for (algo, env, cell) in cases {
        let out = d.join(format!("{algo}-{cell}"));
        let mut a = args(&algo, &env, 300, "0-1", &out);
        a.extend(["--set".into(), format!("cell=\"{cell}\""), "--set".into(), "warmup_steps=200".into()]);
        let o = run(&a, &[]);
        assert!(o.status.success(), "{algo}/{cell}: {}", String::from_utf8_lossy(&o.stderr));
        for s in [0, 1] {
            let (_, at) = rocp_gpu::train::checkpoint::latest_valid(&out.join(format!("seed-{s}"))).unwrap();
            assert_eq!(at, 300, "{algo}/{cell} seed {s}");
        }
    }
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn seed_lists_are_checked() {
    let d = tmp("dup");
    for (seeds, want) in [("0,0", "given twice"), ("3-1", "empty"), ("a-b", "not a seed")] {
        let o = run(&args("sac", "pendulum", 300, seeds, &d), &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want) && !err.contains("panicked"), "{seeds}: {err}");
    }
    let mut a = args("sac", "pendulum", 300, "0-1", &d);
    a.extend(["--seed".into(), "3".into()]);
    let o = run(&a, &[]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("cannot be used with"));
    assert!(!d.exists(), "a rejected command writes nothing");
}
