//! Run records: metrics.mcap written, reopened and checked field by field against the loop's
//! own records; a run killed with SIGKILL keeps a readable file up to its last flush; CSV export.

use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::train::{train, Config, Progress};

fn tiny(steps: u64) -> Config {
    let sets: Vec<String> = [
        format!("steps={steps}"),
        "warmup_steps=100".into(),
        "eval_every=200".into(),
        "eval_episodes=2".into(),
        "mlp_hidden=[16,16]".into(),
    ]
    .to_vec();
    Config::resolve(Some("td3"), Some("pendulum"), None, &sets).unwrap()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-metrics-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn mcap_round_trip_field_by_field() {
    let dir = tmp("roundtrip");
    let out = train(&CpuBackend::<f32>::new(), &tiny(600), Some(&dir), Progress::Quiet).unwrap();
    let path = dir.join("metrics.mcap");
    let (msgs, complete) = rocp_gpu::metrics::read(&path).unwrap();
    assert!(complete);
    let evals: Vec<_> = msgs.iter().filter(|m| m.topic == "/eval").collect();
    let updates: Vec<_> = msgs.iter().filter(|m| m.topic == "/update").collect();
    assert_eq!(evals.len(), out.records.len());
    for ((e, u), r) in evals.iter().zip(&updates).zip(&out.records) {
        assert_eq!(e.get("step"), Some(r.step as f64));
        assert_eq!(e.get("wall_s"), Some(r.wall_s));
        assert_eq!(e.get("eval_return_mean"), Some(r.eval_return_mean));
        assert_eq!(e.get("eval_return_min"), Some(r.eval_return_min));
        assert_eq!(e.get("eval_return_max"), Some(r.eval_return_max));
        assert_eq!(e.get("success_rate"), r.success_rate);
        assert_eq!(u.get("updates"), Some(r.updates as f64));
        assert_eq!(u.get("qf1_loss"), r.qf1_loss);
        assert_eq!(u.get("qf2_values"), r.qf2_values);
        assert_eq!(u.get("actor_loss"), r.actor_loss);
    }
    // pendulum episodes are 200 steps: three of them in 600 steps
    let eps: Vec<_> = msgs.iter().filter(|m| m.topic == "/train/episode").collect();
    assert_eq!(eps.len(), 3);
    assert!(eps.iter().all(|m| m.get("episodic_length") == Some(200.0) && m.get("episodic_return").unwrap() < 0.0));
    // metadata: the resolved config, seed, device, version, git revision
    let meta = rocp_gpu::metrics::metadata(&path).unwrap();
    assert_eq!(meta["algo"], "td3");
    assert_eq!(meta["seed"], "0");
    assert!(meta["device"].starts_with("cpu"));
    assert!(!meta["git_revision"].is_empty() && !meta["version"].is_empty());
    let cfg: Config = toml::from_str(&meta["config"]).unwrap();
    assert_eq!(cfg, tiny(600));
    // CSV export: one file per channel, one row per message
    let files = rocp_gpu::metrics::export_csv(&dir).unwrap();
    let eval_csv = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
    assert_eq!(files.len(), 4);
    assert_eq!(eval_csv.lines().count(), 1 + evals.len());
    assert!(eval_csv.starts_with("step,wall_s,eval_return_mean"));
    // the file itself names its run directory: the same files again
    std::fs::remove_file(dir.join("eval.csv")).unwrap();
    assert_eq!(rocp_gpu::metrics::export_csv(&dir.join("metrics.mcap")).unwrap(), files);
    assert_eq!(std::fs::read_to_string(dir.join("eval.csv")).unwrap(), eval_csv);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_run_keeps_its_metrics_up_to_the_last_flush() {
    let dir = tmp("killed");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rocp-gpu"))
        .args(["train", "--algo", "td3", "--env", "pendulum", "--device", "cpu", "--steps", "1000000"])
        .args([
            "--set",
            "eval_every=200",
            "--set",
            "eval_episodes=1",
            "--set",
            "warmup_steps=100",
            "--set",
            "mlp_hidden=[16,16]",
        ])
        .arg("--out")
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let path = dir.join("metrics.mcap");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let evals = loop {
        std::thread::sleep(std::time::Duration::from_millis(200));
        let n =
            rocp_gpu::metrics::read(&path).map(|(m, _)| m.iter().filter(|m| m.topic == "/eval").count()).unwrap_or(0);
        if n >= 3 {
            break n;
        }
        assert!(std::time::Instant::now() < deadline, "no evaluations appeared");
    };
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    let (msgs, complete) = rocp_gpu::metrics::read(&path).unwrap();
    assert!(!complete, "a killed run has no summary/footer");
    let steps: Vec<f64> = msgs.iter().filter(|m| m.topic == "/eval").map(|m| m.get("step").unwrap()).collect();
    assert!(steps.len() >= evals, "lost flushed evaluations: {steps:?}");
    assert_eq!(steps[..3], [200.0, 400.0, 600.0]);
    let _ = std::fs::remove_dir_all(&dir);
}
