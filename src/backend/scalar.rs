//! The element types the CPU backend is generic over (f32 for speed, f64 for gradient checks).

use std::fmt::{Debug, Display};
use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

pub trait Scalar:
    Copy
    + Default
    + Debug
    + Display
    + PartialOrd
    + Send
    + Sync
    + bytemuck::Pod
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    const NAME: &'static str;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn tanh(self) -> Self;
    fn sqrt(self) -> Self;
    fn is_nan(self) -> bool;
    fn max(self, o: Self) -> Self;
    fn min(self, o: Self) -> Self;
    /// NaN-propagating ReLU (`f32::max` would turn NaN into 0 and hide a divergence).
    fn relu(self) -> Self {
        if self > Self::ZERO || self.is_nan() {
            self
        } else {
            Self::ZERO
        }
    }
    /// `exp` for activations: f64 uses the exact libm value (the reference); f32 a branch-free
    /// polynomial that vectorises (≤ 2 ulp on [-87, 88], NaN passes, saturates beyond).
    fn act_exp(self) -> Self;
    /// `tanh` for activations (f32: from `act_exp`, absolute error ≤ 1.2e-7).
    fn act_tanh(self) -> Self;
    #[inline(always)]
    fn sigmoid(self) -> Self {
        Self::ONE / (Self::ONE + (-self).act_exp())
    }
    /// `act_exp`, `act_tanh` and `sigmoid` with, if `FMA`, their f32 polynomials in fused
    /// multiply-adds (f64 is exact either way): about 30 % faster, as accurate, other rounding.
    /// Only for code compiled with FMA (elsewhere each one is a libm call): the recurrent gate
    /// loops' AVX2 and AVX-512 copies.
    fn act_exp_in<const FMA: bool>(self) -> Self;
    fn act_tanh_in<const FMA: bool>(self) -> Self;
    #[inline(always)]
    fn sigmoid_in<const FMA: bool>(self) -> Self {
        Self::ONE / (Self::ONE + (-self).act_exp_in::<FMA>())
    }
    /// Width of the column strips the recurrent steps' weight panels are packed in
    /// (`step_product`): f32 on a CPU with AVX2 + FMA and no AVX-512 16, the width of gemm's
    /// widest AVX2 microkernel, so that each microkernel call streams one contiguous strip;
    /// on AVX-512 64 (`GEMM_COLS`: a panel is one strip, already one run of whole cache lines
    /// per `k` for its 64-unit calls); f64 16.
    fn step_strip() -> usize;
    /// A recurrent step's product: `C[i·ldc + j] = Σ_l A[i·lda + l]·P(l, j)` for `i < m`,
    /// `j < n`, `l < k`, with `P` a packed panel of `n ≤ 64` columns in strips of `strip`
    /// columns: columns `s0..s0 + w` (`w = min(strip, n − s0)`) are a `[k][w]` matrix at
    /// `P[s0·k..]`, so `P(l, j) = P[s0·k + l·w + j − s0]` (`strip ≥ n`: one `[k][n]` matrix).
    /// The same arithmetic as `gemm_raw` on the unpacked `[k][n]` matrix (bit for bit); f32 on
    /// AVX-512 or AVX2 calls gemm's microkernels directly, which spares the crate's per-call
    /// dispatch, planning and allocations (the steps make ~50 000 of these calls per RSAC
    /// update; 5 % off the products, session 10).
    ///
    /// # Safety
    /// As `gemm_raw`: every addressed element exists, C overlaps neither A nor P. `strip` is a
    /// multiple of 8.
    #[allow(clippy::too_many_arguments)]
    unsafe fn step_product(
        m: usize,
        k: usize,
        n: usize,
        a: *const Self,
        lda: usize,
        p: *const Self,
        strip: usize,
        c: *mut Self,
        ldc: usize,
    );
    /// `C = alpha·A·B + beta·C` with arbitrary strides (row-major `m×k` times `k×n`).
    ///
    /// # Safety
    /// A, B and C must hold every element their shapes and strides address; C must not
    /// overlap A or B.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );
}

