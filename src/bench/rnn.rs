//! `rocp-gpu bench rnn`: one summarizer unroll at the paper's size (B=10 episodes, T=201
//! observations, 2 layers x 256), forward only and forward + BPTT, M = 1, 2 (twin critics) and 5 modules.

use anyhow::Result;

use super::median_time;
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::GpuBackend;
use crate::backend::{Backend, Cell, Scalar};
use crate::nn::{HostRng, ParamsBuilder, Rnn};

pub struct Row {
    pub backend: String,
    pub cell: Cell,
    pub modules: usize,
    pub forward_ms: f64,
    pub train_ms: f64,
    /// GPU dispatches per forward unroll (None on the CPU).
    pub dispatches: Option<u64>,
}

pub const B: usize = 10;
pub const T: usize = 201;
pub const H: usize = 256;
pub const IN: usize = 3;

fn time_rnn<B2: Backend>(
    be: &B2,
    sync: &dyn Fn(),
    count: &dyn Fn() -> u64,
    cell: Cell,
    modules: usize,
    samples: usize,
) -> (f64, f64, u64) {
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
    let fwd = median_time(
        || {
            let _ = rnn.forward(be, &ps, &x, T, B, &w, false, None);
        },
        sync,
        samples,
        0.5,
    );
    let train = median_time(
        || {
            let _ = rnn.forward(be, &ps, &x, T, B, &w, true, None);
            rnn.backward(be, &ps, &x, T, B, &w, Some(&mask), &g, None);
        },
        sync,
        samples,
        0.5,
    );
    (fwd, train, dispatches)
}

pub fn run(samples: usize, cells: &[Cell], cpu_only: bool) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let cpu = CpuBackend::<f32>::new();
    let adapters = if cpu_only { Vec::new() } else { device::adapters() };
    let gpus: Vec<GpuBackend> = adapters
        .iter()
        .filter(|a| a.get_info().backend != wgpu::Backend::Gl)
        .filter_map(|a| GpuBackend::new(a).map_err(|e| eprintln!("skipping adapter: {e}")).ok())
        .collect();
    for &cell in cells {
        for modules in [1, 2, 5] {
            let (f, t, _) = time_rnn(&cpu, &|| {}, &|| 0, cell, modules, samples);
            rows.push(Row {
                backend: cpu.describe(),
                cell,
                modules,
                forward_ms: f * 1e3,
                train_ms: t * 1e3,
                dispatches: None,
            });
            for g in &gpus {
                let (f, t, d) = time_rnn(g, &|| g.sync(), &|| g.dispatch_count(), cell, modules, samples);
                rows.push(Row {
                    backend: format!("{} ({:?})", g.adapter_info().name, g.adapter_info().backend),
                    cell,
                    modules,
                    forward_ms: f * 1e3,
                    train_ms: t * 1e3,
                    dispatches: Some(d),
                });
            }
        }
    }
    Ok(rows)
}

/// PyTorch 2.15 reference on a machine like CI's (2 threads; oneDNN's fused LSTM), one 2-layer
/// LSTM unroll of B=10, T=201: forward without grad, forward + backward (from the issue).
pub const PYTORCH_LSTM_MS: (f64, f64) = (19.7, 91.0);

pub fn table(rows: &[Row]) -> String {
    let mut s = format!(
        "B={B}, T={T}, 2 layers x {H}, input {IN}; medians. PyTorch 2.15 (2 threads) LSTM M=1: forward {} ms, forward+backward {} ms\n",
        PYTORCH_LSTM_MS.0, PYTORCH_LSTM_MS.1
    );
    s += &format!(
        "| {:<50} | {:<5} | {:>2} | {:>11} | {:>14} | {:>16} | {:>10} |\n",
        "backend", "cell", "M", "forward ms", "fwd+BPTT ms", "vs PyTorch (f/t)", "dispatches"
    );
    s += &format!(
        "|{}|{}|{}|{}|{}|{}|{}|\n",
        "-".repeat(52),
        "-".repeat(7),
        "-".repeat(4),
        "-".repeat(13),
        "-".repeat(16),
        "-".repeat(18),
        "-".repeat(12)
    );
    for r in rows {
        let vs = if r.cell == Cell::Lstm && r.modules == 1 {
            format!("{:.2}x / {:.2}x", PYTORCH_LSTM_MS.0 / r.forward_ms, PYTORCH_LSTM_MS.1 / r.train_ms)
        } else {
            "-".into()
        };
        s += &format!(
            "| {:<50} | {:<5} | {:>2} | {:>11.2} | {:>14.2} | {:>16} | {:>10} |\n",
            r.backend,
            format!("{:?}", r.cell),
            r.modules,
            r.forward_ms,
            r.train_ms,
            vs,
            r.dispatches.map(|d| d.to_string()).unwrap_or("-".into())
        );
    }
    s
}
