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

/// `len` deterministic values in [-0.05, 0.05) (phase `s`).
fn fill(len: usize, s: f32) -> Vec<f32> {
    (0..len).map(|i| ((i as f32 * 0.618 + s).fract() - 0.5) * 0.1).collect()
}

#[allow(clippy::too_many_arguments)]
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

/// How `step_products` calls one product.
#[derive(Clone, Copy)]
enum StepCall {
    /// `gemm_raw` on the `[H][G·H]` matrix `Wᵀ` (rows G·H apart)
    Strided,
    /// `gemm_raw` on a packed `[H][64]` panel
    Packed,
    /// gemm's microkernels directly on a packed `[H][64]` panel (one strip), as before session 20
    WholePanel(crate::backend::scalar::Isa),
    /// `Scalar::step_product` on panels in the machine's strips, as the steps call it
    Steps,
}

/// The recurrent step product `h·W_hhᵀ` of one LSTM layer at B = 10 on the CPU, one thread,
/// its weights in the layouts the CPU backend had: strided (the `[H][G·H]` matrix `Wᵀ`, read
/// 64 columns per product: each weight row is 4·H floats after the last) through `gemm_raw`;
/// packed in one contiguous `[H][64]` matrix per 64 columns, through `gemm_raw` and through
/// gemm's microkernels called directly (sessions 10-19; left out on AVX-512, where it is the
/// next row); and `Scalar::step_product` as the steps call it now (gemm's microkernels, on
/// AVX2 on `[H][16]` strips). The paper's layer (256 units, 1 MiB of weights: in L2 on a 2 MiB
/// core), four of them in turn (4 MiB, past L2 everywhere), and the fidelity configs' layer
/// (64 units).
pub fn step_products(samples: usize) -> Vec<Row> {
    use crate::backend::scalar::{Isa, Scalar};
    let (m, cols) = (10, 64);
    let strip = f32::step_strip();
    let isa = Isa::detect();
    let mut calls = vec![
        ("weights strided [H][4H], gemm".to_string(), StepCall::Strided),
        ("weights packed [H][64], gemm".to_string(), StepCall::Packed),
    ];
    // where the strips are whole panels (AVX-512), this is the `Steps` row
    if let Some(isa) = isa.filter(|_| strip < cols) {
        calls.push((format!("[H][64], gemm's {} microkernels", isa.name()), StepCall::WholePanel(isa)));
    }
    calls.push((format!("step_product, [H][{strip}] strips"), StepCall::Steps));
    let mut rows = Vec::new();
    for (k, layers) in [(256usize, 1usize), (256, 4), (64, 1)] {
        let n = 4 * k;
        let (a, w) = (fill(m * k, 0.1), fill(layers * k * n, 0.3));
        let mut c = vec![0.0f32; m * cols];
        let kib = layers * k * n * 4 / 1024;
        let label = format!("step product {m}x{k}x{n}, {kib} KiB");
        let flops = 2.0 * (m * k * n) as f64;
        // one sample: every layer's product a few times (each reads its own weights), per product
        let reps = (1 << 20) / (layers * k * n);
        for (name, call) in &calls {
            // where the product of columns c0.. of layer l starts
            let offset = |l: usize, c0: usize| match call {
                StepCall::Strided => l * k * n + c0,
                _ => (l * n + c0) * k,
            };
            let t = median_time(
                || {
                    for _ in 0..reps {
                        for l in 0..layers {
                            for c0 in (0..n).step_by(cols) {
                                let b = w[offset(l, c0)..].as_ptr();
                                let (a, c) = (a.as_ptr(), c.as_mut_ptr());
                                // SAFETY: every row of B read is inside `w` (every layout)
                                unsafe {
                                    match *call {
                                        StepCall::Strided | StepCall::Packed => {
                                            let ldb = if matches!(call, StepCall::Strided) { n } else { cols } as isize;
                                            f32::gemm_raw(
                                                m,
                                                k,
                                                cols,
                                                1.0,
                                                a,
                                                k as isize,
                                                1,
                                                b,
                                                ldb,
                                                1,
                                                0.0,
                                                c,
                                                cols as isize,
                                                1,
                                            )
                                        }
                                        StepCall::WholePanel(isa) => {
                                            isa.step_product(m, k, cols, a, k, b, cols, c, cols)
                                        }
                                        StepCall::Steps => f32::step_product(m, k, cols, a, k, b, strip, c, cols),
                                    }
                                }
                            }
                        }
                    }
                },
                &|| {},
                samples.max(5),
                0.2,
            ) / (layers * reps) as f64;
            rows.push(Row {
                shape: label.clone(),
                backend: format!("cpu, {name}, 1 thread"),
                ms: t * 1e3,
                gflops: flops / t / 1e9,
            });
        }
    }
    rows
}

/// The LSTM gate kernel of one step task (10 rows, 16 and 64 units, data in L1) on each ISA
/// this CPU has, with 1, 2, 4 and 8 vectors at a time through the activations: ns per unit
/// (medians of 7 interleaved rounds), and which count the steps use. Empty off x86-64.
pub fn gates_table() -> String {
    use crate::backend::cpu::lstm_gates_ns;
    use crate::backend::scalar::Isa;
    let groups = [1, 2, 4, 8];
    let mut cells = Vec::new();
    for isa in Isa::all() {
        for n in [16, 64] {
            for cache in [false, true] {
                // 7 rounds, each timing every group in turn (a slow moment of the machine
                // then lands in one round of each, not in all of one's), medians
                let mut rounds: Vec<Vec<f64>> = vec![Vec::new(); groups.len()];
                for _ in 0..7 {
                    for (k, &g) in groups.iter().enumerate() {
                        rounds[k].extend(lstm_gates_ns(isa, g, n, cache, 30_000));
                    }
                }
                let ns: Vec<Option<f64>> = rounds
                    .iter_mut()
                    .map(|t| {
                        t.sort_by(f64::total_cmp);
                        t.get(t.len() / 2).copied()
                    })
                    .collect();
                let Some(one) = ns[0] else { continue };
                let mut row = vec![isa.name().to_string(), n.to_string(), if cache { "yes" } else { "no" }.to_string()];
                row.extend(ns.iter().map(|t| t.map(|t| format!("{t:.2} ({:.2}x)", one / t)).unwrap_or("-".into())));
                cells.push(row);
            }
        }
    }
    if cells.is_empty() {
        return String::new();
    }
    #[cfg(target_arch = "x86_64")]
    let used = crate::backend::cpu::GATE_GROUP;
    #[cfg(not(target_arch = "x86_64"))]
    let used = 0;
    format!(
        "\nLSTM gates of one step task (10 rows, data in L1), ns per unit (speed-up over one vector at a time); the steps take {used} at a time:\n{}",
        super::markdown_table(&["ISA", "units", "cache", "1 at a time", "2", "4", "8"], &cells, &[0])
    )
}

/// The table `bench kernels` prints: one line per (shape, backend), ratio against the CPU.
pub fn table(rows: &[Row]) -> String {
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            let base = rows.iter().find(|b| b.shape == r.shape).map(|b| b.ms).unwrap_or(r.ms);
            vec![
                r.shape.clone(),
                r.backend.clone(),
                format!("{:.3}", r.ms),
                format!("{:.1}", r.gflops),
                format!("{:.2}x", base / r.ms),
            ]
        })
        .collect();
    super::markdown_table(&["shape", "backend", "median ms", "GFLOP/s", "vs cpu"], &cells, &[0, 1])
}
