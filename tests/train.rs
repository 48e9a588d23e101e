//! The training loop end to end: configs, errors, learning on the CPU backend (small networks,
//! CI-sized budgets; thresholds set from measured runs, see RESULTS.md), every agent running,
//! the wgpu path, divergence detection.

mod common;

use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::train::{train, Config, Progress};

fn cfg(algo: &str, env: &str, sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::resolve(Some(algo), Some(env), None, &sets).unwrap()
}

#[test]
fn every_paper_config_resolves() {
    // configs/ENV/ALGO.toml (the paper's experiments), configs/fidelity/ENV/ALGO.toml (the
    // reduced runs of RESULTS.md), configs/quickstart/ALGO-ENV.toml (the README's small runs):
    // every file resolves, and its path names its env
    fn walk(d: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "toml") {
                out.push(p);
            }
        }
    }
    let mut files = Vec::new();
    walk(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs"), &mut files);
    let mut n = 0;
    for p in &files {
        let c = Config::resolve(None, None, Some(p), &[]).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let folder = p.parent().unwrap().file_name().unwrap().to_str().unwrap();
        if folder == "quickstart" {
            let name = p.file_stem().unwrap().to_str().unwrap();
            assert_eq!(name, format!("{}-{}", c.algo, c.env), "{}", p.display());
            assert!(c.steps <= 20_000, "{}: a quick start", p.display());
            continue;
        }
        assert_eq!(folder, c.env, "{}", p.display());
        n += 1;
    }
    assert!(n >= 90, "expected one config per paper experiment, found {n}");
}

#[test]
fn bad_configs_are_clear_errors() {
    let err = |a: &str, e: &str, sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Config::resolve(Some(a), Some(e), None, &sets).unwrap_err().to_string()
    };
    let e = err("sac", "pendulum", &["lerning_rate=1"]);
    assert!(e.contains("lerning_rate") && e.contains("warmup_steps") && e.contains("valid keys"), "{e}");
    let e = err("sax", "pendulum", &[]);
    assert!(e.contains("sax") && e.contains("rsac-share"), "{e}");
    let e = err("sac", "pendulm", &[]);
    assert!(e.contains("pendulm") && e.contains("watermaze"), "{e}");
    let e = err("sac", "pendulum", &["gamma=2"]);
    assert!(e.contains("gamma"), "{e}");
    let e = err("sac", "pendulum", &["cell=\"lstn\""]);
    assert!(e.contains("lstn") || e.contains("cell"), "{e}");
    let e = err("sac", "pendulum", &["device=\"tpu\""]);
    assert!(e.contains("tpu") && e.contains("software"), "{e}");
    let e = err("sac", "pendulum", &["steps"]);
    assert!(e.contains("key=value"), "{e}");
    // defaults are the paper's
    let c = cfg("rsac", "watermaze", &[]);
    assert_eq!(
        (c.steps, c.warmup_steps, c.batch_size, c.buffer_capacity, c.rnn_hidden),
        (500_000, 10_000, 10, 5000, 256)
    );
    let c = cfg("td3", "pendulum", &[]);
    assert_eq!((c.steps, c.warmup_steps, c.batch_size, c.buffer_capacity), (100_000, 1_000, 100, 1_000_000));
    assert_eq!((c.target_noise, c.target_noise_clip, c.policy_delay), (0.2, 0.5, 2));
}

/// Best evaluation mean of a run.
fn best(c: &Config) -> f64 {
    let out = train(&CpuBackend::<f32>::new(), c, None, Progress::Quiet).unwrap();
    out.records.iter().map(|r| r.eval_return_mean).fold(f64::NEG_INFINITY, f64::max)
}

#[test]
fn sac_learns_pendulum() {
    // measured: -150 after 7000 steps (seed 0, 64x64 MLPs); random policy about -1250
    let c = cfg("sac", "pendulum", &["steps=10000", "mlp_hidden=[64,64]", "eval_episodes=5"]);
    let b = best(&c);
    assert!(b >= -300.0, "SAC on pendulum reached only {b}");
}

#[test]
fn td3_learns_pendulum() {
    // measured: -157 after 9000 steps (seed 0, 64x64 MLPs)
    let c = cfg("td3", "pendulum", &["steps=12000", "mlp_hidden=[64,64]", "eval_episodes=5"]);
    let b = best(&c);
    assert!(b >= -300.0, "TD3 on pendulum reached only {b}");
}

#[test]
fn rsac_with_a_small_lstm_beats_random_on_pendulum_p() {
    // Positions only: the summarizer must infer the velocity. A random policy scores about
    // -1250 (envs/tests/controllers.rs), this config's untrained actor -1330, and single
    // 5-episode evaluations of a still-random actor reach -1030. Measured best evaluations of
    // exactly this config (LSTM 1x32, MLPs 64x64, CPU backend, 2026-12-16 code with the update
    // on the device and its Philox noise; results/ci/pendulum-p/rsac, seeds 0-3 batched, and
    // seeds 4-7 with the code of 2026-12-24): by 15k steps -925, -484, -930, -634, -990, -401,
    // -736, -476; by 20k -634, -479, -526, -585, -688, -397, -645, -440. The small networks
    // learn this task slowly and unevenly (seeds 0, 2 and 4 by 15k are still at -925 to -990), so the
    // test runs 20k steps; the bar, -800, is clear of random and of every seed's best.
    let c = cfg(
        "rsac",
        "pendulum-p",
        &["steps=20000", "mlp_hidden=[64,64]", "rnn_hidden=32", "rnn_layers=1", "warmup_steps=1000", "eval_episodes=5"],
    );
    let b = best(&c);
    assert!(b >= -800.0, "RSAC on pendulum-p reached only {b} (random: about -1250)");
}

