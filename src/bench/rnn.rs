//! `rocp-gpu bench rnn`: one summarizer unroll at the paper's size (B=10 episodes, T=201
//! observations, 2 layers x 256), forward only and forward + BPTT, M = 1, 2 (twin critics) and 5 modules,
//! with the GFLOP/s of both (CPU rows: as shares of the machine's FMA peak).

use anyhow::Result;

use super::median_time_paired;
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::GpuBackend;
use crate::backend::{Backend, Cell, Scalar};
use crate::nn::{HostRng, ParamsBuilder, Rnn};

pub struct Row {
    pub backend: String,
    pub cell: Cell,
    pub modules: usize,
    /// Threads of the CPU backend's pool (None: a GPU).
    pub threads: Option<usize>,
    pub forward_ms: f64,
    pub train_ms: f64,
    /// GPU dispatches per forward unroll (None on the CPU).
    pub dispatches: Option<u64>,
    /// PyTorch's forward and forward + backward ms at the same thread count, measured in this
    /// run (LSTM M=1 rows).
    pub torch_ms: Option<(f64, f64)>,
    /// GFLOP of the forward and of the forward + BPTT (2 x their multiply-adds, counted on the
    /// CPU backend: the same arithmetic on every backend).
    pub gflop: (f64, f64),
    /// CPU rows: the FMA peak at the row's threads, measured before and after its samples
    /// (`peak::around`).
    pub peak: Option<f64>,
}

pub const B: usize = 10;
pub const T: usize = 201;
pub const H: usize = 256;
pub const IN: usize = 3;

/// (forward s, forward + BPTT s, dispatches per forward) of one unroll; with `torch`, PyTorch's
/// LSTM sampled in between ours (`median_time_paired`) and its two medians.
#[allow(clippy::type_complexity)]
fn time_rnn<B2: Backend>(
    be: &B2,
    sync: &dyn Fn(),
    count: &dyn Fn() -> u64,
    cell: Cell,
    modules: usize,
    samples: usize,
    mut torch: Option<&mut super::torch::Torch>,
) -> Result<(f64, f64, u64, Option<(f64, f64)>)> {
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, IN, H, modules, &mut HostRng::new(1));
    let ps = pb.build(be);
    let xs: Vec<B2::Elem> = (0..T * B * IN).map(|i| B2::Elem::from_f64(((i as f64 * 0.37).sin()) * 0.5)).collect();
    let x = be.from_host(&xs, &[1, T, B, IN]);
    let w = rnn.work(be, T, B);
    let g = be.zeros(&[modules, T, B, H]);
    be.fill(&g, 0.01);
    let mask = be.zeros(&[T, B]);
    be.fill(&mask, 1.0);
    let c0 = count();
    let _ = rnn.forward(be, &ps, &x, T, B, &w, false, None);
    let dispatches = count() - c0;
    let threads = rayon::current_num_threads();
    if let Some(tc) = torch.as_deref_mut() {
        tc.prepare_rnn(false, threads)?;
    }
    let (fwd, torch_fwd) = median_time_paired(
        || {
            let _ = rnn.forward(be, &ps, &x, T, B, &w, false, None);
        },
        sync,
        samples,
        0.5,
        torch.as_deref_mut().map(|tc| || tc.sample()),
    )?;
    if let Some(tc) = torch.as_deref_mut() {
        tc.prepare_rnn(true, threads)?;
    }
    let (train, torch_train) = median_time_paired(
        || {
            let _ = rnn.forward(be, &ps, &x, T, B, &w, true, None);
            rnn.backward(be, &ps, &x, T, B, &w, Some(&mask), &g, None);
        },
        sync,
        samples,
        0.5,
        torch.map(|tc| || tc.sample()),
    )?;
    Ok((fwd, train, dispatches, torch_fwd.zip(torch_train).map(|(f, t)| (f * 1e3, t * 1e3))))
}

/// (forward, forward + BPTT) GFLOP of one unroll: 2 x the multiply-adds the CPU backend makes.
fn count_gflop(cell: Cell, modules: usize) -> (f64, f64) {
    use crate::backend::cpu::count::multiply_adds;
    let be = CpuBackend::<f32>::new();
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, IN, H, modules, &mut HostRng::new(1));
    let ps = pb.build(&be);
    let x = be.zeros(&[1, T, B, IN]);
    let w = rnn.work(&be, T, B);
    let g = be.zeros(&[modules, T, B, H]);
    let (_, fwd) = multiply_adds(|| rnn.forward(&be, &ps, &x, T, B, &w, false, None));
    let ((), train) = multiply_adds(|| {
        let _ = rnn.forward(&be, &ps, &x, T, B, &w, true, None);
        rnn.backward(&be, &ps, &x, T, B, &w, None, &g, None);
    });
    (2.0 * fwd as f64 / 1e9, 2.0 * train as f64 / 1e9)
}

pub struct Report {
    pub rows: Vec<Row>,
    /// `Torch::describe` when PyTorch was timed alongside.
    pub torch: Option<String>,
    pub machine: String,
    /// Load averages (1 min) before and after.
    pub load: (f64, f64),
}