macro_rules! impl_scalar {
    ($t:ty, $name:expr, $exp:path, $tanh:path, $exp_in:ident, $tanh_in:ident, $step:ident, $strip:ident) => {
        impl Scalar for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const NAME: &'static str = $name;
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            fn to_f64(self) -> f64 {
                self as f64
            }
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            #[inline(always)]
            fn act_exp(self) -> Self {
                $exp(self)
            }
            #[inline(always)]
            fn act_tanh(self) -> Self {
                $tanh(self)
            }
            #[inline(always)]
            fn act_exp_in<const FMA: bool>(self) -> Self {
                $exp_in::<FMA>(self)
            }
            #[inline(always)]
            fn act_tanh_in<const FMA: bool>(self) -> Self {
                $tanh_in::<FMA>(self)
            }
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            fn is_nan(self) -> bool {
                <$t>::is_nan(self)
            }
            fn max(self, o: Self) -> Self {
                <$t>::max(self, o)
            }
            fn min(self, o: Self) -> Self {
                <$t>::min(self, o)
            }
            fn step_strip() -> usize {
                $strip()
            }
            unsafe fn step_product(
                m: usize,
                k: usize,
                n: usize,
                a: *const Self,
                lda: usize,
                p: *const Self,
                strip: usize,
                c: *mut Self,
                ldc: usize,
            ) {
                $step(m, k, n, a, lda, p, strip, c, ldc)
            }
            unsafe fn gemm_raw(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: *const Self,
                rsa: isize,
                csa: isize,
                b: *const Self,
                rsb: isize,
                csb: isize,
                beta: Self,
                c: *mut Self,
                rsc: isize,
                csc: isize,
            ) {
                // gemm computes dst = alpha·dst + beta·lhs·rhs (column stride first).
                let par =
                    if products_threaded(m, n, k) { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
                let read_dst = beta != 0.0;
                gemm::gemm(
                    m, n, k, c, csc, rsc, read_dst, a, csa, rsa, b, csb, rsb, beta, alpha, false, false, false, par,
                )
            }
        }
    };
}