#[test]
fn rsac_with_a_small_lstm_learns_reacher_pomdp() {
    // The goal shows only in the first observation: the summarizer must remember it. Random
    // actions score about -12, an actor that does nothing about -10, and this config's actor
    // -11.1 over its first three evaluations (mean of 12 seeds). Training-time evaluations (5 episodes)
    // are too noisy to judge one seed by: at 15k steps the mean of the last three was below
    // -9.0 for 3 seeds of 12, and at 30k for 2 (RESULTS.md). So the test trains 30k steps and
    // evaluates the final actor on 50 episodes (`final_eval_episodes`, the same episodes as
    // `eval::eval_checkpoint(dir, 50, 0)`). Measured with exactly this config (LSTM 1x32,
    // MLPs 64x64, CPU backend, code of 2026-12-24, seeds 0-11; results/ci/reacher-pomdp/rsac):
    // -7.31 to -8.71, mean -8.02, standard deviation 0.42 over the seeds. The bar, -9.3, is 3
    // standard deviations below that mean and 1.8 above the untrained actor.
    let dir = std::env::temp_dir().join(format!("rocp-reacher-ci-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let c = cfg(
        "rsac",
        "reacher-pomdp",
        &[
            "steps=30000",
            "mlp_hidden=[64,64]",
            "rnn_hidden=32",
            "rnn_layers=1",
            "warmup_steps=1000",
            "eval_episodes=5",
            "final_eval_episodes=50",
        ],
    );
    let be = CpuBackend::<f32>::new();
    let o = train(&be, &c, Some(&dir), Progress::Quiet).unwrap();
    let r = o.final_eval.expect("the final evaluation");
    let _ = std::fs::remove_dir_all(&dir);
    let mean = r.mean_return();
    assert_eq!(r.returns.len(), 50);
    assert!(
        mean >= -9.3,
        "RSAC on reacher-pomdp: the final actor's mean return over 50 episodes is {mean} (doing nothing: about -10)"
    );
}

#[test]
fn every_agent_and_cell_runs_end_to_end() {
    let dir = std::env::temp_dir().join(format!("rocp-train-{}", std::process::id()));
    for (algo, env, extra) in [
        ("ddpg", "pendulum", ""),
        ("rdpg", "pendulum-p", ""),
        ("rtd3", "cartpole-balance-v", ""),
        ("rsac", "reacher-pomdp", "prev_action=true"),
        ("rsac-share", "watermaze", ""),
        ("rsac", "pendulum-v", "cell=\"gru\""),
        ("rsac", "push-r-bump", "cell=\"vrnn\""),
    ] {
        let mut sets = vec![
            "steps=300",
            "warmup_steps=150",
            "eval_every=150",
            "eval_episodes=1",
            "mlp_hidden=[16,16]",
            "rnn_hidden=8",
            "rnn_layers=1",
            "batch_size=4",
        ];
        if !extra.is_empty() {
            sets.push(extra);
        }
        let c = cfg(algo, env, &sets);
        let out_dir = dir.join(format!("{algo}-{env}"));
        let out = train(&CpuBackend::<f32>::new(), &c, Some(&out_dir), Progress::Quiet)
            .unwrap_or_else(|e| panic!("{algo} on {env}: {e}"));
        assert_eq!(out.records.len(), 2, "{algo} on {env}");
        let last = out.records.last().unwrap();
        assert_eq!(last.step, 300);
        // updates start after the warm-up once an episode is stored (200-step episodes: at step 200)
        assert!((100..=151).contains(&last.updates), "{algo} on {env}: {} updates", last.updates);
        assert!(last.qf1_loss.unwrap().is_finite() && last.eval_return_mean.is_finite());
        let (msgs, complete) = rocp_gpu::metrics::read(&out_dir.join("metrics.mcap")).unwrap();
        assert!(complete, "{algo} on {env}: metrics.mcap finished cleanly");
        assert_eq!(msgs.iter().filter(|m| m.topic == "/eval").count(), 2, "{algo} on {env}: two evaluations");
        let saved = Config::resolve(None, None, Some(&out_dir.join("config.toml")), &[]).unwrap();
        assert_eq!(saved, c, "config.toml reproduces the run's config");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn short_rsac_run_on_the_software_adapter() {
    let gpu = common::test_gpu();
    // acting on the CPU (auto's choice when training on a GPU) and on the adapter itself
    for acting in ["auto", "train"] {
        let c = cfg(
            "rsac",
            "pendulum-p",
            &[
                "steps=260",
                "warmup_steps=200",
                "eval_every=130",
                "eval_episodes=1",
                "mlp_hidden=[16,16]",
                "rnn_hidden=8",
                "rnn_layers=1",
                "batch_size=2",
                &format!("acting_device=\"{acting}\""),
            ],
        );
        let out = train(&gpu, &c, None, Progress::Quiet).unwrap();
        let last = out.records.last().unwrap();
        assert_eq!((last.step, last.updates), (260, 60), "acting {acting}");
        assert!(last.qf1_loss.unwrap().is_finite() && last.alpha.unwrap() > 0.0, "acting {acting}");
    }
}

#[test]
fn divergence_stops_with_a_message() {
    let c =
        cfg("sac", "pendulum", &["steps=3000", "warmup_steps=100", "lr=1e12", "mlp_hidden=[16,16]", "eval_every=500"]);
    let e = match train(&CpuBackend::<f32>::new(), &c, None, Progress::Quiet) {
        Ok(_) => panic!("lr = 1e12 should diverge"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("diverged") && (e.contains("loss") || e.contains("parameters")), "{e}");
}
