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

/// Run every shape on the CPU backend and on every wgpu adapter (both GEMM kernels), then the
/// CPU's step products.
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
    rows.extend(step_products(samples));
    Ok(rows)
}

/// The recurrent step product `h·W_hhᵀ` of one LSTM layer of 256 units at B = 10 (10x256x1024),
/// its weights packed as the CPU backend packs them (a `[256][64]` matrix per 64 columns), on the
/// CPU: the general GEMM against the few-rows kernel the steps use. With 1 MiB of weights
/// (one layer, in L2 on a 2 MiB core) and with 4 MiB (four layers in turn, past L2 everywhere).
pub fn step_products(samples: usize) -> Vec<Row> {
    use crate::backend::cpu::rows_gemm::gemm_rows_f32;
    use crate::backend::scalar::Scalar;
    let (m, k, n, cols) = (10, 256, 1024, 64);
    let a: Vec<f32> = (0..m * k).map(|i| ((i as f32 * 0.618).fract() - 0.5) * 0.1).collect();
    let mut rows = Vec::new();
    for layers in [1usize, 4] {
        let w: Vec<f32> = (0..layers * k * n).map(|i| ((i as f32 * 0.377).fract() - 0.5) * 0.1).collect();
        let mut c = vec![0.0f32; m * cols];
        let label = format!("step product 10x256x1024, {} MiB weights", layers * k * n * 4 >> 20);
        let flops = 2.0 * (m * k * n) as f64;
        // one sample: every layer's product once (each reads its own weights), time per layer
        let mut time = |kernel: &dyn Fn(&[f32], &mut [f32])| {
            let t = median_time(
                || {
                    for l in 0..layers {
                        for c0 in (0..n).step_by(cols) {
                            kernel(&w[(l * n + c0) * k..][..k * cols], &mut c);
                        }
                    }
                },
                &|| {},
                samples.max(5),
                0.2,
            ) / layers as f64;
            Row { shape: label.clone(), backend: String::new(), ms: t * 1e3, gflops: flops / t / 1e9 }
        };
        let general = |b: &[f32], c: &mut [f32]| unsafe {
            f32::gemm_raw(m, k, cols, 1.0, a.as_ptr(), k as isize, 1, b.as_ptr(), cols as isize, 1, 0.0, c.as_mut_ptr(), cols as isize, 1)
        };
        rows.push(Row { backend: "cpu, general GEMM (gemm crate), 1 thread".into(), ..time(&general) });
        let few = |b: &[f32], c: &mut [f32]| unsafe {
            assert!(gemm_rows_f32(m, k, cols, a.as_ptr(), k, b.as_ptr(), cols, c.as_mut_ptr(), cols), "no few-rows kernel on this CPU");
        };
        let mut probe = vec![0.0f32; m * cols];
        if unsafe { gemm_rows_f32(m, k, cols, a.as_ptr(), k, w.as_ptr(), cols, probe.as_mut_ptr(), cols) } {
            rows.push(Row { backend: "cpu, few-rows step kernel, 1 thread".into(), ..time(&few) });
        }
    }
    rows
}

/// The table `bench kernels` prints: one line per (shape, backend), ratio against the CPU.
pub fn table(rows: &[Row]) -> String {
    let mut s =
        format!("| {:<40} | {:<58} | {:>10} | {:>8} | {:>9} |\n", "shape", "backend", "median ms", "GFLOP/s", "vs cpu");
    s += &format!("|{}|{}|{}|{}|{}|\n", "-".repeat(42), "-".repeat(60), "-".repeat(12), "-".repeat(10), "-".repeat(11));
    for r in rows {
        let base = rows.iter().find(|b| b.shape == r.shape).map(|b| b.ms).unwrap_or(r.ms);
        s += &format!(
            "| {:<40} | {:<58} | {:>10.3} | {:>8.1} | {:>8.2}x |\n",
            r.shape,
            r.backend,
            r.ms,
            r.gflops,
            base / r.ms
        );
    }
    s
}