thread_local! {
    /// Set by [`serial_products`]: this thread's products stay on it.
    static SERIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every product it starts on this thread kept on this thread (`gemm_raw` does
/// not split them over the pool): for callers that already give each thread its own products.
pub fn serial_products<R>(f: impl FnOnce() -> R) -> R {
    let was = SERIAL.replace(true);
    let r = f();
    SERIAL.set(was);
    r
}

/// Whether `gemm_raw` splits an m x n x k product over the pool's threads (`gemm_threaded`,
/// outside `serial_products`).
pub fn products_threaded(m: usize, n: usize, k: usize) -> bool {
    gemm_threaded(m, n, k) && !SERIAL.get()
}

/// Whether one product runs on the pool's threads: from 64 rows and 16M multiply-adds (about
/// 0.1 ms on one core). Smaller ones lose to the threads' wake-up and synchronisation, on a busy
/// machine by far (the CI learning test's RSAC update, MLPs 64x64: 48 ms on one thread, 59 ms
/// on two with the threshold at 2M). The threads split the output, never the sums, so results
/// do not depend on this.
pub fn gemm_threaded(m: usize, n: usize, k: usize) -> bool {
    m >= 64 && m * n * k >= 1 << 24
}

impl_scalar!(f32, "f32", fast_exp_f32, fast_tanh_f32, exp_f32, tanh_f32, step_product_f32, step_strip_f32);
impl_scalar!(f64, "f64", f64::exp, f64::tanh, exact_exp, exact_tanh, step_product_gemm, step_strip_f64);

/// `Scalar::step_strip` for f64: strips of 16 like f32 on AVX2, so that the gradient checks
/// (f64) run the strip layout on every machine, also where f32 packs whole panels (AVX-512).
fn step_strip_f64() -> usize {
    16
}

/// `Scalar::step_strip` for f32: the widest ISA's microkernel width (`Isa::strip`).
fn step_strip_f32() -> usize {
    Isa::detect().map_or(64, Isa::strip)
}

/// `Scalar::step_product` through `gemm_raw`, one call per strip.
#[allow(clippy::too_many_arguments)]
unsafe fn step_product_gemm<T: Scalar>(
    m: usize,
    k: usize,
    n: usize,
    a: *const T,
    lda: usize,
    p: *const T,
    strip: usize,
    c: *mut T,
    ldc: usize,
) {
    for s0 in (0..n).step_by(strip) {
        let w = strip.min(n - s0);
        T::gemm_raw(
            m,
            k,
            w,
            T::ONE,
            a,
            lda as isize,
            1,
            p.add(s0 * k),
            w as isize,
            1,
            T::ZERO,
            c.add(s0),
            ldc as isize,
            1,
        )
    }
}

/// `Scalar::step_product` for f32: on AVX-512 (else AVX2 + FMA), the microkernels `gemm` itself
/// would run, with its blocking for such a call (the problem transposed so that the panel's `n`
/// units are the microkernel's rows, 16 per vector on AVX-512, 8 on AVX2; the batch rows 6 at a
/// time; `k` in blocks of 512, the later blocks added to the first), so the results are
/// `gemm_raw`'s bit for bit (`step_products_match_gemm`). Other shapes (one batch row: acting)
/// and CPUs take `gemm_raw`.
#[allow(clippy::too_many_arguments)]
unsafe fn step_product_f32(
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    lda: usize,
    p: *const f32,
    strip: usize,
    c: *mut f32,
    ldc: usize,
) {
    for isa in Isa::all() {
        if isa.takes(m, k, n, strip) {
            return isa.step_product(m, k, n, a, lda, p, strip, c, ldc);
        }
    }
    step_product_gemm(m, k, n, a, lda, p, strip, c, ldc)
}

/// The vector ISAs the CPU backend has its own f32 kernels for (x86-64): the steps' products
/// below (gemm's microkernels called directly) and the forward's gate loops (`cpu::simd`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F, 16 lanes. The steps' products: 4 vectors of 16 units, so one call per
    /// batch-row group covers all `n ≤ 64` units.
    Avx512,
    /// AVX2 + FMA, 8 lanes. The steps' products: 2 vectors of 8, 16 units a call (through
    /// `gemm_raw` before session 14, with its per-call planning, a layer step's products took
    /// 1.1-1.15x as long and the one-thread forward + BPTT 1.02-1.09x; Zen 5, AVX-512 hidden).
    Avx2,
}

impl Isa {
    /// The ISAs this CPU has, widest first (none off x86-64). Tests run each: on an AVX-512
    /// machine the AVX2 kernels are otherwise only taken for step panels of 8, 24 or 40 units.
    pub fn all() -> impl Iterator<Item = Isa> {
        #[cfg(target_arch = "x86_64")]
        let has = [
            std::is_x86_feature_detected!("avx512f"),
            std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
        ];
        #[cfg(not(target_arch = "x86_64"))]
        let has = [false, false];
        [Isa::Avx512, Isa::Avx2].into_iter().zip(has).filter_map(|(p, h)| h.then_some(p))
    }

    /// The widest ISA this CPU has.
    pub fn detect() -> Option<Isa> {
        Isa::all().next()
    }

    /// As the benchmark tables name it.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "AVX-512",
            Isa::Avx2 => "AVX2 + FMA",
        }
    }

    fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }

    /// The widest microkernel call's units: the step panels' strip width on a CPU whose
    /// widest ISA this is (`Scalar::step_strip`).
    ///
    /// On AVX2, a `[k][64]` panel read 16 columns a call (one 64-byte line every 256 bytes,
    /// four passes) ran the step products of a 1 MiB layer at 67 GFLOP/s, one contiguous
    /// `[k][16]` strip a call at 90 (`bench kernels`, 2-core Zen 3 with 512 KiB of L2; session
    /// 20). The steps' own tasks there are already 16 units wide (the plan's small tasks; the
    /// one-thread unroll did not change), so the strips pay where a plan's tasks are wider:
    /// AVX2 cores with more L2, layers under half of it.
    pub fn strip(self) -> usize {
        match self {
            Isa::Avx512 => 64,
            Isa::Avx2 => 16,
        }
    }

    /// Whether `step_product` takes this shape with panels in strips of `strip` columns:
    /// `gemm` takes other paths for one row (a matrix-vector product) and for k ≤ 2.
    pub fn takes(self, m: usize, k: usize, n: usize, strip: usize) -> bool {
        let lanes = self.lanes();
        (2..=64).contains(&m)
            && n.is_multiple_of(lanes)
            && (lanes..=64).contains(&n)
            && k > 2
            && strip.is_multiple_of(lanes)
    }

    /// `Scalar::step_product` through this ISA's gemm microkernels.
    ///
    /// # Safety
    /// As `Scalar::step_product`. Panics unless the CPU has the ISA (`all`) and it `takes` the
    /// shape.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn step_product(
        self,
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        lda: usize,
        p: *const f32,
        strip: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        assert!(
            self.takes(m, k, n, strip) && Isa::all().any(|q| q == self),
            "{self:?} for {m}x{k}x{n} in strips of {strip}"
        );
        #[cfg(target_arch = "x86_64")]
        match self {
            Isa::Avx512 => {
                step_product_ukr(&gemm_f32::microkernel::avx512f::f32::UKR, 16, m, k, n, a, lda, p, strip, c, ldc)
            }
            Isa::Avx2 => step_product_ukr(&gemm_f32::microkernel::fma::f32::UKR, 8, m, k, n, a, lda, p, strip, c, ldc),
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (a, lda, p, strip, c, ldc);
    }
}

