//! Checkpoints: a run killed (SIGKILL) in the middle of an episode and resumed produces the
//! same metrics, step for step, and the same final actor as an uninterrupted run with the same
//! seed (CPU backend); a corrupt checkpoint is detected and the previous good one is used; a run
//! being trained is locked against a second process, and `rocp-gpu status` follows it from
//! running to done.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use rocp_gpu::metrics;
use rocp_gpu::train::eval::{SavedEval, SAVED_EVAL_FILE};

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
    // and so does the final actor: the same 100 episodes of final-eval.json
    let saved = |d: &Path| SavedEval::read(&d.join(SAVED_EVAL_FILE)).unwrap();
    let (ea, eb) = (saved(&a), saved(&b));
    assert_eq!((ea.returns.len(), ea.checkpoint_step), (100, 1200));
    assert_eq!((ea.returns, ea.lengths), (eb.returns, eb.lengths), "{algo}: the final actors differ after resume");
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

/// `rocp-gpu status DIR --json`'s one run.
fn status_of(dir: &Path) -> serde_json::Value {
    let out = Command::new(BIN).args(["status", "--json"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "status: {}", String::from_utf8_lossy(&out.stderr));
    let mut v: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.len(), 1, "{v:?}");
    v.remove(0)
}

#[test]
fn a_run_being_trained_is_locked_and_status_follows_it() {
    let d = tmp("locked");
    let mut child = common::start_held(&args("sac", "pendulum", &d), 750, std::slice::from_ref(&d), 600, "sac");
    let st = status_of(&d);
    assert_eq!(st["state"], "running", "{st}");
    assert_eq!(st["checkpoint"], 600, "{st}");
    assert!(st["step"].as_u64().unwrap() >= 700 && st["steps"] == 1200, "{st}");
    assert!(st["last_eval_return"].is_number(), "{st}");
    let holder = format!("pid {} on ", child.id());
    assert!(st["note"].as_str().unwrap().starts_with(&holder), "{st}");
    // a second process may not write into it: a resume names the holder, a fresh run refuses
    let out = Command::new(BIN).args(["train", "--resume"]).arg(&d).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("is being trained by another process") && err.contains(&holder), "{err}");
    let out = Command::new(BIN).args(args("sac", "pendulum", &d)).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("already holds a run"), "{err}");
    // stopped by SIGTERM: a checkpoint where it stopped, resumable, then done
    // SAFETY: kill(2) on the child this test started
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    assert_eq!(child.wait().unwrap().code(), Some(75));
    let st = status_of(&d);
    assert_eq!(st["state"], "stopped", "{st}");
    let at = st["checkpoint"].as_u64().unwrap();
    assert!(at > 750 && at < 800 && st["step"] == at, "checkpointed where it stopped: {st}");
    let table = Command::new(BIN).arg("status").arg(&d).output().unwrap();
    let table = String::from_utf8_lossy(&table.stdout);
    assert!(table.contains("1 run: 1 stopped") && table.contains("train --resume"), "{table}");
    assert!(!d.join(SAVED_EVAL_FILE).exists(), "a stopped run has no final evaluation");
    let out = Command::new(BIN).args(["train", "--resume"]).arg(&d).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    // its metrics hold everything up to the checkpoint: nothing to warn about
    assert!(out.status.success() && !err.contains("warning"), "{err}");
    let st = status_of(&d);
    assert_eq!((st["state"].as_str(), st["step"].as_u64()), (Some("done"), Some(1200)), "{st}");
    let saved = SavedEval::read(&d.join(SAVED_EVAL_FILE)).unwrap();
    assert_eq!(saved.checkpoint_step, 1200);
    // status shows it
    assert_eq!(st["final_eval_episodes"], 100, "{st}");
    assert_eq!(st["final_eval_return"].as_f64(), Some(saved.mean_return()), "{st}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn damaged_metrics_are_kept_aside_when_resuming() {
    for damage in ["garbage", "truncated"] {
        let d = tmp(&format!("damaged-{damage}"));
        let mut child = common::start_held(&args("sac", "pendulum", &d), 750, std::slice::from_ref(&d), 600, "sac");
        child.kill().unwrap();
        child.wait().unwrap();
        let path = d.join("metrics.mcap");
        let bytes = std::fs::read(&path).unwrap();
        let damaged = match damage {
            "garbage" => b"not an MCAP file: a disk error or a bad copy".to_vec(),
            // cut inside its first evaluations: what is left lacks the one before the checkpoint
            _ => bytes[..bytes.len() / 2].to_vec(),
        };
        std::fs::write(&path, &damaged).unwrap();
        let out = Command::new(BIN).args(["train", "--resume"]).arg(&d).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{damage}: {err}");
        let said = match damage {
            "garbage" => ["is not an MCAP file", "kept as"],
            _ => ["lacks the evaluation at step 600", "copied to"],
        };
        assert!(said.iter().all(|w| err.contains(w)), "{damage}: {err}");
        let aside: Vec<PathBuf> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("metrics.mcap.unreadable-"))
            .collect();
        assert_eq!(aside.len(), 1, "{damage}: {aside:?}");
        assert_eq!(std::fs::read(&aside[0]).unwrap(), damaged, "{damage}: the damaged file is kept as it was");
        // the new metrics: what was readable up to the checkpoint, then the rest of the run
        let (msgs, complete) = metrics::read(&path).unwrap();
        assert!(complete && msgs.iter().any(|m| m.topic == "/eval" && m.get("step") == Some(1200.0)), "{damage}");
        let first_eval = msgs.iter().find(|m| m.topic == "/eval").and_then(|m| m.get("step")).unwrap();
        match damage {
            "garbage" => {
                assert!(msgs.iter().all(|m| m.get("step").unwrap() > 600.0), "only steps after the checkpoint")
            }
            _ => assert!(first_eval < 600.0, "the readable part is kept (first evaluation at {first_eval})"),
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}
