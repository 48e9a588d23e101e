//! The CPU's fused multiply-add peak, measured here: `bench update` and `bench rnn` read the
//! CPU backend's GFLOP/s against it, so that a table says how much of the machine the work
//! uses, not only how it compares with PyTorch.

use crate::backend::scalar::Isa;

/// GFLOP/s of `threads` threads running independent FMA chains at once with the vectors of
/// the ISA the CPU backend's kernels take (`Isa::detect`; None where it has none: off x86-64),
/// the best of three rounds of about 0.1 s each (0.2 s on AVX2). 12 chains per thread cover an
/// FMA's latency on two pipes (4 cycles x 2 on the x86 cores seen so far).
pub fn fma_gflops(threads: usize) -> Option<f64> {
    let isa = Isa::detect()?;
    let threads = threads.max(1);
    let mut best: f64 = 0.0;
    for _ in 0..3 {
        let total: f64 = std::thread::scope(|sc| {
            let runs: Vec<_> = (0..threads).map(|_| sc.spawn(move || chains(isa, 50_000_000))).collect();
            runs.into_iter().map(|r| r.join().expect("FMA loop")).sum()
        });
        best = best.max(total);
    }
    Some(best)
}

/// Runs `f` between two measurements of the peak at `threads` (`fma_gflops`) and returns the
/// higher: a slow moment of a shared machine can only lower a measurement, and the VM's clock
/// drifts, so the peak is taken next to the work it is compared with.
pub fn around<R>(threads: usize, f: impl FnOnce() -> R) -> (R, Option<f64>) {
    let before = fma_gflops(threads);
    let r = f();
    let after = fma_gflops(threads);
    (r, before.zip(after).map(|(a, b)| a.max(b)))
}

/// One thread's GFLOP/s over `iters` rounds of 12 FMAs.
fn chains(isa: Isa, iters: usize) -> f64 {
    let t = std::time::Instant::now();
    // SAFETY: `Isa::detect` found the ISA on this CPU
    let (sum, lanes) = unsafe {
        match isa {
            Isa::Avx512 => (x86::avx512(iters), 16),
            Isa::Avx2 => (x86::avx2(iters), 8),
        }
    };
    std::hint::black_box(sum);
    (iters * 12 * lanes * 2) as f64 / t.elapsed().as_secs_f64() / 1e9
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    // a ← a·0.999999 + 1e-7 converges to 0.1: no overflow, no subnormals
    macro_rules! fma_chains {
        ($name:ident, $feat:literal, $v:ty, $splat:ident, $fma:ident, $store:ident, $lanes:literal) => {
            #[target_feature(enable = $feat)]
            pub unsafe fn $name(iters: usize) -> f32 {
                let (b, c) = ($splat(0.999_999), $splat(1e-7));
                let mut acc: [$v; 12] = [$splat(0.0); 12];
                for _ in 0..iters {
                    for a in acc.iter_mut() {
                        *a = $fma(*a, b, c);
                    }
                }
                let mut out = [0f32; $lanes];
                let mut s = 0.0;
                for a in acc {
                    $store(out.as_mut_ptr(), a);
                    s += out.iter().sum::<f32>();
                }
                s
            }
        };
    }
    fma_chains!(avx512, "avx512f", __m512, _mm512_set1_ps, _mm512_fmadd_ps, _mm512_storeu_ps, 16);
    fma_chains!(avx2, "avx2,fma", __m256, _mm256_set1_ps, _mm256_fmadd_ps, _mm256_storeu_ps, 8);
}

#[cfg(not(target_arch = "x86_64"))]
mod x86 {
    pub unsafe fn avx512(_: usize) -> f32 {
        unreachable!("no AVX-512 off x86-64")
    }
    pub unsafe fn avx2(_: usize) -> f32 {
        unreachable!("no AVX2 off x86-64")
    }
}
