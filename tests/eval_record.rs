//! `rocp-gpu eval --record`: a run's checkpoint is evaluated and every step recorded; the
//! recording reads back with the returns, the done flags and the summarizer states. `eval
//! --save` keeps the same episodes in the run's `final-eval.json`.

use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::train::eval::{eval_checkpoint, SavedEval, SAVED_EVAL_FILE};
use rocp_gpu::train::{train, Config, Progress};

#[test]
fn eval_record_round_trip() {
    let dir = std::env::temp_dir().join(format!("rocp-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sets: Vec<String> = [
        "steps=400",
        "warmup_steps=200",
        "eval_every=200",
        "eval_episodes=1",
        "mlp_hidden=[16,16]",
        "rnn_hidden=6",
        "rnn_layers=2",
        "batch_size=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let cfg = Config::resolve(Some("rsac"), Some("watermaze"), None, &sets).unwrap();
    let be = CpuBackend::<f32>::new();
    train(&be, &cfg, Some(&dir), Progress::Quiet).unwrap();
    let rec = dir.join("eval.mcap");
    let r = eval_checkpoint(&be, &dir, 3, 7, Some(&rec)).unwrap();
    assert_eq!(r.returns.len(), 3);
    // the same seed gives the same episodes
    let again = eval_checkpoint(&be, &dir, 3, 7, None).unwrap();
    assert_eq!(r.returns, again.returns);
    assert!(r.cases.iter().all(|c| c.is_none()) && r.success_by_case().is_empty(), "watermaze has no cases");

    let bytes = std::fs::read(&rec).unwrap();
    let msgs: Vec<serde_json::Value> =
        mcap::MessageStream::new(&bytes).unwrap().map(|m| serde_json::from_slice(&m.unwrap().data).unwrap()).collect();
    assert_eq!(msgs.len(), r.lengths.iter().sum::<usize>());
    for ep in 0..3 {
        let steps: Vec<&serde_json::Value> = msgs.iter().filter(|m| m["episode"] == ep).collect();
        assert_eq!(steps.len(), r.lengths[ep]);
        let ret: f64 = steps.iter().map(|m| m["reward"].as_f64().unwrap()).sum();
        assert!((ret - r.returns[ep]).abs() < 1e-9);
        assert!(steps.last().unwrap()["truncated"].as_bool().unwrap(), "watermaze ends by the time limit");
        for (t, m) in steps.iter().enumerate() {
            assert_eq!(m["t"], t);
            assert_eq!(m["obs"].as_array().unwrap().len(), 3);
            assert_eq!(m["action"].as_array().unwrap().len(), 2);
            let h = m["h"].as_array().unwrap();
            assert_eq!(h.len(), 2, "one hidden state per layer");
            assert!(h.iter().all(|l| l.as_array().unwrap().len() == 6));
            assert_eq!(m["c"][0].as_array().unwrap().len(), 6, "LSTM cell state");
        }
        // the last step also holds the state after it, so pictures can be drawn whole
        let last = steps.last().unwrap();
        assert_eq!(last["next_state"].as_array().unwrap().len(), 8, "watermaze's full state");
        assert_eq!(last["next_obs"].as_array().unwrap().len(), 3);
        assert!(steps[..steps.len() - 1].iter().all(|m| m.get("next_state").is_none()));
        // states change along the episode (the memory is live)
        assert_ne!(steps[0]["h"], steps[5]["h"]);
    }
    // the actor in torch.nn layout: nn.LSTM(3, 6, 2) state_dict names and shapes, and
    // nn.Sequential(Linear(6,16), ReLU, Linear(16,16), ReLU, Linear(16, 2·|A|))
    let (ckpt, _) = rocp_gpu::train::checkpoint::latest_valid(&dir).unwrap();
    let shapes = |f: &str| -> std::collections::BTreeMap<String, Vec<usize>> {
        let b = std::fs::read(ckpt.join(f)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&b).unwrap();
        st.tensors().into_iter().map(|(n, t)| (n, t.shape().to_vec())).collect()
    };
    let s = shapes("actor_summarizer.safetensors");
    assert_eq!(s["weight_ih_l0"], [24, 3]);
    assert_eq!(s["weight_hh_l0"], [24, 6]);
    assert_eq!(s["bias_ih_l1"], [24]);
    assert_eq!(s.len(), 8);
    let h = shapes("actor.safetensors");
    assert_eq!(h["0.weight"], [16, 6]);
    assert_eq!(h["2.weight"], [16, 16]);
    assert_eq!(h["4.weight"], [4, 16]);
    assert_eq!(h["4.bias"], [4]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_reports_push_r_bump_cases_and_successes() {
    let dir = std::env::temp_dir().join(format!("rocp-eval-prb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sets: Vec<String> = [
        "steps=300",
        "warmup_steps=100",
        "eval_every=300",
        "eval_episodes=1",
        "mlp_hidden=[8,8]",
        "rnn_hidden=4",
        "rnn_layers=1",
        "batch_size=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let cfg = Config::resolve(Some("rtd3"), Some("push-r-bump"), None, &sets).unwrap();
    let be = CpuBackend::<f32>::new();
    train(&be, &cfg, Some(&dir), Progress::Quiet).unwrap();
    let rec = dir.join("eval.mcap");
    let r = eval_checkpoint(&be, &dir, 12, 0, Some(&rec)).unwrap();
    // each episode's case and success are the recording's
    let bytes = std::fs::read(&rec).unwrap();
    let msgs: Vec<serde_json::Value> =
        mcap::MessageStream::new(&bytes).unwrap().map(|m| serde_json::from_slice(&m.unwrap().data).unwrap()).collect();
    for ep in 0..12 {
        let steps: Vec<&serde_json::Value> = msgs.iter().filter(|m| m["episode"] == ep).collect();
        let case = steps[0]["state"][6].as_f64().unwrap() as i64;
        assert!((1..=3).contains(&case));
        assert_eq!(r.cases[ep], Some(case), "episode {ep}");
        let ok = steps.iter().any(|m| m["success"].as_bool().unwrap());
        assert_eq!(r.success[ep], Some(ok), "episode {ep}");
    }
    let by_case = r.success_by_case();
    assert!(by_case.windows(2).all(|w| w[0].0 < w[1].0), "{by_case:?}");
    assert_eq!(by_case.iter().map(|c| c.2).sum::<usize>(), 12);
    assert_eq!(Some(by_case.iter().map(|c| c.1).sum::<usize>()), r.successes);

    // `eval --save` keeps the same episodes (same seed) in the run's final-eval.json
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rocp-gpu"))
        .args(["eval", "--device", "cpu", "--episodes", "12", "--save", "--checkpoint"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let path = dir.join(SAVED_EVAL_FILE);
    assert!(String::from_utf8_lossy(&out.stdout).contains(&format!("saved to {}", path.display())));
    let saved = SavedEval::read(&path).unwrap();
    assert_eq!((saved.env.as_str(), saved.algo.as_str(), saved.run_seed), ("push-r-bump", "rtd3", 0));
    assert_eq!((saved.checkpoint_step, saved.eval_seed), (300, 0));
    assert_eq!((&saved.returns, &saved.lengths), (&r.returns, &r.lengths));
    assert_eq!((&saved.success, &saved.cases), (&r.success, &r.cases));
    assert_eq!((saved.successes(), saved.success_by_case()), (r.successes, by_case));
    assert_eq!(saved, r.to_saved(&be, &dir, 0).unwrap());
    // a file cut short or with lists of different lengths is an error naming it
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, &text[..text.len() / 2]).unwrap();
    let e = SavedEval::read(&path).unwrap_err().to_string();
    assert!(e.contains(&path.display().to_string()) && e.contains("not an `eval --save` file"), "{e}");
    let mut short = saved.clone();
    short.lengths.pop();
    short.save(&dir).unwrap();
    let e = SavedEval::read(&path).unwrap_err().to_string();
    assert!(e.contains("12 returns, 11 lengths"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn train_saves_the_final_actors_evaluation() {
    let root = std::env::temp_dir().join(format!("rocp-final-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let sets = |n: usize| -> Vec<String> {
        ["steps=300", "warmup_steps=100", "eval_every=100", "eval_episodes=1", "mlp_hidden=[8,8]"]
            .iter()
            .map(|s| s.to_string())
            .chain([format!("final_eval_episodes={n}")])
            .collect()
    };
    let be = CpuBackend::<f32>::new();
    // two seeds batched: each seed's folder gets the evaluation `eval --save` would write
    let cfg = Config::resolve(Some("sac"), Some("pendulum"), None, &sets(7)).unwrap();
    let dirs: Vec<std::path::PathBuf> = (0..2).map(|s| root.join(format!("seed-{s}"))).collect();
    let out = rocp_gpu::train::train_seeds(&be, &cfg, &[0, 1], Some(dirs.clone()), Progress::Quiet).unwrap();
    for (o, d) in out.iter().zip(&dirs) {
        let saved = SavedEval::read(&d.join(SAVED_EVAL_FILE)).unwrap();
        assert_eq!(o.final_eval.as_ref(), Some(&saved));
        assert_eq!((saved.run_seed, saved.checkpoint_step, saved.returns.len()), (o.seed, 300, 7));
        assert_eq!(saved, eval_checkpoint(&be, d, 7, 0, None).unwrap().to_saved(&be, d, 0).unwrap());
        assert!(saved.returns.iter().all(|r| r.is_finite() && *r < 0.0) && saved.successes().is_none());
    }
    assert_ne!(out[0].final_eval.as_ref().unwrap().returns, out[1].final_eval.as_ref().unwrap().returns);
    // none with final_eval_episodes = 0
    let cfg = Config::resolve(Some("sac"), Some("pendulum"), None, &sets(0)).unwrap();
    let d = root.join("none");
    let o = train(&be, &cfg, Some(&d), Progress::Quiet).unwrap();
    assert!(o.final_eval.is_none() && !d.join(SAVED_EVAL_FILE).exists());
    let _ = std::fs::remove_dir_all(&root);
}
