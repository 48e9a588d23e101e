//! Checkpoints: a run killed (SIGKILL) in the middle of an episode and resumed produces the
//! same metrics, step for step, as an uninterrupted run with the same seed (CPU backend); a
//! corrupt checkpoint is detected and the previous good one is used.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use rocp_gpu::metrics;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_rocp-gpu");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-resume-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn args(algo: &str, env: &str, out: &Path) -> Vec<String> {
    // the killed run is held at step 750 (`ROCP_HOLD`), so any length past it will do
    let steps = "1200";
    let mut v: Vec<String> =
        ["train", "--algo", algo, "--env", env, "--device", "cpu", "--steps", steps, "--seed", "3"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    for s in [
        "warmup_steps=300",
        "eval_every=100",
        "eval_episodes=1",
        "checkpoint_every=300",
        "mlp_hidden=[16,16]",
        "rnn_hidden=8",
        "rnn_layers=1",
        "batch_size=4",
    ] {
        v.push("--set".into());
        v.push(s.into());
    }
    v.push("--out".into());
    v.push(out.display().to_string());
    v
}

/// The deterministic content of a finished run's metrics (every message but /perf, no wall time).
fn content(dir: &Path) -> Vec<metrics::MessageContent> {
    let (v, complete) = metrics::deterministic_content(&dir.join("metrics.mcap")).unwrap();
    assert!(complete, "{}: run did not finish its metrics", dir.display());
    v
}

fn kill_mid_episode_and_resume(algo: &str, env: &str) {
    let a = tmp(&format!("{algo}-a"));
    let st = Command::new(BIN).args(args(algo, env, &a)).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap();
    assert!(st.success());

    let b = tmp(&format!("{algo}-b"));
    // hold the run after step 750, past the checkpoint at 600 and the evaluation at 700:
    // episodes end at multiples of 200, so it is in the middle of the episode 600..800
    let mut child = common::start_held(&args(algo, env, &b), 750, std::slice::from_ref(&b), 600, algo);
    child.kill().unwrap();
    child.wait().unwrap();
    let (partial, complete) = metrics::read(&b.join("metrics.mcap")).unwrap();
    assert!(!complete);
    assert!(partial.iter().any(|m| m.topic == "/eval" && m.get("step") == Some(700.0)));

    let st = Command::new(BIN)
        .args(["train", "--resume"])
        .arg(&b)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "{algo}: resume failed");
    let (ca, cb) = (content(&a), content(&b));
    assert_eq!(ca.len(), cb.len(), "{algo}: message counts differ");
    for (i, (x, y)) in ca.iter().zip(&cb).enumerate() {
        assert_eq!(x, y, "{algo}: message {i} differs after resume");
    }
    for d in [a, b] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn resumed_recurrent_run_equals_uninterrupted_run() {
    kill_mid_episode_and_resume("rsac", "pendulum-p");
}

#[test]
fn resumed_mlp_run_equals_uninterrupted_run() {
    kill_mid_episode_and_resume("td3", "pendulum");
}

#[test]
fn corrupt_checkpoints_are_detected_and_skipped() {
    let d = tmp("corrupt");
    let mut a = args("sac", "pendulum", &d);
    a[8] = "1300".into(); // steps
    assert!(Command::new(BIN).args(&a).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap().success());
    let ckpts = d.join("checkpoints");
    let mut list: Vec<_> = std::fs::read_dir(&ckpts).unwrap().map(|e| e.unwrap().path()).collect();
    list.sort();
    assert_eq!(list.len(), 2, "the two newest checkpoints are kept: {list:?}");
    let (good, newest) = (list[0].clone(), list[1].clone());
    // truncate one file of the newest checkpoint
    let f = newest.join("replay.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let e = rocp_gpu::train::checkpoint::verify(&newest).unwrap_err().to_string();
    assert!(e.contains("replay.safetensors") && e.contains("corrupt"), "{e}");
    let (chosen, _) = rocp_gpu::train::checkpoint::latest_valid(&d).unwrap();
    assert_eq!(chosen, good);
    // a checkpoint without its manifest (killed while writing) is skipped too
    std::fs::remove_file(good.join("manifest.json")).unwrap();
    let e = rocp_gpu::train::checkpoint::latest_valid(&d).unwrap_err().to_string();
    assert!(e.contains("corrupt"), "{e}");
    let out = Command::new(BIN).args(["train", "--resume"]).arg(&d).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no manifest") && err.contains("hash mismatch"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
