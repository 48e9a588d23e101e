//! Hand-vectorised f32 gate loops for CPUs with AVX-512: the recurrent forward's activations
//! in about half the instructions of the portable loops (`rnn::lstm_units` and its siblings,
//! which stay the reference and run everywhere else, f64 included), a step task's rows in one
//! call (`gates_task`). Also the transposed copy that the forward's packed weights are made
//! with (`transpose`).
//!
//! What makes them cheaper than the auto-vectorised loops: 2ⁿ by `vscalefps` and n by
//! `vrndscaleps` (no integer round trip), the sigmoids' division as a 14-bit reciprocal and one
//! Newton step, tanh as one rational function (no second branch near 0). Accuracy, checked
//! below against f64: relative error within 1.5e-7 for sigmoid and 3.1e-7 for tanh (about
//! 2.5 ulp; the portable tanh: 1.2e-7 absolute); NaN passes. Every lane does the same
//! operations, so a unit's result does not depend on where a task's block starts (the plans'
//! bit-identity holds).

use std::any::TypeId;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Whether `T` is f32 (the only type these kernels serve).
#[inline(always)]
pub(super) fn is_f32<T: 'static>() -> bool {
    TypeId::of::<T>() == TypeId::of::<f32>()
}

/// `s` as f32. Panics unless `T` is f32.
#[inline(always)]
pub(super) fn f32s<T: 'static>(s: &[T]) -> &[f32] {
    assert!(is_f32::<T>());
    // SAFETY: T is f32
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast(), s.len()) }
}

/// `s` as f32. Panics unless `T` is f32.
#[inline(always)]
pub(super) fn f32s_mut<T: 'static>(s: &mut [T]) -> &mut [f32] {
    assert!(is_f32::<T>());
    // SAFETY: T is f32
    unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast(), s.len()) }
}