/// Every cell at M = 1, 2, 5 on the CPU backend at each of `threads` and on every adapter; with
/// `torch`, PyTorch's LSTM at each thread count, sampled in between the samples of the CPU
/// backend's LSTM M=1 row.
pub fn run(
    samples: usize,
    cells: &[Cell],
    cpu_only: bool,
    modules_list: &[usize],
    threads: &[usize],
    mut torch: Option<super::torch::Torch>,
) -> Result<Report> {
    let load0 = super::load_average();
    let mut rows = Vec::new();
    let cpu = CpuBackend::<f32>::new();
    let adapters = if cpu_only { Vec::new() } else { device::adapters() };
    let gpus: Vec<GpuBackend> = adapters
        .iter()
        .filter(|a| a.get_info().backend != wgpu::Backend::Gl)
        .filter_map(|a| GpuBackend::new(a).map_err(|e| eprintln!("skipping adapter: {e}")).ok())
        .collect();
    for &cell in cells {
        for &modules in modules_list {
            let gflop = count_gflop(cell, modules);
            for &th in threads {
                // PyTorch's LSTM beside the one-module LSTM rows
                let tc = if cell == Cell::Lstm && modules == 1 { torch.as_mut() } else { None };
                let (timed, peak) = super::peak::around(th, || {
                    super::torch::with_threads(th, || time_rnn(&cpu, &|| {}, &|| 0, cell, modules, samples, tc))
                });
                let (f, t, _, torch_ms) = timed??;
                rows.push(Row {
                    backend: format!("cpu ({})", <f32 as Scalar>::NAME),
                    cell,
                    modules,
                    threads: Some(th),
                    forward_ms: f * 1e3,
                    train_ms: t * 1e3,
                    dispatches: None,
                    torch_ms,
                    gflop,
                    peak,
                });
            }
            for g in &gpus {
                let (f, t, d, _) = time_rnn(g, &|| g.sync(), &|| g.dispatch_count(), cell, modules, samples, None)?;
                rows.push(Row {
                    backend: format!("{} ({:?})", g.adapter_info().name, g.adapter_info().backend),
                    cell,
                    modules,
                    threads: None,
                    forward_ms: f * 1e3,
                    train_ms: t * 1e3,
                    dispatches: Some(d),
                    torch_ms: None,
                    gflop,
                    peak: None,
                });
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

/// PyTorch 2.15 figures recorded on another machine (the 2-core Xeon of issue 5: 2.6 GHz,
/// 2 MB L2 per core; oneDNN's fused LSTM), one 2-layer LSTM unroll of B=10, T=201: forward
/// without grad, forward + backward, at 1 and 2 threads. Shown when torch is not available
/// here, never divided by.
pub fn pytorch_recorded_ms(threads: usize) -> Option<(f64, f64)> {
    match threads {
        1 => Some((34.0, 137.0)),
        2 => Some((19.7, 91.0)),
        _ => None,
    }
}

pub fn table(rep: &Report) -> String {
    let rows = &rep.rows;
    let mut s = format!(
        "B={B}, T={T}, 2 layers x {H}, input {IN}; medians. Machine: {}; load average {:.1} before, {:.1} after\n",
        rep.machine, rep.load.0, rep.load.1
    );
    match &rep.torch {
        Some(d) => s += &format!("{d}, its samples interleaved with rocp-gpu's (ABBA); ratio = rocp-gpu ms / PyTorch ms (below 1: rocp-gpu is faster)\n"),
        None => s += "PyTorch not available here (--torch PYTHON): its column shows figures recorded on another machine\n(2-core Xeon 2.6 GHz, 2 MB L2 per core, issue 5), not measured here, so no ratio is computed\n",
    }
    let tcol = if rep.torch.is_some() { "PyTorch ms (f/t)" } else { "PyTorch ms, recorded elsewhere (f/t)" };
    let head = [
        "backend",
        "cell",
        "M",
        "threads",
        "forward ms",
        "fwd+BPTT ms",
        "GFLOP (f/t)",
        "GFLOP/s (f/t, peak)",
        tcol,
        "ratio (f/t)",
        "dispatches",
    ];
    let mut cells = Vec::new();
    for r in rows {
        let lstm1 = r.cell == Cell::Lstm && r.modules == 1 && r.threads.is_some();
        let (pt, ratio) = match (r.torch_ms, lstm1) {
            (Some((f, t)), _) => {
                (format!("{f:.2} / {t:.2}"), format!("{:.2} / {:.2}", r.forward_ms / f, r.train_ms / t))
            }
            (None, true) if rep.torch.is_none() => (
                pytorch_recorded_ms(r.threads.unwrap()).map(|(f, t)| format!("{f} / {t} (rec.)")).unwrap_or("-".into()),
                "-".into(),
            ),
            _ => ("-".into(), "-".into()),
        };
        // achieved GFLOP/s of both, and their shares of the FMA peak at the row's threads
        let (rf, rt) = (r.gflop.0 / (r.forward_ms / 1e3), r.gflop.1 / (r.train_ms / 1e3));
        let rate = match r.peak {
            Some(p) => format!("{rf:.1} / {rt:.1} ({:.0} / {:.0} %)", 100.0 * rf / p, 100.0 * rt / p),
            None => format!("{rf:.1} / {rt:.1}"),
        };
        cells.push(vec![
            r.backend.clone(),
            format!("{:?}", r.cell),
            r.modules.to_string(),
            r.threads.map(|t| t.to_string()).unwrap_or("-".into()),
            format!("{:.2}", r.forward_ms),
            format!("{:.2}", r.train_ms),
            format!("{:.2} / {:.2}", r.gflop.0, r.gflop.1),
            rate,
            pt,
            ratio,
            r.dispatches.map(|d| d.to_string()).unwrap_or("-".into()),
        ]);
    }
    // columns with nothing in any row (dispatches on a CPU-only run) left out
    s += &super::markdown_table(&head, &cells, &[0, 1]);
    s += "GFLOP: 2 x the multiply-adds of the unroll's products, counted on the CPU backend (the same arithmetic on every backend);\npeak: FMA loops on a CPU row's threads at once, the higher of two measurements, before and after its samples.\n";
    s
}
