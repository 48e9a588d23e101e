//! `rocp-gpu bench update`: one gradient update of every agent at the paper's size (B=10
//! episodes of T=200 steps, LSTM 2x256, MLPs 256x256; MLP agents: 100 transitions), medians.
//! With `--seeds N`, also N seeds batched in one agent against one seed, timed side by side
//! (on wgpu with the dispatches and submissions per update). `--size small` uses the CI
//! learning test's networks (LSTM 1x32, MLPs 64x64). Every row also gives an update's GFLOP
//! (its products' multiply-adds, counted on the CPU backend) and the GFLOP/s that makes; CPU
//! rows as a share of this machine's FMA peak measured at the row's threads (`peak`): how much
//! headroom is left.

use anyhow::Result;

use super::median_time_paired;
use crate::algo::{AgentConfig, Layout, Learners, Rule, ALGOS};
use crate::backend::cpu::count::multiply_adds;
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::GpuBackend;
use crate::backend::Backend;
use crate::nn::HostRng;
use crate::replay::Batch;

/// PyTorch 2.15, 2 threads, recorded on another machine (issue 5's 2-core Xeon, 2.6 GHz, 2 MB
/// L2 per core): ms per update. Shown when torch is not available here, never divided by.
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
    /// Threads of the CPU backend's pool (None: a GPU).
    pub threads: Option<usize>,
    /// PyTorch's ms per update (one seed, same thread count), measured in this run.
    pub torch_ms: Option<f64>,
    /// Seeds batched in the agent.
    pub seeds: usize,
    /// Median ms per update of all seeds together.
    pub ms: f64,
    /// One seed's ms per update, measured in the same run (for the batching ratio).
    pub single_ms: Option<f64>,
    /// wgpu: dispatches, submissions, readbacks and KiB up / down per update.
    pub counts: Option<Counts>,
    /// GFLOP per update (2 x the CPU backend's products' multiply-adds, counted in one cycle
    /// after the timed ones; for a GPU row, of the same update on the CPU backend).
    pub gflop: Option<f64>,
    /// CPU backend: the FMA peak at the row's threads, measured before and after its samples
    /// (`peak::around`: a VM's clock drifts by 10 % from minute to minute).
    pub peak: Option<f64>,
}

/// What one update costs a wgpu device besides arithmetic (per update, averaged over a cycle).
#[derive(Clone, Copy, Debug, Default)]
pub struct Counts {
    pub dispatches: f64,
    pub submits: f64,
    pub reads: f64,
    pub kib_up: f64,
    pub kib_down: f64,
}

/// Network sizes of the benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    /// LSTM 2x256, MLPs 256x256.
    Paper,
    /// The CI learning test's: LSTM 1x32, MLPs 64x64.
    Small,
    /// The fidelity runs' (configs/fidelity): LSTM 1x64, MLPs 128x128.
    Fidelity,
}

impl Size {
    const ALL: [Size; 3] = [Size::Paper, Size::Small, Size::Fidelity];

    /// The `--size` name (also what the PyTorch script is told).
    pub fn name(self) -> &'static str {
        match self {
            Size::Paper => "paper",
            Size::Small => "small",
            Size::Fidelity => "fidelity",
        }
    }

    /// (LSTM layers, LSTM hidden, MLP hidden sizes).
    fn nets(self) -> (usize, usize, Vec<usize>) {
        match self {
            Size::Paper => (2, 256, vec![256, 256]),
            Size::Small => (1, 32, vec![64, 64]),
            Size::Fidelity => (1, 64, vec![128, 128]),
        }
    }

    fn describe(self) -> String {
        let (l, h, m) = self.nets();
        let m: Vec<String> = m.iter().map(|x| x.to_string()).collect();
        format!("LSTM {l}x{h}, MLP {}", m.join("x"))
    }
}