/// Whether the kernels below may run (x86-64 with AVX-512F; detection is cached by std).
#[inline(always)]
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) use x86::*;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::backend::Cell;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }

    /// e^u: u = n·ln2 + r (ln2 in two parts, |r| ≤ ln2/2), a degree-6 polynomial for e^r
    /// (relative error 2e-8 before rounding), scaled by 2ⁿ. u is clamped to [-104, 88.7]
    /// (e^88.7 is below f32::MAX); NaN passes (`vminps` returns its second operand on NaN).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn exp(u: __m512) -> __m512 {
        let u = _mm512_max_ps(splat(-104.0), _mm512_min_ps(splat(88.7), u));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            u,
            splat(std::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(n, splat(0.693_359_4), u);
        let r = _mm512_fnmadd_ps(n, splat(-2.121_944_4e-4), r);
        let mut p = splat(1.394_858_1e-3);
        for c in [8.375_129e-3, 4.166_621_7e-2, 0.166_664_15, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, splat(c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// 1/d: `vrcp14ps` (relative error < 2⁻¹⁴) and one Newton step (error about 2⁻²⁸ before
    /// rounding), three instructions that pipeline where a division holds the divider ~10 cycles.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn recip(d: __m512) -> __m512 {
        let r0 = _mm512_rcp14_ps(d);
        _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(d, r0, splat(1.0)), r0)
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn sigmoid(z: __m512) -> __m512 {
        recip(_mm512_add_ps(splat(1.0), exp(_mm512_sub_ps(_mm512_setzero_ps(), z))))
    }

    /// tanh as the odd degree-13 / even degree-6 rational function of Eigen's `ptanh_float`,
    /// on x clamped to ±7.905 (where it reaches 1 in f32): relative error about 2.5 ulp on the
    /// whole line, near 0 included (3.1e-7 at worst), with one division.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn tanh(x: __m512) -> __m512 {
        let x = _mm512_max_ps(splat(-7.905_311), _mm512_min_ps(splat(7.905_311), x));
        let x2 = _mm512_mul_ps(x, x);
        let mut p = splat(-2.760_768_5e-16);
        for c in [2.000_188e-13, -8.604_672e-11, 5.122_297e-8, 1.485_722_4e-5, 6.372_619_3e-4, 4.893_524_6e-3] {
            p = _mm512_fmadd_ps(x2, p, splat(c));
        }
        let mut q = splat(1.198_258_4e-6);
        for c in [1.185_347_1e-4, 2.268_434_6e-3, 4.893_525e-3] {
            q = _mm512_fmadd_ps(x2, q, splat(c));
        }
        _mm512_div_ps(_mm512_mul_ps(x, p), q)
    }

    /// Lanes `j..j+16` that exist in a row of `n`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn lanes(j: usize, n: usize) -> __mmask16 {
        if n - j >= 16 {
            0xffff
        } else {
            (1u16 << (n - j)) - 1
        }
    }

    /// # Safety
    /// `s` holds the lanes of `m` from `j` on.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load(s: &[f32], j: usize, m: __mmask16) -> __m512 {
        // a plain load for whole vectors, where a constant mask folds the branch away (the
        // masked forms cost more: the LSTM gates with every load and store masked ran 1.15x as
        // long in an L1-resident microbenchmark on Zen 5)
        unsafe {
            if m == 0xffff {
                _mm512_loadu_ps(s.as_ptr().add(j))
            } else {
                _mm512_maskz_loadu_ps(m, s.as_ptr().add(j))
            }
        }
    }

    /// Where `gates_task` finds a row's input projections (gate k, unit j of batch row r).
    pub enum TaskInput<'a> {
        /// `xp[r·row + k·gate + j]`
        Projected { xp: &'a [f32], row: usize, gate: usize },
        /// Made here from a narrow input (`rnn::project_row`, in its order of operations):
        /// `b_ih[k·gate + j] + Σ_i x[r·width + i]·w[i·w_in + k·gate + j]` (no `b_ih`: from 0).
        Folded { x: &'a [f32], width: usize, w: &'a [f32], w_in: usize, gate: usize, b_ih: Option<&'a [f32]> },
    }

    impl TaskInput<'_> {
        /// Lanes `j..` (mask `m`) of gate k's projection of row r.
        ///
        /// # Safety
        /// The slices hold those lanes (`gates_task` checks).
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn lanes(&self, r: usize, k: usize, j: usize, m: __mmask16) -> __m512 {
            unsafe {
                match *self {
                    TaskInput::Projected { xp, row, gate } => load(xp, r * row + k * gate + j, m),
                    TaskInput::Folded { x, width, w, w_in, gate, b_ih } => {
                        let mut v = match b_ih {
                            Some(b) => load(b, k * gate + j, m),
                            None => _mm512_setzero_ps(),
                        };
                        for i in 0..width {
                            let wv = load(w, i * w_in + k * gate + j, m);
                            v = _mm512_add_ps(v, _mm512_mul_ps(splat(*x.get_unchecked(r * width + i)), wv));
                        }
                        v
                    }
                }
            }
        }

        /// Whether the slices hold `rows` rows of `gates` gates of `n` units.
        fn holds(&self, rows: usize, gates: usize, n: usize) -> bool {
            match *self {
                TaskInput::Projected { xp, row, gate } => xp.len() >= (rows - 1) * row + (gates - 1) * gate + n,
                TaskInput::Folded { x, width, w, w_in, gate, b_ih } => {
                    let span = (gates - 1) * gate + n;
                    x.len() >= rows * width
                        && (width == 0 || w.len() >= (width - 1) * w_in + span)
                        && b_ih.is_none_or(|b| b.len() >= span)
                }
            }
        }
    }

    /// Output rows that several tasks write, each its own units: `ptr[r·row + j]` for j < n
    /// belongs to this task (a strided view of a buffer of `len` values).
    #[derive(Clone, Copy)]
    pub struct Rows {
        pub ptr: *mut f32,
        pub len: usize,
        pub row: usize,
    }

    impl Rows {
        /// # Safety
        /// `r·row + off + 16` is within `len` where the mask `m` has lanes (`gates_task`
        /// checks), and these are this task's units.
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn store(&self, r: usize, off: usize, m: __mmask16, v: __m512) {
            unsafe {
                let p = self.ptr.add(r * self.row + off);
                if m == 0xffff {
                    _mm512_storeu_ps(p, v)
                } else {
                    _mm512_mask_storeu_ps(p, m, v)
                }
            }
        }
    }

    /// A task's gates, all its batch rows in one call (`rnn::forward_task`): row r's products
    /// `a[r·a_row + k·n + j]` (gate k, unit j), input projections (`input`), biases
    /// `bias[k·gate + j]`, and `prev[r·h.row + j]` (LSTM: `c_prev`; GRU: `h_prev`; VRNN: not
    /// read) → `c` (LSTM) and `h`, with the same row stride; the cached values (LSTM
    /// i, f, g, o; GRU r, z, n and `W_hn·h + b_hn`) into `cache` (`cache.row` per batch row,
    /// `gate` per gate) when there is one, else nowhere. The arithmetic of `rnn::project_row`
    /// and `rnn::{lstm,gru,vrnn}_units` in their order, with this module's `sigmoid` and
    /// `tanh`. One call per task, not per row: the ~20 constants are set up once, the slices
    /// checked once, and a folded input's projection is never stored.
    ///
    /// # Safety
    /// The CPU has AVX-512F. `c`, `h` and `cache` are valid for writes of this task's units
    /// (see `Rows`) and nobody else touches those while this runs; their lengths are checked.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gates_task(
        cell: Cell,
        rows: usize,
        n: usize,
        a: &[f32],
        a_row: usize,
        input: &TaskInput<'_>,
        bias: &[f32],
        gate: usize,
        prev: &[f32],
        c: Option<Rows>,
        h: Rows,
        cache: Option<Rows>,
    ) {
        if rows == 0 || n == 0 {
            return;
        }
        let (g, state_row) = (cell.gates(), h.row);
        let last = |row: usize| (rows - 1) * row;
        assert!(a.len() >= last(a_row) + g * n && bias.len() >= (g - 1) * gate + n && input.holds(rows, g, n));
        assert!(matches!(cell, Cell::Vrnn) || prev.len() >= last(state_row) + n);
        assert_eq!(c.is_some(), matches!(cell, Cell::Lstm), "gates_task: c is the LSTM's alone");
        for o in c.iter().chain([&h]) {
            assert!(o.row == state_row && o.len >= last(o.row) + n);
        }
        if let Some(o) = cache {
            assert!(cell.cache_width() > 0 && o.len >= last(o.row) + (cell.cache_width() - 1) * gate + n);
        }
        // SAFETY (loads and stores below): lanes of `m` from j on are within the checks above
        unsafe {
            // x + bias + a of gate k (`pre`'s order)
            let z = |r: usize, k: usize, j: usize, m| {
                _mm512_add_ps(
                    _mm512_add_ps(input.lanes(r, k, j, m), load(bias, k * gate + j, m)),
                    load(a, r * a_row + k * n + j, m),
                )
            };
            // lanes j.. of row r; a macro, not a closure, so that the whole-vector loop's
            // constant mask is folded into plain loads and stores (a closure called from two
            // places was not inlined)
            macro_rules! units {
                ($r:expr, $j:expr, $m:expr) => {{
                    let (r, j, m): (usize, usize, __mmask16) = ($r, $j, $m);
                    match cell {
                        Cell::Lstm => {
                            let (i, f, gg, o) = (
                                sigmoid(z(r, 0, j, m)),
                                sigmoid(z(r, 1, j, m)),
                                tanh(z(r, 2, j, m)),
                                sigmoid(z(r, 3, j, m)),
                            );
                            let cj =
                                _mm512_add_ps(_mm512_mul_ps(f, load(prev, r * state_row + j, m)), _mm512_mul_ps(i, gg));
                            c.unwrap_unchecked().store(r, j, m, cj);
                            h.store(r, j, m, _mm512_mul_ps(o, tanh(cj)));
                            if let Some(cc) = cache {
                                for (k, v) in [i, f, gg, o].into_iter().enumerate() {
                                    cc.store(r, k * gate + j, m, v);
                                }
                            }
                        }
                        Cell::Gru => {
                            let (rg, zg) = (sigmoid(z(r, 0, j, m)), sigmoid(z(r, 1, j, m)));
                            let rec = _mm512_add_ps(load(bias, 2 * gate + j, m), load(a, r * a_row + 2 * n + j, m));
                            let nn = tanh(_mm512_add_ps(input.lanes(r, 2, j, m), _mm512_mul_ps(rg, rec)));
                            let hp = load(prev, r * state_row + j, m);
                            let hj =
                                _mm512_add_ps(_mm512_mul_ps(_mm512_sub_ps(splat(1.0), zg), nn), _mm512_mul_ps(zg, hp));
                            h.store(r, j, m, hj);
                            if let Some(cc) = cache {
                                for (k, v) in [rg, zg, nn, rec].into_iter().enumerate() {
                                    cc.store(r, k * gate + j, m, v);
                                }
                            }
                        }
                        Cell::Vrnn => h.store(r, j, m, tanh(z(r, 0, j, m))),
                    }
                }};
            }
            let whole = n - n % 16;
            for r in 0..rows {
                for j in (0..whole).step_by(16) {
                    units!(r, j, 0xffff);
                }
                if whole < n {
                    units!(r, whole, lanes(whole, n));
                }
            }
        }
    }

    /// `dst[k·ds + u] = src[u·ss + k]` for `u < rows`, `k < cols`: a transposed copy, in 16x16
    /// tiles transposed in registers (four rounds of unpacks and lane shuffles), the edges
    /// element by element. For the forward's packed `W_hhᵀ` (`CpuBackend::packed`): the
    /// element-wise loop read 16 rows 1 KiB apart per 16 values written.
    ///
    /// # Safety
    /// `src` holds `(rows − 1)·ss + cols` values, `dst` `(cols − 1)·ds + rows` (checked).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn transpose(src: &[f32], ss: usize, rows: usize, cols: usize, dst: &mut [f32], ds: usize) {
        if rows == 0 || cols == 0 {
            return;
        }
        assert!(src.len() >= (rows - 1) * ss + cols && dst.len() >= (cols - 1) * ds + rows);
        let (r16, c16) = (rows - rows % 16, cols - cols % 16);
        let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr());
        for u0 in (0..r16).step_by(16) {
            for k0 in (0..c16).step_by(16) {
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, ri) in r.iter_mut().enumerate() {
                    *ri = _mm512_loadu_ps(sp.add((u0 + i) * ss + k0));
                }
                // per 128-bit lane: pairs of rows interleaved
                let mut t = [_mm512_setzero_ps(); 16];
                for i in 0..8 {
                    t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
                    t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
                }
                // r[4i + j], lane L: column 4L + j of rows 4i..4i+4
                let (lo, hi) = (
                    |a: __m512, b: __m512| {
                        _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
                    },
                    |a: __m512, b: __m512| {
                        _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
                    },
                );
                for i in 0..4 {
                    r[4 * i] = lo(t[4 * i], t[4 * i + 2]);
                    r[4 * i + 1] = hi(t[4 * i], t[4 * i + 2]);
                    r[4 * i + 2] = lo(t[4 * i + 1], t[4 * i + 3]);
                    r[4 * i + 3] = hi(t[4 * i + 1], t[4 * i + 3]);
                }
                // column 4L + j: lane L of r[j], r[4 + j], r[8 + j], r[12 + j]
                for j in 0..4 {
                    let x0 = _mm512_shuffle_f32x4::<0x44>(r[j], r[4 + j]);
                    let x1 = _mm512_shuffle_f32x4::<0xEE>(r[j], r[4 + j]);
                    let y0 = _mm512_shuffle_f32x4::<0x44>(r[8 + j], r[12 + j]);
                    let y1 = _mm512_shuffle_f32x4::<0xEE>(r[8 + j], r[12 + j]);
                    let out = [
                        _mm512_shuffle_f32x4::<0x88>(x0, y0),
                        _mm512_shuffle_f32x4::<0xDD>(x0, y0),
                        _mm512_shuffle_f32x4::<0x88>(x1, y1),
                        _mm512_shuffle_f32x4::<0xDD>(x1, y1),
                    ];
                    for (l, o) in out.into_iter().enumerate() {
                        _mm512_storeu_ps(dp.add((k0 + 4 * l + j) * ds + u0), o);
                    }
                }
            }
        }
        // the edges: columns past the last whole tile for every row, rows past it for the rest
        for u in 0..rows {
            let ks = if u < r16 { c16..cols } else { 0..cols };
            for k in ks {
                *dp.add(k * ds + u) = *sp.add(u * ss + k);
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        /// Runs `f` on 16 inputs at once, returning the 16 results.
        fn lanes16(f: unsafe fn(__m512) -> __m512, x: &[f32; 16]) -> [f32; 16] {
            let mut out = [0f32; 16];
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), f(_mm512_loadu_ps(x.as_ptr()))) };
            out
        }

        /// Worst relative error of `f` against `want` (f64) over `xs`, and the NaN check.
        fn worst(f: unsafe fn(__m512) -> __m512, want: fn(f64) -> f64, xs: &[f32]) -> f64 {
            let mut worst = 0f64;
            for ch in xs.chunks_exact(16) {
                let got = lanes16(f, ch.try_into().unwrap());
                for (x, g) in ch.iter().zip(got) {
                    let w = want(*x as f64);
                    assert!(g.is_finite(), "f({x}) = {g}");
                    // below 1e-30 the relative error means nothing (and sigmoid's far tail
                    // is clamped at e^-88.7 ≈ 3e-39)
                    if w.abs() > 1e-30 {
                        worst = worst.max((g as f64 - w).abs() / w.abs());
                    } else {
                        assert!((g as f64).abs() < 1e-30, "f({x}) = {g}, want {w}");
                    }
                }
            }
            worst
        }

        fn grid() -> Vec<f32> {
            // dense near 0, then out to ±100, and the extremes
            let mut xs: Vec<f32> = (-200_000..200_000).map(|i| i as f32 * 5e-5).collect();
            xs.extend((-100_000..100_000).map(|i| i as f32 * 1e-3));
            xs.extend([1e-30, -1e-30, 1e-8, -1e-8, 0.0, -0.0, 1e30, -1e30, f32::MAX, f32::MIN]);
            xs.extend([f32::INFINITY, f32::NEG_INFINITY]);
            while !xs.len().is_multiple_of(16) {
                xs.push(0.5);
            }
            xs
        }

        #[test]
        fn transpose_matches_a_plain_loop() {
            if !available() {
                eprintln!("no AVX-512F on this CPU: the f32 kernels are not used here");
                return;
            }
            let mut seed = 0x9e37_79b9_7f4a_7c15u64;
            for (rows, cols, ss, ds) in [
                (64, 256, 256, 64),
                (16, 16, 16, 16),
                (37, 45, 50, 41),
                (5, 3, 3, 5),
                (48, 17, 17, 48),
                (32, 64, 256, 40),
            ] {
                let src: Vec<f32> = (0..(rows - 1) * ss + cols)
                    .map(|_| {
                        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        (seed >> 40) as f32 - 8e6
                    })
                    .collect();
                // poisoned: an element left unwritten stays NaN, one written outside stays NaN too
                let mut dst = vec![f32::NAN; (cols - 1) * ds + rows];
                unsafe { transpose(&src, ss, rows, cols, &mut dst, ds) };
                for k in 0..cols {
                    for u in 0..ds.min(dst.len() - k * ds) {
                        let got = dst[k * ds + u];
                        if u < rows {
                            assert_eq!(got.to_bits(), src[u * ss + k].to_bits(), "{rows}x{cols}: [{k}][{u}]");
                        } else {
                            assert!(got.is_nan(), "{rows}x{cols}: [{k}][{u}] written outside the copy");
                        }
                    }
                }
            }
        }

        #[test]
        fn activations_are_accurate() {
            if !available() {
                eprintln!("no AVX-512F on this CPU: the f32 kernels are not used here");
                return;
            }
            let xs = grid();
            let sig = worst(sigmoid, |x| 1.0 / (1.0 + (-x).exp()), &xs);
            let th = worst(tanh, f64::tanh, &xs);
            let ex: Vec<f32> = xs.iter().map(|x| x.clamp(-80.0, 80.0)).collect();
            let e = worst(exp, f64::exp, &ex);
            eprintln!("worst relative errors: sigmoid {sig:.2e}, tanh {th:.2e}, exp {e:.2e}");
            assert!(sig < 2e-7 && th < 4e-7 && e < 2e-7, "sigmoid {sig:.2e}, tanh {th:.2e}, exp {e:.2e}");
            for f in [sigmoid as unsafe fn(__m512) -> __m512, tanh, exp] {
                let got = lanes16(f, &[f32::NAN; 16]);
                assert!(got.iter().all(|g| g.is_nan()), "NaN must pass: {got:?}");
            }
        }
    }
}
