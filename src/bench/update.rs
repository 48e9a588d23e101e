//! `rocp-gpu bench update`: one gradient update of every agent at the paper's size (B=10
//! episodes of T=200 steps, LSTM 2x256, MLPs 256x256; MLP agents: 100 transitions), medians.

use anyhow::Result;

use super::median_time;
use crate::algo::{Agent, AgentConfig, Rule, ALGOS};
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::GpuBackend;
use crate::backend::Backend;
use crate::nn::HostRng;
use crate::replay::Batch;

/// PyTorch 2.15, 2 threads, a machine like CI's (issue 5): ms per update.
pub fn pytorch_ms(algo: &str, t: usize) -> Option<f64> {
    match (algo, t) {
        ("rsac", 200) => Some(372.0),
        ("rtd3", 200) => Some(361.0),
        ("rdpg", 200) => Some(263.0),
        ("rsac-share", 200) => Some(216.0),
        ("rsac", 50) => Some(128.0),
        ("sac", _) => Some(9.0),
        _ => None,
    }
}

pub struct Row {
    pub algo: String,
    pub t: usize,
    pub backend: String,
    pub ms: f64,
}

/// A full batch of random episodes (every episode `t` steps long), obs 3, act 1 (pendulum-p-like).
fn batch(t: usize, b: usize, od: usize, ad: usize, seed: u64) -> Batch {
    let mut r = HostRng::new(seed);
    let mut v = |n: usize| (0..n).map(|_| r.symmetric(1.0) as f32).collect::<Vec<f32>>();
    Batch {
        t,
        b,
        obs: v((t + 1) * b * od),
        act: v(t * b * ad),
        rew: v(t * b),
        done: vec![0.0; t * b],
        mask: vec![1.0; t * b],
    }
}

/// Median ms per update. Each timed call runs one full cycle of updates (TD3: `policy_delay`
/// of them, one with the actor's step), so the median is the average update, not the shorter
/// critic-only one.
fn time_update<B: Backend>(be: &B, sync: &dyn Fn(), algo: &str, t: usize, samples: usize) -> Result<f64> {
    let cfg = AgentConfig::paper(algo)?;
    let cycle = if cfg.rule == Rule::Td3 { cfg.policy_delay.max(1) } else { 1 };
    let (od, ad) = (3, 1);
    let (t, b) = if cfg.recurrent() { (t, 10) } else { (1, 100) };
    let mut agent = Agent::new(be, cfg, od, ad, t, b, 1);
    let bt = batch(t, b, od, ad, 2);
    let mut err = None;
    let ms = median_time(
        || {
            for _ in 0..cycle {
                if let Err(e) = agent.update(be, &bt) {
                    err = Some(e);
                }
            }
        },
        sync,
        samples,
        1.0,
    );
    match err {
        Some(e) => Err(e),
        None => Ok(ms * 1e3 / cycle as f64),
    }
}

/// `algos` (default: all) at T=200 (and RSAC at T=50) on the CPU backend and, when
/// `wgpu_kinds` allows, on wgpu adapters (`software` includes lavapipe, which is very slow at
/// this size).
pub fn run(samples: usize, algos: &[String], software: bool, cpu: bool) -> Result<Vec<Row>> {
    let list: Vec<String> =
        if algos.is_empty() { ALGOS.iter().map(|s| s.to_string()).collect() } else { algos.to_vec() };
    let mut cases: Vec<(String, usize)> = list.iter().map(|a| (a.clone(), 200)).collect();
    if list.iter().any(|a| a == "rsac") {
        cases.push(("rsac".into(), 50));
    }
    let gpus: Vec<GpuBackend> = device::adapters()
        .iter()
        .filter(|a| a.get_info().backend != wgpu::Backend::Gl && (software || device::is_hardware(&a.get_info())))
        .filter_map(|a| GpuBackend::new(a).map_err(|e| eprintln!("skipping adapter: {e}")).ok())
        .collect();
    let mut rows = Vec::new();
    let cpu_be = CpuBackend::<f32>::new();
    for (algo, t) in cases {
        if cpu {
            rows.push(Row {
                algo: algo.clone(),
                t,
                backend: cpu_be.describe(),
                ms: time_update(&cpu_be, &|| {}, &algo, t, samples)?,
            });
        }
        for g in &gpus {
            let ms = time_update(g, &|| g.sync(), &algo, t, samples)?;
            rows.push(Row {
                algo: algo.clone(),
                t,
                backend: format!("{} ({:?})", g.adapter_info().name, g.adapter_info().backend),
                ms,
            });
        }
    }
    Ok(rows)
}

pub fn table(rows: &[Row]) -> String {
    let mut s =
        String::from("B=10 episodes x T steps (MLP agents: 100 transitions), LSTM 2x256, MLP 256x256; medians\n");
    s += &format!(
        "| {:<10} | {:>4} | {:<50} | {:>10} | {:>12} | {:>9} |\n",
        "algo", "T", "backend", "ms/update", "PyTorch ms", "vs PyTorch"
    );
    s += &format!(
        "|{}|{}|{}|{}|{}|{}|\n",
        "-".repeat(12),
        "-".repeat(6),
        "-".repeat(52),
        "-".repeat(12),
        "-".repeat(14),
        "-".repeat(11)
    );
    for r in rows {
        let t = if r.algo.starts_with('r') { r.t.to_string() } else { "1".into() };
        let pt = pytorch_ms(&r.algo, r.t);
        s += &format!(
            "| {:<10} | {:>4} | {:<50} | {:>10.1} | {:>12} | {:>9} |\n",
            r.algo,
            t,
            r.backend,
            r.ms,
            pt.map(|p| format!("{p:.0}")).unwrap_or("-".into()),
            pt.map(|p| format!("{:.2}x", p / r.ms)).unwrap_or("-".into())
        );
    }
    s
}