impl std::str::FromStr for Size {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Size> {
        Size::ALL.into_iter().find(|z| z.name() == s).ok_or_else(|| {
            let valid: Vec<&str> = Size::ALL.iter().map(|z| z.name()).collect();
            anyhow::anyhow!("unknown size '{s}'; valid: {}", valid.join(", "))
        })
    }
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
/// The benchmark's agent (`seeds` seeds batched), one random batch per seed, and the updates
/// in one cycle (TD3: `policy_delay`, one with the actor's step).
fn setup<B: Backend>(
    be: &B,
    algo: &str,
    t: usize,
    size: Size,
    seeds: usize,
    layout: Layout,
) -> Result<(Learners<B>, Vec<Batch>, u64)> {
    let mut cfg = AgentConfig::paper(algo)?;
    (cfg.rnn_layers, cfg.rnn_hidden, cfg.mlp_hidden) = size.nets();
    let cycle = if cfg.rule == Rule::Td3 { cfg.policy_delay.max(1) } else { 1 };
    let (od, ad) = (3, 1);
    let (t, b) = if cfg.recurrent() { (t, 10) } else { (1, 100) };
    let agent_seeds: Vec<u64> = (0..seeds as u64).map(|s| s + 1).collect();
    let agent = Learners::new(be, layout, cfg, od, ad, t, b, &agent_seeds);
    let bts: Vec<Batch> = (0..seeds as u64).map(|s| batch(t, b, od, ad, 2 + s)).collect();
    Ok((agent, bts, cycle))
}

/// One cycle of updates (nothing is read back: see [`check_finite`]).
fn cycle_updates<B: Backend>(be: &B, agent: &mut Learners<B>, bts: &[Batch], cycle: u64) {
    let refs: Vec<Option<&Batch>> = bts.iter().map(Some).collect();
    for _ in 0..cycle {
        agent.update_seeds(be, &refs, true);
    }
}

/// A divergence during the timed updates is an error (one read of the statistics).
fn check_finite<B: Backend>(be: &B, agent: &Learners<B>) -> Result<()> {
    for r in agent.take_stats(be) {
        if let crate::algo::agent::SeedUpdate::Diverged(m) = r {
            anyhow::bail!(m);
        }
    }
    Ok(())
}

/// Median ms per update (of all seeds together). Each timed call runs one full cycle of
/// updates, so the median is the average update, not the shorter critic-only one. With
/// `torch`, PyTorch's update of the same agent (at the pool's thread count) is sampled in
/// between ours (`median_time_paired`), and its median comes back too. With `count` (the CPU
/// backend), one more cycle, untimed, counts the GFLOP of an update.
#[allow(clippy::too_many_arguments)]
fn time_update<B: Backend>(
    be: &B,
    sync: &dyn Fn(),
    algo: &str,
    t: usize,
    size: Size,
    seeds: usize,
    layout: Layout,
    samples: usize,
    mut torch: Option<&mut super::torch::Torch>,
    count: bool,
) -> Result<(f64, Option<f64>, Option<f64>)> {
    let (mut agent, bts, cycle) = setup(be, algo, t, size, seeds, layout)?;
    if let Some(tc) = torch.as_deref_mut() {
        tc.prepare_update(algo, t, size.name(), rayon::current_num_threads())?;
    }
    let (s, theirs) = median_time_paired(
        || cycle_updates(be, &mut agent, &bts, cycle),
        sync,
        samples,
        1.0,
        torch.map(|tc| || tc.sample()),
    )?;
    let gflop = count.then(|| {
        let ((), macs) = multiply_adds(|| {
            cycle_updates(be, &mut agent, &bts, cycle);
            be.flush();
        });
        2.0 * macs as f64 / 1e9 / cycle as f64
    });
    check_finite(be, &agent)?;
    Ok((s * 1e3 / cycle as f64, theirs.map(|s| s * 1e3), gflop))
}

/// GFLOP per update of `algo` (2 x the multiply-adds the CPU backend's products make in one
/// cycle of updates, counted): the same arithmetic on every backend, so a GPU row's GFLOP/s
/// divides this.
fn count_gflop(algo: &str, t: usize, size: Size, seeds: usize) -> Result<f64> {
    let be = CpuBackend::<f32>::new();
    let (mut agent, bts, cycle) = setup(&be, algo, t, size, seeds, Layout::Batched)?;
    let ((), macs) = multiply_adds(|| cycle_updates(&be, &mut agent, &bts, cycle));
    Ok(2.0 * macs as f64 / 1e9 / cycle as f64)
}

/// What an update costs on wgpu besides arithmetic (one cycle after a warm-up cycle).
pub fn count_update(g: &GpuBackend, algo: &str, t: usize, size: Size, seeds: usize) -> Result<Counts> {
    let (mut agent, bts, cycle) = setup(g, algo, t, size, seeds, Layout::Batched)?;
    cycle_updates(g, &mut agent, &bts, cycle);
    g.sync();
    let (d0, s0, x0) = (g.dispatch_count(), g.submit_count(), g.transfers());
    cycle_updates(g, &mut agent, &bts, cycle);
    g.sync();
    let (d1, s1, x1) = (g.dispatch_count(), g.submit_count(), g.transfers());
    check_finite(g, &agent)?;
    let n = cycle as f64;
    Ok(Counts {
        dispatches: (d1 - d0) as f64 / n,
        submits: (s1 - s0) as f64 / n,
        reads: (x1.reads - x0.reads) as f64 / n,
        kib_up: (x1.bytes_up - x0.bytes_up) as f64 / 1024.0 / n,
        kib_down: (x1.bytes_down - x0.bytes_down) as f64 / 1024.0 / n,
    })
}

pub struct Report {
    pub rows: Vec<Row>,
    /// `Torch::describe` when PyTorch was timed alongside.
    pub torch: Option<String>,
    pub machine: String,
    /// Load averages (1 min) before and after.
    pub load: (f64, f64),
}

/// `algos` (default: all) at T=200 (and RSAC at T=50) on the CPU backend at each of `threads`
/// and, when `wgpu_kinds` allows, on wgpu adapters (`software` includes lavapipe, which is very
/// slow at this size). With `torch`, PyTorch's update of each one-seed CPU row's agent, at the
/// same thread count, sampled in between the row's samples.
#[allow(clippy::too_many_arguments)]
pub fn run(
    samples: usize,
    algos: &[String],
    lengths: &[usize],
    software: bool,
    cpu: bool,
    size: Size,
    seeds: usize,
    threads: &[usize],
    mut torch: Option<super::torch::Torch>,
) -> Result<Report> {
    let load0 = super::load_average();
    let list: Vec<String> =
        if algos.is_empty() { ALGOS.iter().map(|s| s.to_string()).collect() } else { algos.to_vec() };
    let mut cases: Vec<(String, usize)> = Vec::new();
    if lengths.is_empty() {
        cases.extend(list.iter().map(|a| (a.clone(), 200)));
        if list.iter().any(|a| a == "rsac") {
            cases.push(("rsac".into(), 50));
        }
    } else {
        // MLP agents train on transitions: one row each, whatever T
        for a in &list {
            let recurrent = AgentConfig::paper(a)?.recurrent();
            cases.extend(if recurrent { lengths.to_vec() } else { vec![200] }.into_iter().map(|t| (a.clone(), t)));
        }
    }
    let gpus: Vec<GpuBackend> = device::adapters()
        .iter()
        .filter(|a| a.get_info().backend != wgpu::Backend::Gl && (software || device::is_hardware(&a.get_info())))
        .filter_map(|a| GpuBackend::new(a).map_err(|e| eprintln!("skipping adapter: {e}")).ok())
        .collect();
    let mut rows = Vec::new();
    let cpu_be = CpuBackend::<f32>::new();
    let seeds = seeds.max(1);
    for (algo, t) in cases {
        if cpu {
            for &th in threads {
                let (timed, peak) = super::peak::around(th, || {
                    super::torch::with_threads(th, || {
                        time_update(&cpu_be, &|| {}, &algo, t, size, 1, Layout::Batched, samples, torch.as_mut(), true)
                    })
                });
                let (single, torch_ms, gflop) = timed??;
                rows.push(Row {
                    algo: algo.clone(),
                    t,
                    backend: format!("cpu ({})", <f32 as crate::backend::Scalar>::NAME),
                    threads: Some(th),
                    torch_ms,
                    seeds: 1,
                    ms: single,
                    single_ms: None,
                    counts: None,
                    gflop,
                    peak,
                });
                // both seed layouts (`train` picks per-seed on the CPU)
                for layout in if seeds > 1 { vec![Layout::Batched, Layout::PerSeed] } else { vec![] } {
                    let (timed, peak) = super::peak::around(th, || {
                        super::torch::with_threads(th, || {
                            time_update(&cpu_be, &|| {}, &algo, t, size, seeds, layout, samples, None, true)
                        })
                    });
                    let (ms, _, gflop) = timed??;
                    let how = if layout == Layout::Batched { "batched" } else { "per seed" };
                    rows.push(Row {
                        algo: algo.clone(),
                        t,
                        backend: format!("cpu ({}), {how}", <f32 as crate::backend::Scalar>::NAME),
                        threads: Some(th),
                        torch_ms: None,
                        seeds,
                        ms,
                        single_ms: Some(single),
                        counts: None,
                        gflop,
                        peak,
                    });
                }
            }
        }
        for g in &gpus {
            let name = format!("{} ({:?})", g.adapter_info().name, g.adapter_info().backend);
            let mut single = None;
            for n in if seeds > 1 { vec![1, seeds] } else { vec![1] } {
                let ms = time_update(g, &|| g.sync(), &algo, t, size, n, Layout::Batched, samples, None, false)?.0;
                let counts = count_update(g, &algo, t, size, n)?;
                let gflop = count_gflop(&algo, t, size, n)?;
                rows.push(Row {
                    algo: algo.clone(),
                    t,
                    backend: name.clone(),
                    threads: None,
                    torch_ms: None,
                    seeds: n,
                    ms,
                    single_ms: single,
                    counts: Some(counts),
                    gflop: Some(gflop),
                    peak: None,
                });
                single = Some(ms);
            }
        }
    }
    Ok(Report {
        rows,
        torch: torch.as_ref().map(|t| t.describe()),
        machine: super::torch::machine(),
        load: (load0, super::load_average()),
    })
}

pub fn table(rep: &Report, size: Size) -> String {
    let rows = &rep.rows;
    let nets = size.describe();
    let mut s = format!(
        "B=10 episodes x T steps (MLP agents: 100 transitions), {nets}; medians. Machine: {}; load average {:.1} before, {:.1} after\n",
        rep.machine, rep.load.0, rep.load.1
    );
    let measured = rep.torch.is_some();
    let tcol = if measured { "PyTorch ms" } else { "PyTorch ms, recorded elsewhere" };
    let head = [
        "algo",
        "T",
        "backend",
        "threads",
        "seeds",
        "ms/update",
        "ms/seed",
        "GFLOP",
        "GFLOP/s (peak)",
        "vs seeds one by one",
        "dispatches",
        "submits",
        "readbacks",
        "KiB up / down",
        tcol,
        "rocp / torch",
    ];
    let mut cells: Vec<Vec<String>> = Vec::new();
    for r in rows {
        let t = if r.algo.starts_with('r') { r.t.to_string() } else { "1".into() };
        let opt = |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$}")).unwrap_or("-".into());
        let (pt, ratio) = match r.torch_ms {
            Some(p) => (format!("{p:.1}"), format!("{:.2}", r.ms / p)),
            None if !measured && size == Size::Paper && r.seeds == 1 && r.threads == Some(2) => {
                (pytorch_ms(&r.algo, r.t).map(|p| format!("{p:.0} (rec.)")).unwrap_or("-".into()), "-".into())
            }
            None => ("-".into(), "-".into()),
        };
        // achieved GFLOP/s, and as a share of the measured FMA peak at the row's threads
        let rate = r.gflop.map(|g| {
            let per_s = g / (r.ms / 1e3);
            match r.peak {
                Some(peak) => format!("{per_s:.1} ({:.0} %)", 100.0 * per_s / peak),
                None => format!("{per_s:.1}"),
            }
        });
        cells.push(vec![
            r.algo.clone(),
            t,
            r.backend.clone(),
            r.threads.map(|t| t.to_string()).unwrap_or("-".into()),
            r.seeds.to_string(),
            format!("{:.1}", r.ms),
            format!("{:.1}", r.ms / r.seeds as f64),
            r.gflop.map(|g| if g < 1.0 { format!("{g:.3}") } else { format!("{g:.1}") }).unwrap_or("-".into()),
            rate.unwrap_or("-".into()),
            r.single_ms.map(|one| format!("{:.2}x", r.ms / (one * r.seeds as f64))).unwrap_or("-".into()),
            opt(r.counts.map(|c| c.dispatches), 0),
            opt(r.counts.map(|c| c.submits), 1),
            opt(r.counts.map(|c| c.reads), 1),
            r.counts.map(|c| format!("{:.1} / {:.1}", c.kib_up, c.kib_down)).unwrap_or("-".into()),
            pt,
            ratio,
        ]);
    }
    // the algorithm and backend names left-aligned, the rest right; columns with nothing in
    // any row (wgpu's counts on a CPU-only run, one seed's batching ratio) left out
    s += &super::markdown_table(&head, &cells, &[0, 2]);
    let shown = |name: &str| {
        let k = head.iter().position(|h| *h == name).unwrap();
        cells.iter().any(|c| c[k] != "-")
    };
    if shown("vs seeds one by one") {
        s += "\"vs seeds one by one\": batched time / (seeds x one seed's time), both measured here.\n";
    }

