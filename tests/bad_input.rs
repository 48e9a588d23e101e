//! The bad-input corpus: every case runs the binary and must exit non-zero with exactly one
//! `error:` line on stderr that names the problem (asserted on key words), never a panic, and
//! never a changed file in an existing run directory (every file hashed before and after).
//! Covered: malformed and truncated TOML, wrong value types, zero or negative sizes (file and
//! `--set`), unknown cell, algorithm, env, device and key in a config file, `train --resume`,
//! `eval --checkpoint` and `export csv` on folders that are no run, runs whose checkpoint
//! manifests or safetensors are corrupt or truncated, `report` on an empty folder, a fresh run
//! into an existing one, and writes that fail at a file-size limit (checkpoint and metrics).

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_rocp-gpu");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-bad-input-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A tiny run in `dir/run` for the cases to point at: SAC on pendulum, 400 steps, checkpoints at
/// 200 and 400 (about 0.2 s).
fn tiny_run(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    let out = Command::new(BIN)
        .args(["train", "--algo", "sac", "--env", "pendulum", "--steps", "400", "--device", "cpu"])
        .args(["--set", "eval_every=200", "--set", "eval_episodes=2", "--set", "warmup_steps=100"])
        .args(["--set", "checkpoint_every=200", "--set", "mlp_hidden=[8]", "--set", "buffer_capacity=1000"])
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "the tiny run failed: {}", String::from_utf8_lossy(&out.stderr));
    for step in [200, 400] {
        assert!(run.join(format!("checkpoints/step-{step:010}/manifest.json")).is_file());
    }
    run
}

