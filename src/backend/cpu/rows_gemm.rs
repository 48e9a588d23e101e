//! `C = A·B` for products with few rows: the recurrent steps' `h·W_hhᵀ` and `da·W_hh`, where A
//! is one step of the batch (B = 10 rows) and B a task's packed weights (`[K, n]`, n ≤ 64).
//!
//! The `gemm` crate's kernels are cut for many rows (its AVX-512 f32 tile is 48 rows high):
//! at 10 rows most of the tile's lanes idle, and the step products are most of a recurrent
//! unroll. Here a tile is up to 12 rows by 32 columns (AVX-512: 24 accumulators) or 6 rows by
//! 16 columns (AVX2: 12), so that every weight loaded from cache meets every row once, and
//! each FMA chain is long enough to hide the FMA latency.
//!
//! Each output element is one FMA chain over k in order, `c = fma(a[k], b[k], c)` from k = 0:
//! its value does not depend on how rows and columns are tiled, so neither on the step plan
//! (threads, modules, cache size). Without AVX2+FMA, and for f64 (the gradient checks), the
//! products go to the `gemm` crate.

/// `C[m, n] = A[m, k]·B[k, n]`, all row-major with row strides `lda`, `ldb`, `ldc`, with the
/// fastest kernel this CPU has. Returns false, having written nothing, where it has none
/// (the caller then uses the general GEMM).
///
/// # Safety
/// A, B and C must hold the `m×k`, `k×n` and `m×n` elements their strides address, and C must
/// not overlap A or B.
#[allow(clippy::too_many_arguments)]
#[inline]
pub unsafe fn gemm_rows_f32(
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            x86::avx512(m, k, n, a, lda, b, ldb, c, ldc);
            return true;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            x86::avx2(m, k, n, a, lda, b, ldb, c, ldc);
            return true;
        }
    }
    let _ = (m, k, n, a, lda, b, ldb, c, ldc);
    false
}

/// The kernels for one instruction set, reachable by tests on a CPU that has more.
#[cfg(target_arch = "x86_64")]
pub mod x86 {
    use std::arch::x86_64::*;

    /// Rows of one AVX-512 tile (24 accumulators of the 32 registers).
    const MR512: usize = 12;
    /// Rows of one AVX2 tile (12 accumulators of the 16 registers).
    const MR256: usize = 6;
    /// How far ahead the weights are prefetched into L1, in floats: the hardware prefetchers
    /// alone left the kernel at about half its FMA rate, waiting on its loads (measured on a
    /// 2-core Sapphire Rapids: 90 GFLOP/s without, 130-140 with 4 KiB, 90-95 with 2 or 8 KiB).
    const PREFETCH: usize = 1024;

    /// Calls `$tile::<R>` for a run of `$rows` rows (1 ≤ rows ≤ `$max`), R a constant so the
    /// row loops unroll.
    macro_rules! by_rows {
        ($rows:expr, $tile:ident, $args:tt, $($r:literal)*) => {
            match $rows {
                $($r => $tile::<$r> $args,)*
                _ => unreachable!(),
            }
        };
    }