/// gemm's microkernels, `[vectors − 1][batch rows − 1]` (gemm-common's `MicroKernelFn`).
#[cfg(target_arch = "x86_64")]
type Ukr<const V: usize> = [[unsafe fn(
    usize,
    usize,
    usize,
    *mut f32,
    *const f32,
    *const f32,
    isize,
    isize,
    isize,
    isize,
    isize,
    f32,
    f32,
    u8,
    bool,
    bool,
    bool,
    *const f32,
); 6]; V];

/// The step product through `ukr` (see `step_product_f32`): for each 512-deep block of `k`,
/// each group of up to 6 batch rows, each strip and each group of up to `ukr.len()` vectors of
/// the strip's units.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn step_product_ukr<const V: usize>(
    ukr: &Ukr<V>,
    lanes: usize,
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    lda: usize,
    p: *const f32,
    strip: usize,
    c: *mut f32,
    ldc: usize,
) {
    let mut depth = 0;
    while depth < k {
        let kb = (k - depth).min(512);
        // the first block overwrites C, the others add to it (gemm's alpha = 0, then 1)
        let (alpha, status) = if depth == 0 { (0.0, 0) } else { (1.0, 1) };
        let mut r0 = 0;
        while r0 < m {
            let nr = (m - r0).min(6);
            let mut u0 = 0;
            while u0 < n {
                // the strip of unit u0: its first unit and width
                let s0 = u0 / strip * strip;
                let w = strip.min(n - s0);
                let mr = (s0 + w - u0).min(V * lanes);
                let lhs = p.add(s0 * k + depth * w + u0 - s0);
                // (m, n, k, dst, lhs, rhs, dst_cs, dst_rs, lhs_cs, rhs_rs, rhs_cs, alpha, beta,
                // alpha_status, conj_dst, conj_lhs, conj_rhs, next_lhs)
                ukr[mr / lanes - 1][nr - 1](
                    mr,
                    nr,
                    kb,
                    c.add(r0 * ldc + u0),
                    lhs,
                    a.add(r0 * lda + depth),
                    ldc as isize,
                    1,
                    w as isize,
                    1,
                    lda as isize,
                    alpha,
                    1.0,
                    status,
                    false,
                    false,
                    false,
                    lhs,
                );
                u0 += mr;
            }
            r0 += nr;
        }
        depth += kb;
    }
}

#[inline(always)]
fn exact_exp<const FMA: bool>(x: f64) -> f64 {
    x.exp()
}

#[inline(always)]
fn exact_tanh<const FMA: bool>(x: f64) -> f64 {
    x.tanh()
}

/// `a·b + c`, fused in one rounding (`FMA`) or two.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

#[inline(always)]
pub fn fast_exp_f32(x: f32) -> f32 {
    exp_f32::<false>(x)
}

#[inline(always)]
pub fn fast_tanh_f32(x: f32) -> f32 {
    tanh_f32::<false>(x)
}

