//! Hand-vectorised f32 gate loops for CPUs with AVX-512 or with AVX2 + FMA, one generic body
//! over `Lanes` (16 or 8 lanes): the recurrent forward's activations in about half the
//! instructions of the portable loops (`rnn::lstm_units` and its siblings, which stay the
//! reference and run everywhere else, f64 included), a step task's rows in one call
//! (`gates_task`). Also the transposed copy that the forward's packed weights are made with
//! (`transpose`, AVX-512).
//!
//! What makes them cheaper than the auto-vectorised loops: one call per task (constants set up
//! and slices checked once), and on AVX-512 2ⁿ by `vscalefps` and n by `vrndscaleps` (no
//! integer round trip), the sigmoids' division as a 14-bit reciprocal and one Newton step;
//! tanh as one rational function (no second branch near 0) on both. Accuracy, checked below
//! against f64 for each ISA: relative error within 1.5e-7 for sigmoid and 3.1e-7 for tanh
//! (about 2.5 ulp; the portable tanh: 1.2e-7 absolute); NaN passes. Every lane does the same
//! operations, so a unit's result does not depend on where a task's block starts (the plans'
//! bit-identity holds on each ISA; the two ISAs round differently).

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

#[cfg(target_arch = "x86_64")]
pub(super) use x86::*;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::backend::Cell;

    /// The vector operations of the gate kernels, 16 lanes wide (`Avx512`) or 8 (`Avx2`, with
    /// FMA, for CPUs without AVX-512). Each is one instruction or a short fixed sequence,
    /// always inlined into a kernel compiled for its ISA (`gates_task`), so that the kernels
    /// and activations below are written once for both.
    pub trait Lanes: Copy {
        type V: Copy;
        /// The lanes of a row's tail (`None` in `load` and `store`: every lane)
        type M: Copy;
        const N: usize;
        /// `exp`'s input is clamped to `[EXP_LO, EXP_HI]`
        const EXP_LO: f32;
        const EXP_HI: f32;
        unsafe fn splat(x: f32) -> Self::V;
        unsafe fn zero() -> Self::V;
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
        /// a·b + c, rounded once
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// c − a·b, rounded once
        unsafe fn fnmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// `min(a, b)`, `b` where either is NaN (so `min(bound, x)` passes a NaN x on)
        unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
        /// to the nearest integer, ties to even
        unsafe fn round(x: Self::V) -> Self::V;
        /// p·2ⁿ for integral n within `exp`'s range
        unsafe fn scale2(p: Self::V, n: Self::V) -> Self::V;
        /// 1/d
        unsafe fn recip(d: Self::V) -> Self::V;
        /// the first `k` lanes, `0 < k < N`
        unsafe fn tail(k: usize) -> Self::M;
        /// # Safety
        /// `p` is valid for reads of the lanes of `m`.
        unsafe fn load(p: *const f32, m: Option<Self::M>) -> Self::V;
        /// # Safety
        /// `p` is valid for writes of the lanes of `m`.
        unsafe fn store(p: *mut f32, m: Option<Self::M>, v: Self::V);
    }

    /// `Lanes`' one-instruction methods, each the intrinsic named for it.
    macro_rules! lane_ops {
        ($v:ty: splat = $splat:ident, zero = $zero:ident, add = $add:ident, sub = $sub:ident,
            mul = $mul:ident, fmadd = $fmadd:ident, fnmadd = $fnmadd:ident, min = $min:ident,
            max = $max:ident, div = $div:ident) => {
            #[inline(always)]
            unsafe fn splat(x: f32) -> $v {
                $splat(x)
            }
            #[inline(always)]
            unsafe fn zero() -> $v {
                $zero()
            }
            lane_ops!(@2 $v: add $add, sub $sub, mul $mul, min $min, max $max, div $div);
            #[inline(always)]
            unsafe fn fmadd(a: $v, b: $v, c: $v) -> $v {
                $fmadd(a, b, c)
            }
            #[inline(always)]
            unsafe fn fnmadd(a: $v, b: $v, c: $v) -> $v {
                $fnmadd(a, b, c)
            }
        };
        (@2 $v:ty: $($name:ident $f:ident),*) => {
            $(
                #[inline(always)]
                unsafe fn $name(a: $v, b: $v) -> $v {
                    $f(a, b)
                }
            )*
        };
    }

    /// AVX-512F: 2ⁿ by `vscalefps` and n by `vrndscaleps` (no integer round trip), the
    /// reciprocal as a 14-bit estimate and one Newton step.
    #[derive(Clone, Copy)]
    pub struct Avx512;

    impl Lanes for Avx512 {
        type V = __m512;
        type M = __mmask16;
        const N: usize = 16;
        // e^88.7 is below f32::MAX, and `vscalefps` makes e^-104 a subnormal
        const EXP_LO: f32 = -104.0;
        const EXP_HI: f32 = 88.7;
        lane_ops!(__m512: splat = _mm512_set1_ps, zero = _mm512_setzero_ps, add = _mm512_add_ps, sub = _mm512_sub_ps,
            mul = _mm512_mul_ps, fmadd = _mm512_fmadd_ps, fnmadd = _mm512_fnmadd_ps, min = _mm512_min_ps,
            max = _mm512_max_ps, div = _mm512_div_ps);
        #[inline(always)]
        unsafe fn round(x: __m512) -> __m512 {
            _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x)
        }
        #[inline(always)]
        unsafe fn scale2(p: __m512, n: __m512) -> __m512 {
            _mm512_scalef_ps(p, n)
        }
        /// `vrcp14ps` (relative error < 2⁻¹⁴) and one Newton step (error about 2⁻²⁸ before
        /// rounding), three instructions that pipeline where a division holds the divider ~10
        /// cycles.
        #[inline(always)]
        unsafe fn recip(d: __m512) -> __m512 {
            let r0 = _mm512_rcp14_ps(d);
            _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(d, r0, _mm512_set1_ps(1.0)), r0)
        }
        #[inline(always)]
        unsafe fn tail(k: usize) -> __mmask16 {
            (1u16 << k) - 1
        }
        // plain loads and stores for whole vectors (the masked forms cost more: the LSTM gates
        // with every load and store masked ran 1.15x as long in an L1-resident microbenchmark
        // on Zen 5)
        #[inline(always)]
        unsafe fn load(p: *const f32, m: Option<__mmask16>) -> __m512 {
            match m {
                None => _mm512_loadu_ps(p),
                Some(m) => _mm512_maskz_loadu_ps(m, p),
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, m: Option<__mmask16>, v: __m512) {
            match m {
                None => _mm512_storeu_ps(p, v),
                Some(m) => _mm512_mask_storeu_ps(p, m, v),
            }
        }
    }

    /// AVX2 + FMA: 2ⁿ built in the exponent bits (so `exp` is clamped to the normal range), and
    /// true divisions (a 12-bit `vrcpps` and one Newton step would leave about 1.3e-7 of
    /// relative error in the sigmoids; a 256-bit division is cheap on these CPUs).
    #[derive(Clone, Copy)]
    pub struct Avx2;

    impl Lanes for Avx2 {
        type V = __m256;
        type M = __m256i;
        const N: usize = 8;
        // n = round(u·log₂e) stays within [-126, 127]: 2ⁿ is a normal f32
        const EXP_LO: f32 = -87.3;
        const EXP_HI: f32 = 88.3;
        lane_ops!(__m256: splat = _mm256_set1_ps, zero = _mm256_setzero_ps, add = _mm256_add_ps, sub = _mm256_sub_ps,
            mul = _mm256_mul_ps, fmadd = _mm256_fmadd_ps, fnmadd = _mm256_fnmadd_ps, min = _mm256_min_ps,
            max = _mm256_max_ps, div = _mm256_div_ps);
        #[inline(always)]
        unsafe fn round(x: __m256) -> __m256 {
            _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x)
        }
        #[inline(always)]
        unsafe fn scale2(p: __m256, n: __m256) -> __m256 {
            let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
            _mm256_mul_ps(p, _mm256_castsi256_ps(bits))
        }
        #[inline(always)]
        unsafe fn recip(d: __m256) -> __m256 {
            _mm256_div_ps(_mm256_set1_ps(1.0), d)
        }
        #[inline(always)]
        unsafe fn tail(k: usize) -> __m256i {
            const ONES: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
            _mm256_loadu_si256(ONES[8 - k..].as_ptr().cast())
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, m: Option<__m256i>) -> __m256 {
            match m {
                None => _mm256_loadu_ps(p),
                Some(m) => _mm256_maskload_ps(p, m),
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, m: Option<__m256i>, v: __m256) {
            match m {
                None => _mm256_storeu_ps(p, v),
                Some(m) => _mm256_maskstore_ps(p, m, v),
            }
        }
    }

    /// The activations, for either ISA, on `K` vectors at once: each step of the arithmetic
    /// runs across all `K` before the next, so that `K` independent dependency chains are in
    /// flight. One vector's chain (exp, division, the cell state, tanh) is ~100 cycles of
    /// latency for ~35 of work, and the out-of-order window did not reach the next vector's.
    /// `gates` takes 4 at a time: on a Zen 3 (AVX2) the LSTM gates of a task with its data in
    /// L1 went from 30-33 to 20-22 ns per 8 units (2 and 8 at a time: 22-28; `bench kernels`
    /// times them all). Inside an update, where loads and stores bound them too, their share
    /// of the fidelity-size RDPG update fell from 8.5 to 7.2 % and of the paper-size RSAC
    /// update not at all (session 21). Every lane does the same operations as with `K = 1`, so
    /// results do not depend on `K` (bit for bit).
    mod act {
        use super::Lanes;

        /// e^u: u = n·ln2 + r (ln2 in two parts, |r| ≤ ln2/2), a degree-6 polynomial for e^r
        /// (relative error 2e-8 before rounding), scaled by 2ⁿ. u is clamped to
        /// `[L::EXP_LO, L::EXP_HI]`; NaN passes.
        #[inline(always)]
        pub unsafe fn exp<L: Lanes, const K: usize>(u: [L::V; K]) -> [L::V; K] {
            let (mut n, mut r, mut p) = ([L::zero(); K], [L::zero(); K], [L::splat(1.394_858_1e-3); K]);
            for q in 0..K {
                let u = L::max(L::splat(L::EXP_LO), L::min(L::splat(L::EXP_HI), u[q]));
                n[q] = L::round(L::mul(u, L::splat(std::f32::consts::LOG2_E)));
                r[q] = L::fnmadd(n[q], L::splat(-2.121_944_4e-4), L::fnmadd(n[q], L::splat(0.693_359_4), u));
            }
            for c in [8.375_129e-3, 4.166_621_7e-2, 0.166_664_15, 0.5, 1.0, 1.0] {
                for q in 0..K {
                    p[q] = L::fmadd(p[q], r[q], L::splat(c));
                }
            }
            for q in 0..K {
                p[q] = L::scale2(p[q], n[q]);
            }
            p
        }

        #[inline(always)]
        pub unsafe fn sigmoid<L: Lanes, const K: usize>(z: [L::V; K]) -> [L::V; K] {
            let mut e = [L::zero(); K];
            for q in 0..K {
                e[q] = L::sub(L::zero(), z[q]);
            }
            let mut e = exp::<L, K>(e);
            for v in e.iter_mut() {
                *v = L::recip(L::add(L::splat(1.0), *v));
            }
            e
        }

        /// tanh as the odd degree-13 / even degree-6 rational function of Eigen's `ptanh_float`,
        /// on x clamped to ±7.905 (where it reaches 1 in f32): relative error about 2.5 ulp on the
        /// whole line, near 0 included (3.1e-7 at worst), with one division.
        #[inline(always)]
        pub unsafe fn tanh<L: Lanes, const K: usize>(x: [L::V; K]) -> [L::V; K] {
            let (mut xs, mut x2) = ([L::zero(); K], [L::zero(); K]);
            let (mut p, mut q2) = ([L::splat(-2.760_768_5e-16); K], [L::splat(1.198_258_4e-6); K]);
            for q in 0..K {
                xs[q] = L::max(L::splat(-7.905_311), L::min(L::splat(7.905_311), x[q]));
                x2[q] = L::mul(xs[q], xs[q]);
            }
            for c in [2.000_188e-13, -8.604_672e-11, 5.122_297e-8, 1.485_722_4e-5, 6.372_619_3e-4, 4.893_524_6e-3] {
                for q in 0..K {
                    p[q] = L::fmadd(x2[q], p[q], L::splat(c));
                }
            }
            for c in [1.185_347_1e-4, 2.268_434_6e-3, 4.893_525e-3] {
                for q in 0..K {
                    q2[q] = L::fmadd(x2[q], q2[q], L::splat(c));
                }
            }
            for q in 0..K {
                p[q] = L::div(L::mul(xs[q], p[q]), q2[q]);
            }
            p
        }
    }

    /// Which gate kernel this CPU runs: `Isa::detect` (AVX-512F, else AVX2 + FMA).
    pub use crate::backend::scalar::Isa;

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
        #[inline(always)]
        unsafe fn lanes<L: Lanes>(&self, r: usize, k: usize, j: usize, m: Option<L::M>) -> L::V {
            unsafe {
                match *self {
                    TaskInput::Projected { xp, row, gate } => L::load(xp.as_ptr().add(r * row + k * gate + j), m),
                    TaskInput::Folded { x, width, w, w_in, gate, b_ih } => {
                        let mut v = match b_ih {
                            Some(b) => L::load(b.as_ptr().add(k * gate + j), m),
                            None => L::zero(),
                        };
                        for i in 0..width {
                            let wv = L::load(w.as_ptr().add(i * w_in + k * gate + j), m);
                            v = L::add(v, L::mul(L::splat(*x.get_unchecked(r * width + i)), wv));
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
        /// `r·row + off` and the lanes of `m` after it are within `len` (`gates_task`
        /// checks), and these are this task's units.
        #[inline(always)]
        unsafe fn store<L: Lanes>(&self, r: usize, off: usize, m: Option<L::M>, v: L::V) {
            unsafe { L::store(self.ptr.add(r * self.row + off), m, v) }
        }
    }

    /// How many whole vectors `gates` runs through the activations at once (`act`): 4 was the
    /// fastest of 1, 2, 4 and 8 on a Zen 3 (AVX2); `bench kernels` times each on the machine.
    pub const GATE_GROUP: usize = 4;

    /// A task's gates, all its batch rows in one call (`rnn::forward_task`), with the kernel
    /// of `isa` (which the CPU must have): row r's products `a[r·a_row + k·n + j]` (gate k,
    /// unit j), input projections (`input`), biases `bias[k·gate + j]`, and `prev[r·h.row + j]`
    /// (LSTM: `c_prev`; GRU: `h_prev`; VRNN: not read) → `c` (LSTM) and `h`, with the same row
    /// stride; the cached values (LSTM i, f, g, o; GRU r, z, n and `W_hn·h + b_hn`) into
    /// `cache` (`cache.row` per batch row, `gate` per gate) when there is one, else nowhere.
    /// The arithmetic of `rnn::project_row` and `rnn::{lstm,gru,vrnn}_units` in their order,
    /// with `act`'s `sigmoid` and `tanh`. One call per task, not per row: the ~20 constants
    /// are set up once, the slices checked once, and a folded input's projection is never
    /// stored. The activations take `G` whole vectors at a time (the steps: `GATE_GROUP`).
    ///
    /// # Safety
    /// The CPU has `isa`. `c`, `h` and `cache` are valid for writes of this task's units
    /// (see `Rows`) and nobody else touches those while this runs; their lengths are checked.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gates_task<const G: usize>(
        isa: Isa,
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
        #[target_feature(enable = "avx512f")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx512<const G: usize>(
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
            unsafe { gates::<Avx512, G>(cell, rows, n, a, a_row, input, bias, gate, prev, c, h, cache) }
        }
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx2<const G: usize>(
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
            unsafe { gates::<Avx2, G>(cell, rows, n, a, a_row, input, bias, gate, prev, c, h, cache) }
        }
        // SAFETY: the caller vouches for the CPU; the shapes are checked above
        unsafe {
            match isa {
                Isa::Avx512 => avx512::<G>(cell, rows, n, a, a_row, input, bias, gate, prev, c, h, cache),
                Isa::Avx2 => avx2::<G>(cell, rows, n, a, a_row, input, bias, gate, prev, c, h, cache),
            }
        }
    }

    /// `gates_task`'s body for one ISA (inlined into the entry compiled for it).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn gates<L: Lanes, const G: usize>(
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
        let state_row = h.row;
        use act::{sigmoid, tanh};
        // SAFETY (loads and stores below): lanes of `m` from j on are within `gates_task`'s checks
        unsafe {
            // Macros, not closures: a closure here has no target features of its own (this
            // function is only inlined into ones that have them), so its intrinsics would stay
            // calls; and a closure called from two places was not inlined, where the
            // whole-vector loop's `None` mask must fold into plain loads and stores.
            macro_rules! ld {
                ($s:expr, $i:expr, $m:expr) => {
                    L::load($s.as_ptr().add($i), $m)
                };
            }
            // x + bias + a of gate k (`pre`'s order) at each of the group's `(row, unit)`s
            macro_rules! z {
                ($kk:expr, $at:expr, $k:expr, $m:expr) => {{
                    let (k, m): (usize, Option<L::M>) = ($k, $m);
                    let mut v = [L::zero(); $kk];
                    for (q, &(r, j)) in $at.iter().enumerate() {
                        v[q] = L::add(
                            L::add(input.lanes::<L>(r, k, j, m), ld!(bias, k * gate + j, m)),
                            ld!(a, r * a_row + k * n + j, m),
                        );
                    }
                    v
                }};
            }
            // a group of `$kk` vectors, lanes j.. of row r each: `at: [(r, j); $kk]`
            macro_rules! units {
                ($kk:expr, $at:expr, $m:expr) => {{
                    let (at, m): ([(usize, usize); $kk], Option<L::M>) = ($at, $m);
                    match cell {
                        Cell::Lstm => {
                            let i = sigmoid::<L, $kk>(z!($kk, at, 0, m));
                            let f = sigmoid::<L, $kk>(z!($kk, at, 1, m));
                            let gg = tanh::<L, $kk>(z!($kk, at, 2, m));
                            let o = sigmoid::<L, $kk>(z!($kk, at, 3, m));
                            let mut cj = [L::zero(); $kk];
                            for (q, &(r, j)) in at.iter().enumerate() {
                                cj[q] = L::add(L::mul(f[q], ld!(prev, r * state_row + j, m)), L::mul(i[q], gg[q]));
                                c.unwrap_unchecked().store::<L>(r, j, m, cj[q]);
                            }
                            let tc = tanh::<L, $kk>(cj);
                            for (q, &(r, j)) in at.iter().enumerate() {
                                h.store::<L>(r, j, m, L::mul(o[q], tc[q]));
                                if let Some(cc) = cache {
                                    for (k, v) in [i[q], f[q], gg[q], o[q]].into_iter().enumerate() {
                                        cc.store::<L>(r, k * gate + j, m, v);
                                    }
                                }
                            }
                        }
                        Cell::Gru => {
                            let rg = sigmoid::<L, $kk>(z!($kk, at, 0, m));
                            let zg = sigmoid::<L, $kk>(z!($kk, at, 1, m));
                            let (mut rec, mut pre) = ([L::zero(); $kk], [L::zero(); $kk]);
                            for (q, &(r, j)) in at.iter().enumerate() {
                                rec[q] = L::add(ld!(bias, 2 * gate + j, m), ld!(a, r * a_row + 2 * n + j, m));
                                pre[q] = L::add(input.lanes::<L>(r, 2, j, m), L::mul(rg[q], rec[q]));
                            }
                            let nn = tanh::<L, $kk>(pre);
                            for (q, &(r, j)) in at.iter().enumerate() {
                                let hp = ld!(prev, r * state_row + j, m);
                                let hj = L::add(L::mul(L::sub(L::splat(1.0), zg[q]), nn[q]), L::mul(zg[q], hp));
                                h.store::<L>(r, j, m, hj);
                                if let Some(cc) = cache {
                                    for (k, v) in [rg[q], zg[q], nn[q], rec[q]].into_iter().enumerate() {
                                        cc.store::<L>(r, k * gate + j, m, v);
                                    }
                                }
                            }
                        }
                        Cell::Vrnn => {
                            let t = tanh::<L, $kk>(z!($kk, at, 0, m));
                            for (q, &(r, j)) in at.iter().enumerate() {
                                h.store::<L>(r, j, m, t[q]);
                            }
                        }
                    }
                }};
            }
            // the whole vectors of every row, G at a time (row-major, a group may span rows),
            // the rest one by one; then each row's masked tail
            let whole = n - n % L::N;
            let next = |(r, j): (usize, usize)| if j + L::N < whole { (r, j + L::N) } else { (r + 1, 0) };
            let (mut at, mut left) = ((0, 0), rows * (whole / L::N));
            while left >= G {
                let mut group = [at; G];
                for q in 1..G {
                    group[q] = next(group[q - 1]);
                }
                units!(G, group, None);
                at = next(group[G - 1]);
                left -= G;
            }
            while left > 0 {
                units!(1, [at], None);
                at = next(at);
                left -= 1;
            }
            if whole < n {
                let m = L::tail(n - whole);
                for r in 0..rows {
                    units!(1, [(r, whole)], Some(m));
                }
            }
        }
    }

    /// The LSTM gates of one step task (10 batch rows of `n` units, the BPTT cache written or
    /// not), its data in L1, on `isa` with `group` vectors at a time (1, 2, 4 or 8): ns per
    /// unit over `calls` calls. For `bench kernels`.
    pub fn lstm_gates_ns(isa: Isa, group: usize, n: usize, with_cache: bool, calls: usize) -> f64 {
        assert!(Isa::all().any(|i| i == isa), "this CPU lacks {isa:?}");
        let (rows, h) = (10, n);
        let gh = 4 * h;
        let (a, xp, bias) = (vec![0.1f32; rows * gh], vec![0.2f32; rows * gh], vec![0.01f32; gh]);
        let prev = vec![0.3f32; rows * h];
        let (mut c, mut hh, mut cache) = (vec![0f32; rows * h], vec![0f32; rows * h], vec![0f32; rows * gh]);
        let t = std::time::Instant::now();
        for _ in 0..calls {
            let input = TaskInput::Projected { xp: &xp, row: gh, gate: h };
            let (cr, hr) = (
                Rows { ptr: c.as_mut_ptr(), len: c.len(), row: h },
                Rows { ptr: hh.as_mut_ptr(), len: hh.len(), row: h },
            );
            let kr = with_cache.then_some(Rows { ptr: cache.as_mut_ptr(), len: cache.len(), row: gh });
            // SAFETY: the CPU has `isa` (asserted); the buffers hold every row and unit
            macro_rules! run {
                ($g:literal) => {
                    unsafe {
                        gates_task::<$g>(isa, Cell::Lstm, rows, n, &a, 4 * n, &input, &bias, h, &prev, Some(cr), hr, kr)
                    }
                };
            }
            match group {
                1 => run!(1),
                2 => run!(2),
                4 => run!(4),
                8 => run!(8),
                _ => panic!("lstm_gates_ns: group {group} is not 1, 2, 4 or 8"),
            }
        }
        std::hint::black_box((&c, &hh, &cache));
        t.elapsed().as_secs_f64() / (calls * rows * n) as f64 * 1e9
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

        /// Activation `which` (0: exp, 1: sigmoid, 2: tanh) of `L` on `x`, `L::N` lanes at a time.
        ///
        /// # Safety
        /// The CPU has `L`'s ISA.
        unsafe fn apply<L: Lanes>(which: usize, x: &[f32]) -> Vec<f32> {
            let mut out = vec![0f32; x.len()];
            for (xs, os) in x.chunks_exact(L::N).zip(out.chunks_exact_mut(L::N)) {
                unsafe {
                    let v = L::load(xs.as_ptr(), None);
                    let y = match which {
                        0 => act::exp::<L, 1>([v])[0],
                        1 => act::sigmoid::<L, 1>([v])[0],
                        _ => act::tanh::<L, 1>([v])[0],
                    };
                    L::store(os.as_mut_ptr(), None, y);
                }
            }
            out
        }

        /// Worst relative error of `got` against `want` (f64) over `xs`, and the NaN check.
        fn worst(got: &[f32], want: fn(f64) -> f64, xs: &[f32]) -> f64 {
            let mut worst = 0f64;
            for (x, &g) in xs.iter().zip(got) {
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
            if Isa::detect() != Some(Isa::Avx512) {
                eprintln!("no AVX-512F on this CPU: the transpose is not used here");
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
            let xs = grid();
            let ex: Vec<f32> = xs.iter().map(|x| x.clamp(-80.0, 80.0)).collect();
            let isas: Vec<Isa> = Isa::all().collect();
            if isas.is_empty() {
                eprintln!("neither AVX-512F nor AVX2 + FMA on this CPU: the f32 kernels are not used here");
            }
            for isa in isas {
                // SAFETY: the CPU has `isa`
                let run = |which: usize, x: &[f32]| unsafe {
                    match isa {
                        Isa::Avx512 => apply::<Avx512>(which, x),
                        Isa::Avx2 => apply::<Avx2>(which, x),
                    }
                };
                let sig = worst(&run(1, &xs), |x| 1.0 / (1.0 + (-x).exp()), &xs);
                let th = worst(&run(2, &xs), f64::tanh, &xs);
                let e = worst(&run(0, &ex), f64::exp, &ex);
                eprintln!("{isa:?}: worst relative errors: sigmoid {sig:.2e}, tanh {th:.2e}, exp {e:.2e}");
                assert!(sig < 2e-7 && th < 4e-7 && e < 2e-7, "{isa:?}: sigmoid {sig:.2e}, tanh {th:.2e}, exp {e:.2e}");
                for which in 0..3 {
                    let got = run(which, &[f32::NAN; 16]);
                    assert!(got.iter().all(|g| g.is_nan()), "{isa:?}: NaN must pass through {which}: {got:?}");
                }
            }
        }
    }
}