    /// AVX-512 (F only).
    ///
    /// # Safety
    /// As [`super::gemm_rows_f32`], and the CPU has AVX-512F.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub unsafe fn avx512(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut r0 = 0;
        while r0 < m {
            // even runs (10 rows: one tile, not 12 + nothing; 14: 7 + 7)
            let tiles = (m - r0).div_ceil(MR512);
            let rows = (m - r0).div_ceil(tiles);
            let mut c0 = 0;
            while c0 < n {
                let w = (n - c0).min(32);
                let lo = if w >= 16 { 0xffff } else { (1u16 << w) - 1 };
                let hi = if w > 16 { ((1u32 << (w - 16)) - 1) as u16 } else { 0 };
                let (ap, bp, cp) = (a.add(r0 * lda), b.add(c0), c.add(r0 * ldc + c0));
                by_rows!(rows, tile512, (k, ap, lda, bp, ldb, cp, ldc, lo, hi), 1 2 3 4 5 6 7 8 9 10 11 12);
                c0 += 32;
            }
            r0 += rows;
        }
    }

    /// R rows by up to 32 columns (`lo`, `hi`: the columns of each 16-lane half).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile512<const R: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        lo: __mmask16,
        hi: __mmask16,
    ) {
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        let ahead = PREFETCH.div_ceil(ldb) * ldb;
        for kk in 0..k {
            let row = b.add(kk * ldb);
            // (a prefetch past the end is harmless: it never faults)
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(ahead) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(ahead + 16) as *const i8);
            // masked-off lanes are not read (AVX-512 suppresses their faults)
            let b0 = _mm512_maskz_loadu_ps(lo, row);
            let b1 = _mm512_maskz_loadu_ps(hi, row.add(16));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(r * lda + kk));
                acc[0] = _mm512_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm512_fmadd_ps(x, b1, acc[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            _mm512_mask_storeu_ps(c.add(r * ldc), lo, acc[0]);
            _mm512_mask_storeu_ps(c.add(r * ldc + 16), hi, acc[1]);
        }
    }

    /// AVX2 with FMA.
    ///
    /// # Safety
    /// As [`super::gemm_rows_f32`], and the CPU has AVX2 and FMA.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn avx2(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut r0 = 0;
        while r0 < m {
            let tiles = (m - r0).div_ceil(MR256);
            let rows = (m - r0).div_ceil(tiles);
            let mut c0 = 0;
            while c0 < n {
                let w = (n - c0).min(16);
                let (ap, bp, cp) = (a.add(r0 * lda), b.add(c0), c.add(r0 * ldc + c0));
                if w == 16 {
                    by_rows!(rows, tile256, (k, ap, lda, bp, ldb, cp, ldc), 1 2 3 4 5 6);
                } else {
                    by_rows!(rows, tile256_masked, (k, ap, lda, bp, ldb, cp, ldc, w), 1 2 3 4 5 6);
                }
                c0 += 16;
            }
            r0 += rows;
        }
    }

    /// R rows by 16 columns.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile256<const R: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let ahead = PREFETCH.div_ceil(ldb) * ldb;
        for kk in 0..k {
            let row = b.add(kk * ldb);
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(ahead) as *const i8);
            let (b0, b1) = (_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8)));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            _mm256_storeu_ps(c.add(r * ldc), acc[0]);
            _mm256_storeu_ps(c.add(r * ldc + 8), acc[1]);
        }
    }

    /// R rows by `w` < 16 columns (AVX2 masked loads do not read masked-off lanes either).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile256_masked<const R: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        w: usize,
    ) {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let m0 = _mm256_cmpgt_epi32(_mm256_set1_epi32(w as i32), lane);
        let m1 = _mm256_cmpgt_epi32(_mm256_set1_epi32(w as i32 - 8), lane);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let ahead = PREFETCH.div_ceil(ldb) * ldb;
        for kk in 0..k {
            let row = b.add(kk * ldb);
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(ahead) as *const i8);
            let (b0, b1) = (_mm256_maskload_ps(row, m0), _mm256_maskload_ps(row.add(8), m1));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            _mm256_maskstore_ps(c.add(r * ldc), m0, acc[0]);
            _mm256_maskstore_ps(c.add(r * ldc + 8), m1, acc[1]);
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::x86;
    use rand::{RngExt, SeedableRng};

    type Kernel = unsafe fn(usize, usize, usize, *const f32, usize, *const f32, usize, *mut f32, usize);

    /// Every shape class (rows across tiles, column tails, strides wider than the operands)
    /// against an f64 sum; elements outside C must stay poisoned.
    fn check(kernel: Kernel) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        for &(m, k, n) in &[
            (1, 1, 1),
            (10, 256, 64),
            (10, 1024, 32),
            (3, 7, 5),
            (13, 33, 47),
            (25, 64, 17),
            (12, 5, 48),
            (7, 300, 16),
        ] {
            let (lda, ldb, ldc) = (k + 3, n + 5, n + 2);
            let a: Vec<f32> = (0..m * lda).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * ldb).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut c = vec![f32::NAN; m * ldc];
            unsafe { kernel(m, k, n, a.as_ptr(), lda, b.as_ptr(), ldb, c.as_mut_ptr(), ldc) };
            for r in 0..m {
                for j in 0..ldc {
                    let got = c[r * ldc + j];
                    if j >= n {
                        assert!(got.is_nan(), "({m},{k},{n}) wrote outside C at ({r},{j})");
                        continue;
                    }
                    let want: f64 = (0..k).map(|i| a[r * lda + i] as f64 * b[i * ldb + j] as f64).sum();
                    let scale: f64 = (0..k).map(|i| (a[r * lda + i] as f64 * b[i * ldb + j] as f64).abs()).sum();
                    let err = (got as f64 - want).abs();
                    assert!(
                        err <= 1e-6 * scale.max(1.0) * (k as f64).sqrt(),
                        "({m},{k},{n}) at ({r},{j}): {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn avx512_matches_f64() {
        if std::is_x86_feature_detected!("avx512f") {
            check(|m, k, n, a, lda, b, ldb, c, ldc| unsafe { x86::avx512(m, k, n, a, lda, b, ldb, c, ldc) });
        } else {
            eprintln!("no AVX-512 on this CPU: kernel not checked");
        }
    }

    #[test]
    fn avx2_matches_f64() {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            check(|m, k, n, a, lda, b, ldb, c, ldc| unsafe { x86::avx2(m, k, n, a, lda, b, ldb, c, ldc) });
        } else {
            eprintln!("no AVX2: kernel not checked");
        }
    }

    /// Tiling must not change a value: every output is the same in-order FMA chain.
    #[test]
    fn tiling_does_not_change_values() {
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        let (m, k, n) = (10, 200, 64);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut whole = vec![0.0; m * n];
        unsafe { x86::avx512(m, k, n, a.as_ptr(), k, b.as_ptr(), n, whole.as_mut_ptr(), n) };
        // row by row, 16 columns at a time, and on AVX2
        let mut parts = vec![0.0; m * n];
        for r in 0..m {
            for c0 in (0..n).step_by(16) {
                unsafe {
                    x86::avx512(
                        1,
                        k,
                        16,
                        a[r * k..].as_ptr(),
                        k,
                        b[c0..].as_ptr(),
                        n,
                        parts[r * n + c0..].as_mut_ptr(),
                        n,
                    )
                };
            }
        }
        assert_eq!(whole, parts);
        let mut avx2 = vec![0.0; m * n];
        unsafe { x86::avx2(m, k, n, a.as_ptr(), k, b.as_ptr(), n, avx2.as_mut_ptr(), n) };
        assert_eq!(whole, avx2);
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod speed_probe {
    #[test]
    #[ignore]
    fn probe() {
        for &(cols, reps) in &[(64usize, 2000usize), (256, 500), (1024, 100), (4096, 20)] {
            let (m, k) = (10, 256);
            let a = vec![0.5f32; m * k];
            let b = vec![0.25f32; k * cols];
            let mut c = vec![0.0f32; m * 64];
            let t = std::time::Instant::now();
            for _ in 0..reps {
                for c0 in (0..cols).step_by(64) {
                    unsafe {
                        super::x86::avx512(m, k, 64, a.as_ptr(), k, b[c0 * k..].as_ptr(), 64, c.as_mut_ptr(), 64)
                    };
                }
            }
            let s = t.elapsed().as_secs_f64();
            let flops = 2.0 * (m * k * cols * reps) as f64;
            eprintln!("B {} KiB: {:.1} GFLOP/s", k * cols * 4 / 1024, flops / s / 1e9);
        }
    }
}