/// Cephes-style `expf`: x = n·ln2 + r, |r| ≤ ln2/2, degree-6 polynomial for e^r, 2^n from the
/// exponent bits. Round-to-nearest by the 1.5·2^23 trick so the loop vectorises without SSE4.1.
#[inline(always)]
#[allow(clippy::manual_clamp)] // two compares that let NaN through, as the loops vectorise them
pub fn exp_f32<const FMA: bool>(x: f32) -> f32 {
    // NaN fails both comparisons and passes through
    let x = if x > 88.0 {
        88.0
    } else if x < -87.0 {
        -87.0
    } else {
        x
    };
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23
    let shifted = madd::<FMA>(x, std::f32::consts::LOG2_E, MAGIC);
    let n = shifted - MAGIC;
    let r = madd::<FMA>(n, 2.121_944_4e-4, madd::<FMA>(n, -0.693_359_4, x));
    let mut p = 1.987_569_2e-4f32;
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = madd::<FMA>(p, r, c);
    }
    let e = madd::<FMA>(p * r, r, r) + 1.0;
    // 2^n: `shifted`'s mantissa holds n + 2^22 (MAGIC's own mantissa bit), so integer
    // arithmetic on its bits gives the exponent field; unlike `n as i32`, this vectorises.
    let bits = shifted.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127) << 23;
    e * f32::from_bits(bits)
}

/// `tanh(x) = sign(x)·(1 − 2/(e^{2|x|} + 1))`; below |x| = 0.4, where that difference cancels
/// (relative error up to 1e-5 near 0), the odd Taylor series to x^11 (relative error < 1e-7).
/// Both are computed and one selected, so the loops calling it still vectorise.
#[inline(always)]
pub fn tanh_f32<const FMA: bool>(x: f32) -> f32 {
    let a = x.abs();
    let big = 1.0 - 2.0 / (exp_f32::<FMA>(2.0 * a) + 1.0);
    let a2 = a * a;
    let mut p = -1_382.0 / 155_925.0f32;
    for c in [62.0 / 2_835.0, -17.0 / 315.0, 2.0 / 15.0, -1.0 / 3.0] {
        p = madd::<FMA>(p, a2, c);
    }
    let small = madd::<FMA>(a * a2, p, a);
    let t = if a < 0.4 { small } else { big };
    if x < 0.0 {
        -t
    } else if x >= 0.0 {
        t
    } else {
        x // NaN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_activations_are_accurate() {
        check_activations(fast_exp_f32, fast_tanh_f32);
    }

    /// The fused forms, run here through a libm `fmaf` where the test binary lacks FMA.
    #[test]
    fn fused_activations_are_accurate() {
        check_activations(exp_f32::<true>, tanh_f32::<true>);
    }

    fn check_activations(fast_exp_f32: fn(f32) -> f32, fast_tanh_f32: fn(f32) -> f32) {
        let mut worst_exp = 0.0f64;
        let mut worst_tanh = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let e = fast_exp_f32(x) as f64;
            let want = (x as f64).exp();
            worst_exp = worst_exp.max(((e - want) / want).abs());
            worst_tanh = worst_tanh.max((fast_tanh_f32(x) as f64 - (x as f64).tanh()).abs());
            x += 0.001_3;
        }
        assert!(worst_exp < 3e-7, "exp relative error {worst_exp}");
        assert!(worst_tanh < 2e-7, "tanh absolute error {worst_tanh}");
        // relative error near zero, where 1 − 2/(e^{2x} + 1) cancels
        let mut worst_rel = 0.0f64;
        for i in 1..20_000 {
            let x = (i as f32 * 1e-4 - 1.0) * 1.3; // −1.3 .. 1.3, crossing both switch points
            let want = (x as f64).tanh();
            if want != 0.0 {
                worst_rel = worst_rel.max(((fast_tanh_f32(x) as f64 - want) / want).abs());
            }
        }
        for x in [1e-30f32, 1e-8, 1e-4, -7.5e-3, 0.3999, 0.4, 0.4001] {
            let want = (x as f64).tanh();
            worst_rel = worst_rel.max(((fast_tanh_f32(x) as f64 - want) / want).abs());
        }
        assert!(worst_rel < 5e-7, "tanh relative error {worst_rel}");
        assert!(fast_exp_f32(f32::NAN).is_nan() && fast_tanh_f32(f32::NAN).is_nan());
        assert_eq!(fast_tanh_f32(1e9), 1.0);
        assert_eq!(fast_tanh_f32(-1e9), -1.0);
        assert!((1.0f32 / (1.0 + fast_exp_f32(1e9))) < 1e-37);
    }
}
