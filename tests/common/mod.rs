//! Shared test helpers: the software adapter, random inputs and error measures.
#![allow(dead_code)]

use rocp_gpu::backend::device::{self, DeviceChoice, DeviceKind};
use rocp_gpu::backend::gpu::{GemmVariant, GpuBackend};
use rocp_gpu::backend::{Backend, Scalar, TensorView};

/// The Vulkan software adapter (lavapipe). Fails, never skips, when it is missing: CI must
/// install `mesa-vulkan-drivers`, and a silent fallback to another API must not pass.
pub fn software() -> GpuBackend {
    let adapter =
        match device::resolve(DeviceChoice::Software).expect("software Vulkan adapter (install mesa-vulkan-drivers)") {
            DeviceKind::Wgpu(a) => a,
            DeviceKind::Cpu => unreachable!(),
        };
    let info = adapter.get_info();
    assert_eq!(info.backend, wgpu::Backend::Vulkan, "software adapter must be Vulkan, got {info:?}");
    GpuBackend::new(&adapter).expect("open the software adapter")
}

/// A hardware adapter when `ROCP_TEST_DEVICE=gpu` (the prepared GPU script sets it), else the
/// software adapter: the same parity tests then run on real hardware.
pub fn test_gpu() -> GpuBackend {
    if std::env::var("ROCP_TEST_DEVICE").as_deref() == Ok("gpu") {
        match device::resolve(DeviceChoice::Gpu).expect("ROCP_TEST_DEVICE=gpu needs a hardware adapter") {
            DeviceKind::Wgpu(a) => GpuBackend::new(&a).expect("open the hardware adapter"),
            DeviceKind::Cpu => unreachable!(),
        }
    } else {
        software()
    }
}

/// The GPU backends under test: the adapter's default GEMM kernel and the other variant.
pub fn gpu_variants() -> Vec<GpuBackend> {
    let mut a = test_gpu();
    let mut b = test_gpu();
    a.set_gemm_variant(GemmVariant::Reg);
    b.set_gemm_variant(GemmVariant::Tiled);
    vec![a, b]
}

/// SplitMix64: a seeded source of test inputs. The seed comes from `ROCP_TEST_SEED` or the
/// clock (fresh inputs every run) and is printed so a failure can be replayed.
pub struct Rng(u64);

impl Rng {
    pub fn fresh(tag: &str) -> Rng {
        let seed = std::env::var("ROCP_TEST_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
        });
        eprintln!("[{tag}] ROCP_TEST_SEED={seed}");
        Rng(seed)
    }
    pub fn seeded(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    /// Uniform in [-1, 1), rounded to f32 so the f64 reference and the f32 backends compute
    /// on identical inputs (otherwise input rounding alone fails cancelling cases like a + b ≈ 0).
    pub fn vec(&mut self, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.uniform(-1.0, 1.0) as f32 as f64).collect()
    }
    /// Uniform in [-scale, scale), rounded to f32 like `vec`.
    pub fn scaled(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| (scale * self.uniform(-1.0, 1.0)) as f32 as f64).collect()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Upload f64 test data to any backend.
pub fn up<B: Backend>(be: &B, data: &[f64], shape: &[usize]) -> B::Tensor {
    let v: Vec<B::Elem> = data.iter().map(|&x| B::Elem::from_f64(x)).collect();
    be.from_host(&v, shape)
}

/// A tensor poisoned with NaN, so an element the op forgets to write fails the comparison.
pub fn poisoned<B: Backend>(be: &B, shape: &[usize]) -> B::Tensor {
    let t = be.zeros(shape);
    be.fill(&t, f32::NAN);
    t
}

pub fn down<B: Backend>(be: &B, t: &B::Tensor) -> Vec<f64> {
    be.read(t).into_iter().map(|x| x.to_f64()).collect()
}

/// Relative Frobenius error `‖got − want‖ / max(‖want‖, tiny)`; any NaN where the reference has
/// none (or a missing NaN where it has one) is infinite error.
pub fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    rel_err_floored(got, want, 0.0)
}

/// `rel_err` with `‖want‖²` counted as at least `floor²` per element: `‖got − want‖ /
/// max(‖want‖, floor·√n)`.
pub fn rel_err_floored(got: &[f64], want: &[f64], floor: f64) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        if g.is_nan() != w.is_nan() {
            return f64::INFINITY;
        }
        if w.is_nan() {
            continue;
        }
        if g.is_infinite() || w.is_infinite() {
            if g != w {
                return f64::INFINITY;
            }
            continue;
        }
        num += (g - w) * (g - w);
        den += w * w;
    }
    den = den.max(floor * floor * got.len() as f64);
    num.sqrt() / den.sqrt().max(1e-30)
}

#[track_caller]
pub fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let e = rel_err(got, want);
    assert!(
        e <= tol,
        "{what}: relative error {e:.3e} > {tol:.1e} (first values got {:?}, want {:?})",
        &got[..got.len().min(4)],
        &want[..want.len().min(4)]
    );
}

/// `assert_close` for outputs of order one: the norm of the error within `tol · max(‖want‖,
/// √n)`, as if every value below 1 were 1. A case of one or a few elements near 0 (a normal
/// draw, a clipped or cancelling sum) would otherwise measure f32's rounding of order-one terms
/// against a tiny value, and a GPU's `cos` may err by 2^-11 absolute (Vulkan's bound; lavapipe
/// was seen at 3e-5), which only the norm over many draws keeps small.
#[track_caller]
pub fn assert_close_unit(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let e = rel_err_floored(got, want, 1.0);
    assert!(
        e <= tol,
        "{what}: error {e:.3e} of max(norm, sqrt(n)) > {tol:.1e} (first values got {:?}, want {:?})",
        &got[..got.len().min(4)],
        &want[..want.len().min(4)]
    );
}

/// Every element within `tol · max(|want|, 1)` (NaN only where NaN is wanted): for values of
/// order one, where a norm-wise relative error of a single near-zero output (tanh near 0, a
/// normal draw near 0, `1 − y²` near |y| = 1) would measure the rounding of its inputs.
pub fn assert_close_abs(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length mismatch");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok =
            if w.is_nan() || g.is_nan() { w.is_nan() && g.is_nan() } else { (g - w).abs() <= tol * w.abs().max(1.0) };
        assert!(ok, "{what}: element {i} is {g}, want {w} (tolerance {tol:.1e} of max(|want|, 1))");
    }
}

pub fn len_of<T: TensorView>(t: &T) -> usize {
    t.len()
}

/// Starts `rocp-gpu` with `args`, held after step `hold` (`ROCP_HOLD`; stderr piped), and waits
/// until every run folder in `dirs` says it is held there, with its checkpoint at `ckpt` written:
/// tests that kill or stop a run at a known step, however fast the machine.
pub fn start_held(
    args: &[String],
    hold: u64,
    dirs: &[std::path::PathBuf],
    ckpt: u64,
    what: &str,
) -> std::process::Child {
    use std::time::{Duration, Instant};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rocp-gpu"))
        .args(args)
        .env("ROCP_HOLD", hold.to_string())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(600);
    while !dirs.iter().all(|d| d.join("held").exists()) {
        std::thread::sleep(Duration::from_millis(10));
        assert!(Instant::now() < deadline, "{what}: not held at step {hold}");
        assert!(child.try_wait().unwrap().is_none(), "{what}: ended before step {hold}");
    }
    for d in dirs {
        let c = d.join("checkpoints").join(format!("step-{ckpt:010}")).join("manifest.json");
        assert!(c.exists(), "{what}: no {}", c.display());
    }
    child
}