/// Every file under `dir` (relative path) with its hash: any change, addition or removal shows.
fn hashes(dir: &Path) -> BTreeMap<PathBuf, u64> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, u64>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if p.file_name().is_some_and(|n| n == "run.lock") {
                // every process that takes the run's lock writes its pid there: not the run's data
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    rocp_gpu::store::fnv1a(&std::fs::read(&p).unwrap()),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Run the binary with `args` (and a file-size limit in bytes); it must fail without a panic and
/// with exactly one `error:` line, which is returned with the exit code.
fn fails_with_limit<S: AsRef<OsStr>>(args: &[S], fsize: Option<u64>) -> (String, Option<i32>) {
    let mut cmd = Command::new(BIN);
    cmd.args(args);
    if let Some(limit) = fsize {
        use std::os::unix::process::CommandExt;
        // SAFETY: only setrlimit (async-signal-safe) runs in the forked child before exec.
        unsafe {
            cmd.pre_exec(move || {
                let r = libc::rlimit { rlim_cur: limit as libc::rlim_t, rlim_max: limit as libc::rlim_t };
                if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    let out = cmd.output().unwrap();
    let shown: Vec<String> = args.iter().map(|a| a.as_ref().to_string_lossy().to_string()).collect();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "rocp-gpu {shown:?} succeeded; stderr:\n{stderr}");
    {
        use std::os::unix::process::ExitStatusExt;
        let signal = out.status.signal();
        assert!(signal.is_none(), "rocp-gpu {shown:?} was killed by signal {signal:?}; stderr:\n{stderr}");
    }
    assert!(!stderr.contains("panicked"), "rocp-gpu {shown:?} panicked:\n{stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(errors.len(), 1, "rocp-gpu {shown:?}: expected one error line, stderr:\n{stderr}");
    (errors[0].to_string(), out.status.code())
}

fn fails<S: AsRef<OsStr>>(args: &[S]) -> String {
    fails_with_limit(args, None).0
}

/// The error line of `args` contains every one of `words`.
fn fails_naming<S: AsRef<OsStr>>(args: &[S], words: &[&str]) -> String {
    let line = fails(args);
    for w in words {
        assert!(line.contains(w), "error line lacks {w:?}: {line}");
    }
    line
}

fn config_file(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn train_with(file: &str) -> Vec<String> {
    ["train", "--config", file, "--device", "cpu"].iter().map(|s| s.to_string()).collect()
}

#[test]
fn malformed_and_truncated_toml() {
    let d = tmp("toml");
    let f = config_file(&d, "unclosed.toml", "algo = \"sac\"\nenv = \"pendulum\nsteps = 10\n");
    fails_naming(&train_with(&f), &["unclosed.toml", "line 2", "not valid TOML"]);
    let f = config_file(&d, "truncated.toml", "algo = \"sac\"\nenv = \"pendulum\"\nmlp_hidden = [8, 8");
    fails_naming(&train_with(&f), &["truncated.toml", "line 3", "not valid TOML"]);
    let f = config_file(&d, "binary.toml", "\u{0}\u{1}\u{2}garbage = = =");
    fails_naming(&train_with(&f), &["binary.toml", "not valid TOML"]);
    let f = config_file(&d, "empty.toml", "");
    fails_naming(&train_with(&f), &["no algo given", "--algo"]);
    fails_naming(&train_with(&d.join("missing.toml").display().to_string()), &["missing.toml", "No such file"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn wrong_value_types() {
    let d = tmp("types");
    let head = "algo = \"sac\"\nenv = \"pendulum\"\n";
    for (name, line, words) in [
        ("steps_string", "steps = \"ten\"", &["'steps'", "positive integer", "\"ten\""][..]),
        ("mlp_int", "mlp_hidden = 5", &["'mlp_hidden'", "list of positive integers", "got 5"]),
        ("mlp_negative", "mlp_hidden = [8, -1]", &["'mlp_hidden'", "list of positive integers"]),
        ("mlp_zero", "mlp_hidden = [0]", &["'mlp_hidden'", "list of positive integers"]),
        ("bool_int", "prev_action = 3", &["'prev_action'", "true or false"]),
        ("lr_string", "lr = \"fast\"", &["'lr'", "positive number", "\"fast\""]),
        ("lr_nan", "lr = nan", &["'lr'", "positive number", "NaN"]),
        ("gamma", "gamma = 1.5", &["'gamma'", "[0, 1]", "1.5"]),
        ("seed_float", "seed = 1.5", &["'seed'", "integer", "1.5"]),
        ("algo_int", "algo = 3", &["'algo'", "string"]),
        ("clip", "target_noise_clip = -1.0", &["'target_noise_clip'", ">= 0"]),
        ("grad_clip", "grad_clip = 0", &["'grad_clip'", "positive number", "none"]),
        ("policy_delay", "policy_delay = 0", &["'policy_delay'", "positive integer"]),
        ("eval_episodes", "eval_episodes = 0", &["'eval_episodes'", "positive integer"]),
    ] {
        let text =
            if line.starts_with("algo") { format!("env = \"pendulum\"\n{line}\n") } else { format!("{head}{line}\n") };
        let f = config_file(&d, &format!("{name}.toml"), &text);
        let line = fails_naming(&train_with(&f), words);
        assert!(line.contains(&format!("{name}.toml")), "the error names the file: {line}");
    }
    // the same through --set (no file to name)
    let set = |kv: &str| -> Vec<String> {
        ["train", "--algo", "sac", "--env", "pendulum", "--device", "cpu", "--set", kv]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    fails_naming(&set("steps=ten"), &["'steps'", "positive integer", "\"ten\""]);
    fails_naming(&set("mlp_hidden=5"), &["'mlp_hidden'", "list of positive integers"]);
    fails_naming(&set("cell=\"lstmx\""), &["'cell'", "lstm", "gru", "vrnn", "lstmx"]);
    fails_naming(&set("steps"), &["key=value"]);
    fails_naming(&set("lerning_rate=1"), &["lerning_rate", "valid keys", "grad_clip"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn zero_or_negative_sizes() {
    let d = tmp("sizes");
    for key in ["steps", "batch_size", "eval_every", "buffer_capacity"] {
        for v in ["0", "-1"] {
            let words = [format!("'{key}'"), "positive integer".to_string(), format!("got {v}")];
            let words: Vec<&str> = words.iter().map(String::as_str).collect();
            let f = config_file(
                &d,
                &format!("{key}{v}.toml"),
                &format!("algo = \"sac\"\nenv = \"pendulum\"\n{key} = {v}\n"),
            );
            fails_naming(&train_with(&f), &words);
            let kv = format!("{key}={v}");
            fails_naming(&["train", "--algo", "td3", "--env", "pendulum", "--device", "cpu", "--set", &kv], &words);
        }
    }
    fails_naming(&["train", "--algo", "sac", "--env", "pendulum", "--steps", "0"], &["'steps'", "positive integer"]);
    // clap's own error for a negative --steps
    fails_naming(&["train", "--algo", "sac", "--env", "pendulum", "--steps=-5"], &["--steps", "-5"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn unknown_names_in_a_config_file() {
    let d = tmp("names");
    let f = config_file(&d, "cell.toml", "algo = \"rsac\"\nenv = \"pendulum-p\"\ncell = \"lstmx\"\n");
    fails_naming(&train_with(&f), &["cell.toml", "'cell'", "\"lstm\", \"gru\", \"vrnn\"", "lstmx"]);
    let f = config_file(&d, "algo.toml", "algo = \"sacx\"\nenv = \"pendulum\"\n");
    fails_naming(&train_with(&f), &["algo.toml", "sacx", "valid algorithms", "rsac-share"]);
    let f = config_file(&d, "env.toml", "algo = \"sac\"\nenv = \"pendulumx\"\n");
    fails_naming(&train_with(&f), &["env.toml", "pendulumx", "watermaze"]);
    let f = config_file(&d, "key.toml", "algo = \"sac\"\nenv = \"pendulum\"\nlerning_rate = 1\n");
    fails_naming(&train_with(&f), &["key.toml", "lerning_rate", "valid keys"]);
    // no --device on the command line here: it would override the file's
    let f = config_file(&d, "device.toml", "algo = \"sac\"\nenv = \"pendulum\"\ndevice = \"tpu\"\n");
    fails_naming(&["train", "--config", &f], &["device.toml", "tpu", "software"]);
    let f = config_file(&d, "sampling.toml", "algo = \"rsac\"\nenv = \"pendulum-p\"\nepisode_sampling = \"all\"\n");
    fails_naming(&train_with(&f), &["'episode_sampling'", "uniform", "length"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn folders_that_are_no_run() {
    let d = tmp("norun");
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let file = d.join("a-file");
    std::fs::write(&file, "not a run").unwrap();
    let missing = d.join("missing");
    for (dir, words) in [
        (&empty, &["not a run directory"][..]),
        (&file, &["a file, not a run directory"]),
        (&missing, &["no such run directory"]),
    ] {
        let s = dir.display().to_string();
        fails_naming(&["train", "--resume", &s, "--device", "cpu"], words);
        fails_naming(&["eval", "--checkpoint", &s, "--device", "cpu"], words);
        fails_naming(&["export", "csv", &s], words);
    }
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0, "nothing was written into the empty folder");
    fails_naming(
        &["report", &empty.display().to_string(), "--out", &d.join("rep").display().to_string()],
        &["no run directory"],
    );
    assert!(!d.join("rep").exists());
    // a run that has no checkpoint yet: eval speaks of evaluating, resume of resuming
    let run = tiny_run(&d);
    let young = d.join("young");
    std::fs::create_dir_all(&young).unwrap();
    std::fs::copy(run.join("config.toml"), young.join("config.toml")).unwrap();
    let before = hashes(&young);
    let s = young.display().to_string();
    fails_naming(&["eval", "--checkpoint", &s, "--device", "cpu"], &["no checkpoint to evaluate"]);
    fails_naming(&["train", "--resume", &s, "--device", "cpu"], &["no checkpoint to resume from"]);
    assert_eq!(before, hashes(&young));
    // a checkpoint folder given for its run
    let ckpt = run.join("checkpoints").join("step-0000000400");
    let before = hashes(&run);
    fails_naming(
        &["eval", "--checkpoint", &ckpt.display().to_string(), "--device", "cpu"],
        &["a checkpoint, not a run directory", &run.display().to_string()],
    );
    assert_eq!(before, hashes(&run));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn an_existing_run_is_never_changed_by_bad_input() {
    let d = tmp("existing");
    let run = &tiny_run(&d);
    let before = hashes(run);
    let r = run.display().to_string();
    let bad = config_file(&d, "bad.toml", "algo = \"sac\"\nenv = \"pendulum\"\nbatch_size = 0\n");
    // a fresh run into an existing run's folder, with a bad and with a good config
    fails_naming(&["train", "--config", &bad, "--device", "cpu", "--out", &r], &["'batch_size'"]);
    fails_naming(
        &["train", "--algo", "sac", "--env", "pendulum", "--steps", "10", "--out", &r],
        &["already holds a run", "--resume"],
    );
    // options that resume does not take
    fails_naming(&["train", "--resume", &r, "--steps", "10"], &["--steps"]);
    fails_naming(&["train", "--resume", &r, "--set", "batch_size=0"], &["--set"]);
    // eval that would overwrite the run's own files, or evaluate nothing
    for target in ["metrics.mcap", "config.toml", "checkpoints/step-0000000400/actor.safetensors"] {
        let rec = run.join(target).display().to_string();
        fails_naming(&["eval", "--checkpoint", &r, "--device", "cpu", "--record", &rec], &["refusing to overwrite"]);
    }
    fails_naming(&["eval", "--checkpoint", &r, "--device", "cpu", "--episodes", "0"], &["--episodes"]);
    assert_eq!(before, hashes(run), "a file of the run changed");
    // repeated or malformed seed lists, and a batched run into the folder that holds this run
    let parent = run.parent().unwrap().display().to_string();
    for (seeds, words) in
        [("0,0", &["seed 0 is given twice"][..]), ("4-2", &["range 4-2 is empty"]), ("x", &["'x' is not a seed"])]
    {
        fails_naming(&["train", "--algo", "sac", "--env", "pendulum", "--seeds", seeds, "--out", &parent], words);
    }
    // a batch whose seed 0 folder already holds a run: refused before any seed is written
    let batch = d.join("batch");
    std::fs::create_dir_all(batch.join("seed-0")).unwrap();
    std::fs::copy(run.join("config.toml"), batch.join("seed-0").join("config.toml")).unwrap();
    let b = batch.display().to_string();
    fails_naming(
        &["train", "--algo", "sac", "--env", "pendulum", "--seeds", "99,0", "--out", &b],
        &["seed-0", "already holds a run"],
    );
    assert!(!batch.join("seed-99").exists(), "nothing is written for the other seeds");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn corrupt_checkpoints_are_errors_that_name_the_file() {
    // manifests
    let run = tiny_run(&tmp("manifest"));
    for step in [200, 400] {
        std::fs::write(run.join(format!("checkpoints/step-{step:010}/manifest.json")), "{\"step\": 4").unwrap();
    }
    let before = hashes(&run);
    let r = run.display().to_string();
    fails_naming(
        &["eval", "--checkpoint", &r, "--device", "cpu"],
        &["no valid checkpoint to evaluate", "step-0000000400", "step-0000000200", "manifest.json is corrupt"],
    );
    fails_naming(
        &["train", "--resume", &r, "--device", "cpu"],
        &["no valid checkpoint to resume from", "manifest.json"],
    );
    assert_eq!(before, hashes(&run));
    let _ = std::fs::remove_dir_all(run.parent().unwrap());

    // safetensors: the newest truncated, the older one with a flipped byte
    let run = tiny_run(&tmp("safetensors"));
    let newest = run.join("checkpoints/step-0000000400/replay.safetensors");
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() / 3]).unwrap();
    let r = run.display().to_string();
    // the older checkpoint still evaluates, with a warning naming the bad file
    let out =
        Command::new(BIN).args(["eval", "--checkpoint", &r, "--device", "cpu", "--episodes", "1"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("replay.safetensors is corrupt or truncated"), "{stderr}");
    let older = run.join("checkpoints/step-0000000200/actor.safetensors");
    let mut bytes = std::fs::read(&older).unwrap();
    let i = bytes.len() - 3;
    bytes[i] ^= 0x55;
    std::fs::write(&older, &bytes).unwrap();
    let before = hashes(&run);
    fails_naming(
        &["eval", "--checkpoint", &r, "--device", "cpu"],
        &[
            "no valid checkpoint to evaluate",
            "replay.safetensors is corrupt or truncated",
            "actor.safetensors is corrupt or truncated",
        ],
    );
    fails_naming(
        &["train", "--resume", &r, "--device", "cpu"],
        &["no valid checkpoint to resume from", "hash mismatch"],
    );
    assert_eq!(before, hashes(&run));
    // a corrupt config.toml in the run
    std::fs::write(run.join("config.toml"), "algo = \"sac\"\nenv = [").unwrap();
    let before = hashes(&run);
    fails_naming(&["eval", "--checkpoint", &r, "--device", "cpu"], &["config.toml", "not valid TOML"]);
    fails_naming(&["train", "--resume", &r, "--device", "cpu"], &["config.toml", "not valid TOML"]);
    assert_eq!(before, hashes(&run));
    let _ = std::fs::remove_dir_all(run.parent().unwrap());
}

/// A checkpoint write that fails at the file-size limit (EFBIG, as on a full disk) is one error
/// line naming the file and the OS error; the process is not killed by SIGXFSZ; the previous
/// checkpoint stays the newest valid one and no half checkpoint is left.
#[test]
fn a_failed_checkpoint_write_keeps_the_previous_checkpoint() {
    let run = tiny_run(&tmp("fsize"));
    // resume from step 200: the run writes metrics (a few KB) and then, at step 400, a
    // checkpoint whose replay.safetensors (about 29 KB) passes the limit
    std::fs::remove_dir_all(run.join("checkpoints/step-0000000400")).unwrap();
    let limit = 16 * 1024;
    let replay_200 = std::fs::metadata(run.join("checkpoints/step-0000000200/replay.safetensors")).unwrap().len();
    assert!(replay_200 < limit && 2 * replay_200 > limit, "the limit no longer sits between the checkpoints' sizes");
    let kept: BTreeMap<PathBuf, u64> = hashes(&run.join("checkpoints/step-0000000200"));
    let r = run.display().to_string();
    let (line, code) = fails_with_limit(&["train", "--resume", &r, "--device", "cpu"], Some(limit));
    assert_eq!(code, Some(1), "{line}");
    assert!(line.contains("replay.safetensors") && line.contains("File too large"), "{line}");
    assert_eq!(kept, hashes(&run.join("checkpoints/step-0000000200")), "the previous checkpoint changed");
    let left: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(left, ["step-0000000200"], "a half checkpoint or the temporary folder was left");
    let (ckpt, step) = rocp_gpu::train::checkpoint::latest_valid(&run).unwrap();
    assert_eq!((step, ckpt), (200, run.join("checkpoints/step-0000000200")));
    let out =
        Command::new(BIN).args(["eval", "--checkpoint", &r, "--device", "cpu", "--episodes", "1"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // and the run resumes from it once the limit is gone
    let out = Command::new(BIN).args(["train", "--resume", &r, "--device", "cpu"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(rocp_gpu::train::checkpoint::latest_valid(&run).unwrap().1, 400);
    let _ = std::fs::remove_dir_all(run.parent().unwrap());
}

/// Metrics that cannot be written (the limit is above config.toml, below the first flush of
/// metrics.mcap) are one error line naming metrics.mcap.
#[test]
fn a_failed_metrics_write_is_an_error_naming_the_file() {
    let d = tmp("fsize-metrics");
    let run = d.join("run").display().to_string();
    let (line, code) = fails_with_limit(
        &[
            "train",
            "--algo",
            "sac",
            "--env",
            "pendulum",
            "--steps",
            "400",
            "--device",
            "cpu",
            "--set",
            "eval_every=200",
            "--set",
            "eval_episodes=1",
            "--set",
            "warmup_steps=100",
            "--set",
            "mlp_hidden=[8]",
            "--out",
            &run,
        ],
        Some(1024),
    );
    assert_eq!(code, Some(1), "{line}");
    assert!(line.contains("metrics.mcap") && line.contains("File too large"), "{line}");
    assert!(Path::new(&run).join("config.toml").is_file());
    let _ = std::fs::remove_dir_all(&d);
}