    let peaks: Vec<f64> = rows.iter().filter_map(|r| r.peak.map(|p| p / r.threads.unwrap_or(1) as f64)).collect();
    if rows.iter().any(|r| r.gflop.is_some()) {
        s += "GFLOP: 2 x the multiply-adds of an update's products, counted on the CPU backend (the same arithmetic on every backend)";
        match (peaks.iter().copied().reduce(f64::min), peaks.iter().copied().reduce(f64::max)) {
            (Some(lo), Some(hi)) => {
                let range = if hi - lo < 0.5 { format!("{hi:.0}") } else { format!("{lo:.0}-{hi:.0}") };
                s += &format!(
                    ";\npeak: FMA loops on a CPU row's threads at once, the higher of two measurements, before and after its samples\n({range} GFLOP/s per thread).\n"
                )
            }
            _ => s += ".\n",
        }
    }
    match &rep.torch {
        Some(d) => s += &format!("{d}, its samples interleaved with rocp-gpu's (ABBA); rocp / torch below 1: rocp-gpu is faster.\n"),
        None => s += "PyTorch not available here (--torch PYTHON): its figures (2 threads) were recorded on another machine\n(2-core Xeon 2.6 GHz, 2 MB L2 per core, issue 5), not measured here, so no ratio is computed.\n",
    }
    s
}
