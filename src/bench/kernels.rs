//! `rocp-gpu bench kernels`: the GEMM shapes that dominate training, on every backend.

use anyhow::Result;

use super::median_time;
use crate::backend::cpu::CpuBackend;
use crate::backend::device;
use crate::backend::gpu::{GemmVariant, GpuBackend};
use crate::backend::{Backend, Gemm};

/// (label, modules, m, k, n, shared a)
pub const SHAPES: &[(&str, usize, usize, usize, usize, bool)] = &[
    ("LSTM gate product 10x512x1024", 1, 10, 512, 1024, false),
    ("input projection 2000x512x1024", 1, 2000, 512, 1024, false),
    ("square 1024^3", 1, 1024, 1024, 1024, false),
    ("5 modules, shared input, 10x512x1024", 5, 10, 512, 1024, true),
];

pub struct Row {
    pub shape: String,
    pub backend: String,
    pub ms: f64,
    pub gflops: f64,
}

fn time_gemm<B: Backend<Elem = f32>>(
    be: &B,
    sync: &dyn Fn(),
    modules: usize,
    m: usize,
    k: usize,
    n: usize,
    shared: bool,
    samples: usize,
) -> f64 {
    let ma = if shared { 1 } else { modules };
    let fill =
        |len: usize, s: f32| -> Vec<f32> { (0..len).map(|i| ((i as f32 * 0.618 + s).fract() - 0.5) * 0.1).collect() };
    let a = be.from_host(&fill(ma * m * k, 0.1), &[ma, m, k]);
    let b = be.from_host(&fill(modules * k * n, 0.3), &[modules, k, n]);
    let c = be.zeros(&[modules, m, n]);
    median_time(|| be.gemm(&a, &b, None, &c, Gemm::nn()), sync, samples, 0.3)
}

/// Run every shape on the CPU backend and on every wgpu adapter (both GEMM kernels).
pub fn run(samples: usize, include_tiled_on_software: bool) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let cpu = CpuBackend::<f32>::new();
    let mut backends: Vec<(String, GpuBackend)> = Vec::new();
    for a in device::adapters() {
        let info = a.get_info();
        if info.backend == wgpu::Backend::Gl {
            continue;
        }
        match GpuBackend::new(&a) {
            Ok(g) => {
                let default = g.gemm_variant();
                let name = format!("{} ({:?})", info.name, info.backend);
                let other = if default == GemmVariant::Reg { GemmVariant::Tiled } else { GemmVariant::Reg };
                backends.push((format!("{name} [{default:?}]"), g));
                if device::is_hardware(&info) || include_tiled_on_software {
                    let mut g2 = GpuBackend::new(&a)?;
                    g2.set_gemm_variant(other);
                    backends.push((format!("{name} [{other:?}]"), g2));
                }
            }
            Err(e) => eprintln!("skipping adapter {}: {e}", info.name),
        }
    }
    for &(label, modules, m, k, n, shared) in SHAPES {
        let flops = 2.0 * (modules * m * k * n) as f64;
        let t = time_gemm(&cpu, &|| {}, modules, m, k, n, shared, samples);
        rows.push(Row { shape: label.into(), backend: cpu.describe(), ms: t * 1e3, gflops: flops / t / 1e9 });
        for (name, g) in &backends {
            // Skip the slow workgroup-memory kernel on big shapes on a software adapter.
            if !device::is_hardware(g.adapter_info())
                && g.gemm_variant() == GemmVariant::Tiled
                && m * n * k > 100_000_000
            {
                continue;
            }
            let t = time_gemm(g, &|| g.sync(), modules, m, k, n, shared, samples);
            rows.push(Row { shape: label.into(), backend: name.clone(), ms: t * 1e3, gflops: flops / t / 1e9 });
        }
    }
    Ok(rows)
}

/// The table `bench kernels` prints: one line per (shape, backend), ratio against the CPU.
pub fn table(rows: &[Row]) -> String {
    let mut s =
        format!("| {:<38} | {:<58} | {:>10} | {:>8} | {:>9} |\n", "shape", "backend", "median ms", "GFLOP/s", "vs cpu");
    s += &format!("|{}|{}|{}|{}|{}|\n", "-".repeat(40), "-".repeat(60), "-".repeat(12), "-".repeat(10), "-".repeat(11));
    for r in rows {
        let base = rows.iter().find(|b| b.shape == r.shape).map(|b| b.ms).unwrap_or(r.ms);
        s += &format!(
            "| {:<38} | {:<58} | {:>10.3} | {:>8.1} | {:>8.2}x |\n",
            r.shape,
            r.backend,
            r.ms,
            r.gflops,
            base / r.ms
        );
    }
    s
}
