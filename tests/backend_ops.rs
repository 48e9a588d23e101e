//! Every backend op on the f32 CPU backend and on the wgpu backend (both GEMM kernels) against
//! the f64 CPU reference, on fresh random inputs with awkward shapes. Outputs are poisoned with
//! NaN first, so an element an op forgets to write fails. Error bounds are relative Frobenius
//! errors, stated per op.

mod common;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Act, AdamStep, Backend, Binary, Gemm, TensorView, Unary};

/// Run `f` on the f64 reference, the f32 CPU backend and every GPU variant; compare.
/// (Arguments are evaluated once per backend: pass plain values, not `rng` calls.)
/// f32 CPU and every GPU variant against the f64 CPU backend, compared by `assert_close`
/// (norm-wise relative error) or, with `abs` first, by `assert_close_abs` (elementwise).
macro_rules! parity {
    (abs $what:expr, $tol:expr, $gpus:expr, $f:ident $(, $arg:expr)*) => {
        parity!(@with assert_close_abs, $what, $tol, $gpus, $f $(, $arg)*)
    };
    ($what:expr, $tol:expr, $gpus:expr, $f:ident $(, $arg:expr)*) => {
        parity!(@with assert_close, $what, $tol, $gpus, $f $(, $arg)*)
    };
    (@with $check:ident, $what:expr, $tol:expr, $gpus:expr, $f:ident $(, $arg:expr)*) => {{
        let want: Vec<Vec<f64>> = $f(&CpuBackend::<f64>::new() $(, $arg)*);
        let got32: Vec<Vec<f64>> = $f(&CpuBackend::<f32>::new() $(, $arg)*);
        for (i, (g, w)) in got32.iter().zip(&want).enumerate() {
            $check(&format!("{} [cpu f32, output {i}]", $what), g, w, $tol);
        }
        for gpu in $gpus.iter() {
            let got: Vec<Vec<f64>> = $f(gpu $(, $arg)*);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                $check(&format!("{} [{}, output {i}]", $what, gpu.describe()), g, w, $tol);
            }
        }
    }};
}

#[derive(Clone, Copy, Debug)]
struct GemmCase {
    modules: usize,
    shared_a: bool,
    shared_b: bool,
    m: usize,
    k: usize,
    n: usize,
    g: Gemm,
    bias: Option<bool>, // Some(shared)
    /// offset of `b` inside its buffer (4 keeps the vec4 kernels eligible, 3 forces the strided one)
    pad: usize,
    seed: u64,
}

fn gemm_case<B: Backend>(be: &B, c: GemmCase) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(c.seed);
    let ma = if c.shared_a { 1 } else { c.modules };
    let mb = if c.shared_b { 1 } else { c.modules };
    let a_shape = if c.g.trans_a { [ma, c.k, c.m] } else { [ma, c.m, c.k] };
    let b_shape = if c.g.trans_b { [mb, c.n, c.k] } else { [mb, c.k, c.n] };
    let a = up(be, &rng.vec(a_shape.iter().product()), &a_shape);
    // b lives inside a larger buffer at an odd offset, like a weight inside a parameter set.
    let pad = c.pad;
    let bn: usize = b_shape.iter().product();
    let b_buf = up(be, &rng.vec(bn + 2 * pad), &[bn + 2 * pad]);
    let b = b_buf.sub(pad, &b_shape);
    let bias = c.bias.map(|shared| {
        let mbias = if shared { 1 } else { c.modules };
        up(be, &rng.vec(mbias * c.n), &[mbias, c.n])
    });
    let out_shape = [c.modules, c.m, c.n];
    let out = if c.g.accumulate {
        up(be, &rng.vec(out_shape.iter().product()), &out_shape)
    } else {
        poisoned(be, &out_shape)
    };
    be.gemm(&a, &b, bias.as_ref(), &out, c.g);
    vec![down(be, &out)]
}

#[test]
fn gemm_matches_f64_reference() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("gemm");
    let dims = [1usize, 3, 17, 255, 257];
    let mut cases = 0;
    for &modules in &[1usize, 5] {
        for trial in 0..14 {
            // Keep m*n*k modest: lavapipe runs every case on two cores.
            let (mut m, mut k, mut n) = (dims[rng.below(5)], dims[rng.below(5)], dims[rng.below(5)]);
            while m * n * k * modules > 3_000_000 {
                match rng.below(3) {
                    0 => m = dims[rng.below(3)],
                    1 => k = dims[rng.below(3)],
                    _ => n = dims[rng.below(3)],
                }
            }
            let act = [Act::Identity, Act::Relu, Act::Tanh][trial % 3];
            let accumulate = trial % 5 == 4;
            let g = Gemm {
                trans_a: rng.below(2) == 1,
                trans_b: rng.below(2) == 1,
                act: if accumulate { Act::Identity } else { act },
                accumulate,
            };
            let bias = if accumulate || trial % 4 == 0 { None } else { Some(rng.below(2) == 1) };
            let c = GemmCase {
                modules,
                shared_a: modules > 1 && trial % 3 == 0,
                shared_b: false,
                pad: 3,
                m,
                k,
                n,
                g,
                bias,
                seed: rng.next_u64(),
            };
            // f32 accumulation over k ≤ 257 terms of unit-scale products; element-wise against
            // max(|want|, 1), since m = n = 1 leaves a single output, and a norm-wise relative
            // error of one near-zero output (tanh of a cancelling sum) measures the rounding of
            // its terms (seed 1797721020720789915: 1.25e-5 for an error of 7e-8 at 0.0058).
            parity!(abs format!("gemm {c:?}"), 2e-6 * (k as f64).sqrt().max(1.0), gpus, gemm_case, c);
            cases += 1;
        }
    }
    // Multiples of 4 with aligned offsets: the vec4 kernels (nn, nt, tn layouts), including
    // column counts that end in a half block (n % 8 == 4).
    let dims4 = [4usize, 8, 12, 36, 260];
    for trial in 0..16 {
        let (m, k, n) = (dims4[rng.below(5)], dims4[rng.below(5)], dims4[rng.below(5)]);
        let modules = if trial % 2 == 0 { 1 } else { 5 };
        let g = Gemm {
            trans_a: trial % 4 >= 2,
            trans_b: trial % 8 >= 4,
            act: [Act::Identity, Act::Relu, Act::Tanh][trial % 3],
            accumulate: false,
        };
        let g = if trial % 5 == 3 { Gemm { act: Act::Identity, accumulate: true, ..g } } else { g };
        let bias = if g.accumulate { None } else { Some(trial % 3 == 0) };
        let c = GemmCase {
            modules,
            shared_a: trial % 3 == 1,
            shared_b: trial % 7 == 6,
            m,
            k,
            n,
            g,
            bias,
            pad: 4,
            seed: rng.next_u64(),
        };
        parity!(format!("gemm {c:?}"), 2e-6 * (k as f64).sqrt(), gpus, gemm_case, c);
        cases += 1;
    }
    // The shapes the agents use: the LSTM gate product and an input projection.
    for &(m, k, n, modules) in &[(10usize, 256usize, 1024usize, 1usize), (10, 256, 1024, 5), (200, 64, 256, 1)] {
        let c = GemmCase {
            modules,
            shared_a: true,
            shared_b: false,
            pad: 4,
            m,
            k,
            n,
            g: Gemm::nt(),
            bias: Some(false),
            seed: rng.next_u64(),
        };
        parity!(format!("gemm {c:?}"), 1e-5, gpus, gemm_case, c);
        cases += 1;
    }
    assert_eq!(cases, 47);
}

/// `gemm_case`'s product by a plain triple loop in f64, from the same random draws.
fn gemm_naive(c: GemmCase) -> Vec<f64> {
    assert!(c.bias.is_none() && c.g.act == Act::Identity, "gemm_naive: plain products only");
    let mut rng = Rng::seeded(c.seed);
    let (ma, mb) = (if c.shared_a { 1 } else { c.modules }, if c.shared_b { 1 } else { c.modules });
    let a = rng.vec(ma * c.m * c.k);
    let bn = mb * c.k * c.n;
    let b_buf = rng.vec(bn + 2 * c.pad);
    let b = &b_buf[c.pad..c.pad + bn];
    let mut out = if c.g.accumulate { rng.vec(c.modules * c.m * c.n) } else { vec![0.0; c.modules * c.m * c.n] };
    for md in 0..c.modules {
        let (a, b) = (&a[(md % ma) * c.m * c.k..], &b[(md % mb) * c.k * c.n..]);
        for i in 0..c.m {
            for j in 0..c.n {
                let mut s = 0.0;
                for l in 0..c.k {
                    let av = if c.g.trans_a { a[l * c.m + i] } else { a[i * c.k + l] };
                    let bv = if c.g.trans_b { b[j * c.k + l] } else { b[l * c.n + j] };
                    s += av * bv;
                }
                out[(md * c.m + i) * c.n + j] += s;
            }
        }
    }
    out
}

/// The CPU backend's own routes for weight gradients `op(A)·B` with A stored transposed
/// (`dxpᵀ·x`, `WeightGradient`): the narrow one (n ≤ 8), the transposed product of a wide `dxp`
/// (m > n, m ≥ 256, n ≥ 64, k ≥ 1000) and the `gemm` crate beside them, at both precisions, with and without
/// accumulation, one and two modules, one and two threads. Against a plain triple loop: the f64
/// backend takes the same routes, so `gemm_matches_f64_reference` alone would not see a mistake
/// in them.
#[test]
fn weight_gradient_products_match_naive() {
    let mut rng = Rng::fresh("weight gradients");
    // (modules, m, n, k). On two threads: 320 x 72 and 640 x 160 are split over the pool, the
    // two 288 x 128 modules go to one thread each, the two 256 x 64 run one after the other.
    let shapes = [
        (1usize, 320usize, 72usize, 1000usize),
        (2, 256, 64, 1001),
        (1, 640, 160, 1000),
        (2, 288, 128, 1003),
        (1, 1024, 256, 70),
        (1, 1024, 3, 90),
        (1, 256, 32, 1000),
    ];
    let pool2 = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    for &(modules, m, n, k) in &shapes {
        for accumulate in [false, true] {
            for trans_b in [false, true] {
                let g = Gemm { trans_a: true, trans_b, act: Act::Identity, accumulate };
                let c = GemmCase {
                    modules,
                    shared_a: false,
                    shared_b: modules > 1 && trans_b,
                    m,
                    k,
                    n,
                    g,
                    bias: None,
                    pad: 3,
                    seed: rng.next_u64(),
                };
                let want = gemm_naive(c);
                let f64_cpu = gemm_case(&CpuBackend::<f64>::new(), c).remove(0);
                assert_close(&format!("{c:?} [cpu f64]"), &f64_cpu, &want, 1e-13);
                let f32_cpu = gemm_case(&CpuBackend::<f32>::new(), c).remove(0);
                assert_close(&format!("{c:?} [cpu f32]"), &f32_cpu, &want, 2e-6 * (k as f64).sqrt());
                let two = pool2.install(|| gemm_case(&CpuBackend::<f32>::new(), c).remove(0));
                assert_close(&format!("{c:?} [cpu f32, 2 threads]"), &two, &want, 2e-6 * (k as f64).sqrt());
            }
        }
    }
}

fn unary_case<B: Backend>(be: &B, op: Unary, n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let x: Vec<f64> = rng.vec(n).into_iter().map(|v| 4.0 * v).collect();
    let xt = up(be, &x, &[n]);
    let out = poisoned(be, &[n]);
    be.unary(op, &xt, &out);
    vec![down(be, &out)]
}

fn binary_case<B: Backend>(be: &B, op: Binary, n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let a = up(be, &rng.vec(n), &[n]);
    let b = up(be, &rng.vec(n), &[n]);
    let out = poisoned(be, &[n]);
    be.binary(op, &a, &b, &out);
    vec![down(be, &out)]
}

#[test]
fn elementwise_ops_match_f64_reference() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("elementwise");
    for &n in &[1usize, 3, 17, 255, 257, 70_001] {
        for op in [Unary::Relu, Unary::Tanh, Unary::Sigmoid, Unary::Scale(-1.7)] {
            let seed = rng.next_u64();
            parity!(abs format!("unary {op:?} n={n}"), 1e-6, gpus, unary_case, op, n, seed);
        }
        for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::ReluGrad, Binary::TanhGrad, Binary::SigmoidGrad] {
            let seed = rng.next_u64();
            parity!(abs format!("binary {op:?} n={n}"), 1e-6, gpus, binary_case, op, n, seed);
        }
    }
}

fn fill_copy_case<B: Backend>(be: &B, n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let a = poisoned(be, &[n]);
    be.fill(&a, 0.25);
    let src = up(be, &rng.vec(n + 5), &[n + 5]);
    let dst = poisoned(be, &[n + 2]);
    be.copy(&src.sub(5, &[n]), &dst.sub(1, &[n]));
    vec![down(be, &a), down(be, &dst)[1..n + 1].to_vec()]
}

#[test]
fn fill_and_copy_match() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("fill_copy");
    for &n in &[1usize, 3, 17, 257, 70_001] {
        let seed = rng.next_u64();
        parity!(format!("fill/copy n={n}"), 1e-7, gpus, fill_copy_case, n, seed);
    }
}

#[allow(clippy::too_many_arguments)]
fn sum_rows_case<B: Backend>(
    be: &B,
    modules: usize,
    rows: usize,
    cols: usize,
    masked: bool,
    mean: bool,
    acc: bool,
    seed: u64,
) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let x = up(be, &rng.vec(modules * rows * cols), &[modules, rows, cols]);
    let mask: Vec<f64> = (0..rows).map(|i| if i == 0 || rng.below(3) > 0 { 1.0 } else { 0.0 }).collect();
    let mask = up(be, &mask, &[rows]);
    let out = if acc { up(be, &rng.vec(modules * cols), &[modules, cols]) } else { poisoned(be, &[modules, cols]) };
    be.sum_rows(&x, masked.then_some(&mask), &out, mean, acc);
    vec![down(be, &out)]
}

#[test]
fn masked_reductions_match() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("sum_rows");
    for &(modules, rows, cols) in &[(1usize, 1usize, 1usize), (1, 3, 17), (5, 257, 3), (5, 17, 255), (1, 2000, 257)] {
        for (masked, mean, acc) in
            [(false, false, false), (true, false, false), (true, true, false), (false, true, true), (true, true, true)]
        {
            let seed = rng.next_u64();
            parity!(
                format!("sum_rows {modules}x{rows}x{cols} mask={masked} mean={mean} acc={acc}"),
                1e-6,
                gpus,
                sum_rows_case,
                modules,
                rows,
                cols,
                masked,
                mean,
                acc,
                seed
            );
        }
    }
}

fn cols_case<B: Backend>(be: &B, rows: usize, ca: usize, cb: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let a = up(be, &rng.vec(rows * ca), &[rows, ca]);
    let b = up(be, &rng.vec(rows * cb), &[rows, cb]);
    // concat [a | b], then slice b back out
    let cat = poisoned(be, &[rows, ca + cb]);
    be.copy_cols(&a, 0, &cat, 0, ca);
    be.copy_cols(&b, 0, &cat, ca, cb);
    let back = poisoned(be, &[rows, cb]);
    be.copy_cols(&cat, ca, &back, 0, cb);
    // gather rows in a scrambled order with repeats
    let idx: Vec<u32> = (0..rows + 2).map(|i| ((i * 7 + 3) % rows) as u32).collect();
    let g = poisoned(be, &[idx.len(), ca + cb]);
    be.gather_rows(&cat, &idx, &g);
    vec![down(be, &cat), down(be, &back), down(be, &g)]
}

/// `copy_blocks` between sub-views (offsets inside their buffers), a copy and a fill. The
/// destination starts with random values (the gaps between blocks keep them), so an element
/// a backend misses or writes twice shows up as a difference.
fn blocks_case<B: Backend>(be: &B, b: rocp_gpu::backend::Blocks, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    let (sn, dn) = (b.extent(&b.src_strides), b.extent(&b.dst_strides));
    let src_buf = up(be, &rng.vec(sn + 5), &[sn + 5]);
    let dst_buf = up(be, &rng.vec(dn + 3), &[dn + 3]);
    let src = src_buf.sub(5, &[sn]);
    let dst = dst_buf.sub(3, &[dn]);
    be.copy_blocks(Some(&src), &dst, &b);
    let copied = down(be, &dst_buf);
    let filled_buf = up(be, &rng.vec(dn + 3), &[dn + 3]);
    be.copy_blocks(None, &filled_buf.sub(3, &[dn]), &rocp_gpu::backend::Blocks { value: -2.5, ..b });
    vec![copied, down(be, &filled_buf)]
}

#[test]
fn copy_blocks_match() {
    use rocp_gpu::backend::Blocks;
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("blocks");
    let cases = [
        Blocks::rows(1, 1, 1, 1),
        Blocks::rows(5, 7, 9, 7),
        Blocks::rows(3, 260, 270, 300),
        // critic inputs: [seed, critic, row, col] with a shared (stride 0) critic dimension
        Blocks { dims: [3, 2, 17, 5], src_strides: [100, 0, 5], dst_strides: [2 * 17 * 8, 17 * 8, 8], value: 0.0 },
        Blocks { dims: [2, 3, 4, 1], src_strides: [13, 4, 1], dst_strides: [1, 2, 6], value: 0.0 },
        Blocks { dims: [1, 1, 300, 257], src_strides: [0, 0, 257], dst_strides: [0, 0, 260], value: 0.0 },
    ];
    for b in cases {
        let seed = rng.next_u64();
        parity!(format!("copy_blocks {b:?}"), 1e-7, gpus, blocks_case, b, seed);
    }
}

#[test]
fn concat_slice_gather_match() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("cols");
    for &(rows, ca, cb) in &[(1usize, 1usize, 1usize), (3, 17, 1), (257, 3, 255), (17, 256, 2)] {
        let seed = rng.next_u64();
        parity!(format!("copy_cols/gather {rows}x{ca}+{cb}"), 1e-7, gpus, cols_case, rows, ca, cb, seed);
    }
}

fn optim_case<B: Backend>(be: &B, n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(seed);
    // parameters at an offset inside a parameter buffer
    let pbuf = up(be, &rng.vec(n + 7), &[n + 7]);
    let p = pbuf.sub(7, &[n]);
    let m = be.zeros(&[n]);
    let v = be.zeros(&[n]);
    let g = be.zeros(&[n]);
    for step in 1..=3 {
        be.write(
            &g,
            &rng.vec(n)
                .iter()
                .map(|&x| <B::Elem as rocp_gpu::backend::Scalar>::from_f64(x * step as f64))
                .collect::<Vec<_>>(),
        );
        be.adam(&p, &g, &m, &v, AdamStep::new(3e-4 * step as f32, step));
    }
    let target = up(be, &rng.vec(n), &[n]);
    be.polyak(&target, &p, 0.995);
    let ss = poisoned(be, &[1]);
    be.sum_squares(&g, &ss);
    let clipped = up(be, &rng.vec(n), &[n]);
    let ss2 = be.zeros(&[1]);
    be.sum_squares(&clipped, &ss2);
    be.clip_by_norm(&clipped, &ss2, 0.5);
    let unclipped = up(be, &rng.vec(n), &[n]);
    let big = up(be, &[1e12], &[1]);
    be.clip_by_norm(&unclipped, &big, 1e7); // norm 1e6 < max: unchanged
                                            // per row (one norm per seed): 3 rows, the middle one scaled up so that only it clips
    let rows: Vec<f64> =
        rng.vec(3 * n).iter().enumerate().map(|(i, x)| if i / n == 1 { 40.0 * x } else { x / 4.0 }).collect();
    let rowed = up(be, &rows, &[3, n]);
    let rs = poisoned(be, &[5]).sub(1, &[3]);
    be.sum_squares(&rowed, &rs);
    let max = (0.3 * n as f64).sqrt() as f32; // between the small rows' norms and the big one's
    be.clip_by_norm(&rowed, &rs, max);
    vec![
        down(be, &rs),
        down(be, &rowed),
        down(be, &pbuf),
        down(be, &m),
        down(be, &v),
        down(be, &target),
        down(be, &ss),
        down(be, &clipped),
        down(be, &unclipped),
    ]
}

#[test]
fn optimiser_ops_match() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("optim");
    for &n in &[1usize, 3, 17, 257, 100_003] {
        let seed = rng.next_u64();
        parity!(format!("adam/polyak/norm n={n}"), 5e-6, gpus, optim_case, n, seed);
        // the middle row clipped to the norm, the others untouched
        let be = CpuBackend::<f64>::new();
        let out = optim_case(&be, n, seed);
        let (norms, rows) = (&out[0], &out[1]);
        let max = (0.3 * n as f64).sqrt() as f32 as f64;
        for r in 0..3 {
            let after: f64 = rows[r * n..(r + 1) * n].iter().map(|x| x * x).sum::<f64>().sqrt();
            let want = norms[r].sqrt().min(max);
            assert!((after - want).abs() <= 1e-9 * want.max(1.0), "n={n} row {r}: norm {after} vs {want}");
        }
    }
}

fn randn_case<B: Backend>(be: &B, n: usize, key: u64, ctr: u64) -> Vec<Vec<f64>> {
    let a = poisoned(be, &[n]);
    be.randn(&a, key, ctr);
    // the same stream read from an offset continues it exactly
    let b = poisoned(be, &[n - 3]);
    be.randn(&b, key, ctr + 3);
    vec![down(be, &a), down(be, &b)]
}

#[test]
fn randn_is_the_same_stream_everywhere() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("randn");
    // n − 3 values from the offset: at least 5 of them, so the norm-wise error does not rest on
    // one draw near 0 (n = 17: a partial group of 4)
    for &n in &[8usize, 17, 257, 70_001] {
        let key = rng.next_u64();
        // counters near 2^32 exercise the 64-bit carry in the shader
        let ctr = if n == 17 { (1u64 << 32) - 5 } else { rng.next_u64() >> 8 };
        parity!(format!("randn n={n}"), 2e-5, gpus, randn_case, n, key, ctr);
        let be = CpuBackend::<f64>::new();
        let r = randn_case(&be, n, key, ctr);
        assert_eq!(&r[0][3..], &r[1][..], "stream offset");
    }
    // moments of a long stream
    let be = CpuBackend::<f32>::new();
    let t = be.zeros(&[400_000]);
    be.randn(&t, 11, 0);
    let v = be.read(&t);
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
    assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.01, "mean {mean} var {var}");
}

fn nan_case<B: Backend>(be: &B) -> Vec<Vec<f64>> {
    let n = 17;
    let mut x = vec![0.5; n];
    x[3] = f64::NAN;
    let xt = up(be, &x, &[1, n]);
    let mut outs = Vec::new();
    for op in [Unary::Relu, Unary::Tanh, Unary::Sigmoid, Unary::Scale(2.0)] {
        let o = poisoned(be, &[1, n]);
        be.unary(op, &xt, &o);
        outs.push(down(be, &o));
    }
    let neg = up(be, &vec![-0.5; n], &[1, n]);
    for op in [Binary::Add, Binary::Mul, Binary::ReluGrad, Binary::TanhGrad, Binary::SigmoidGrad] {
        let o = poisoned(be, &[1, n]);
        be.binary(op, &xt, &neg, &o); // NaN as dy
        outs.push(down(be, &o));
        let o = poisoned(be, &[1, n]);
        be.binary(op, &neg, &xt, &o); // NaN as y
        outs.push(down(be, &o));
    }
    // a NaN in a GEMM input reaches its row (with ReLU fused) and the column sums
    let w = up(be, &vec![-0.1; n * 4], &[4, n]);
    let o = poisoned(be, &[1, 4]);
    be.gemm(&xt, &w, None, &o, Gemm::nt().act(Act::Relu));
    outs.push(down(be, &o));
    let s = poisoned(be, &[n]);
    be.sum_rows(&xt, None, &s.reshape(&[1, n]), false, false);
    outs.push(down(be, &s));
    let ss = poisoned(be, &[1]);
    be.sum_squares(&xt, &ss);
    outs.push(down(be, &ss));
    let p = up(be, &vec![1.0; n], &[n]);
    let (m, v) = (be.zeros(&[n]), be.zeros(&[n]));
    be.adam(&p, &xt.reshape(&[n]), &m, &v, AdamStep::new(1e-3, 1));
    outs.push(down(be, &p));
    outs
}

#[test]
fn nan_inputs_propagate() {
    let gpus = gpu_variants();
    // rel_err treats a NaN mismatch as infinite error, so this checks the NaN pattern exactly.
    parity!("NaN propagation", 1e-6, gpus, nan_case);
    let be = CpuBackend::<f64>::new();
    let outs = nan_case(&be);
    for (i, o) in outs.iter().enumerate() {
        assert!(o.iter().any(|v| v.is_nan()), "output {i} lost the NaN: {o:?}");
    }
}

#[test]
#[should_panic(expected = "shares storage")]
fn aliasing_is_rejected_on_cpu() {
    let be = CpuBackend::<f32>::new();
    let t = be.zeros(&[8]);
    be.unary(Unary::Relu, &t.sub(0, &[4]), &t.sub(4, &[4]));
}

#[test]
#[should_panic(expected = "shares storage")]
fn aliasing_is_rejected_on_gpu() {
    let be = software();
    let t = be.zeros(&[8]);
    be.unary(Unary::Relu, &t.sub(0, &[4]), &t.sub(4, &[4]));
}

#[test]
fn gpu_records_until_read() {
    let be = software();
    let x = be.from_host(&[1.0, -2.0, 3.0], &[3]);
    let y = be.zeros(&[3]);
    let z = be.zeros(&[3]);
    let submits = be.submit_count();
    for _ in 0..10 {
        be.unary(Unary::Relu, &x, &y);
        be.unary(Unary::Scale(2.0), &y, &z);
    }
    assert_eq!(be.submit_count(), submits, "ops must only record");
    assert_eq!(be.read(&z), vec![2.0, 0.0, 6.0]);
    assert_eq!(be.submit_count(), submits + 1, "one submission for all recorded work");
    // writes keep program order with recorded work
    be.unary(Unary::Scale(3.0), &x, &y);
    be.write(&x, &[5.0, 5.0, 5.0]);
    be.unary(Unary::Scale(1.0), &x, &z);
    assert_eq!(be.read(&y), vec![3.0, -6.0, 9.0]);
    assert_eq!(be.read(&z), vec![5.0, 5.0, 5.0]);
}

/// Weight-gradient products with a narrow output (`dW_ih += dxpᵀ·x` of a first layer: the CPU
/// computes these in one pass down the rows of A instead of with the `gemm` crate) against a
/// plain triple loop on the host, and on every GPU variant against the f64 CPU backend.
#[test]
fn narrow_transposed_products_match_a_plain_loop() {
    let gpus = gpu_variants();
    let mut rng = Rng::fresh("narrow tn gemm");
    for &(modules, m, k, n, accumulate, shared_b) in &[
        (1usize, 1024usize, 2010usize, 3usize, true, false),
        (5, 64, 65, 1, false, true),
        (2, 257, 300, 8, false, false),
    ] {
        let g = Gemm { trans_a: true, ..if accumulate { Gemm::nn().accumulate() } else { Gemm::nn().act(Act::Relu) } };
        let c = GemmCase {
            modules,
            shared_a: false,
            shared_b,
            m,
            k,
            n,
            g,
            bias: (!accumulate).then_some(false),
            pad: 3,
            seed: rng.next_u64(),
        };
        // the same inputs as gemm_case draws them, multiplied by hand
        let mut r = Rng::seeded(c.seed);
        let a = r.vec(modules * k * m);
        let mb = if shared_b { 1 } else { modules };
        let bbuf = r.vec(mb * k * n + 6);
        let b = &bbuf[3..];
        let bias = if accumulate { vec![0.0; modules * n] } else { r.vec(modules * n) };
        let c0 = if accumulate { r.vec(modules * m * n) } else { vec![0.0; modules * m * n] };
        let mut want = vec![0.0; modules * m * n];
        for md in 0..modules {
            let bm = if shared_b { 0 } else { md };
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0.0;
                    for l in 0..k {
                        s += a[(md * k + l) * m + i] * b[(bm * k + l) * n + j];
                    }
                    let o = (md * m + i) * n + j;
                    want[o] = if accumulate { c0[o] + s } else { (s + bias[md * n + j]).max(0.0) };
                }
            }
        }
        let got64 = gemm_case(&CpuBackend::<f64>::new(), c);
        assert_close(&format!("{c:?} [cpu f64 against the loop]"), &got64[0], &want, 1e-12);
        let got32 = gemm_case(&CpuBackend::<f32>::new(), c);
        assert_close(&format!("{c:?} [cpu f32 against the loop]"), &got32[0], &want, 2e-6 * (k as f64).sqrt());
        for gpu in gpus.iter() {
            let got = gemm_case(gpu, c);
            assert_close(&format!("{c:?} [{}]", gpu.describe()), &got[0], &got64[0], 2e-6 * (k as f64).sqrt());
        }
    }
}

/// The recurrent steps' small products (`Scalar::step_product`: f32 calls gemm's microkernels
/// directly on AVX-512 and on AVX2 + FMA) against `gemm_raw` bit for bit and against an f64
/// loop, on every shape class the steps use (batch rows past and within a 6-row tile, `k`
/// under, at and past the 512-deep blocks, panels of 8-64 columns and ones that take the
/// `gemm_raw` fallback, panels packed in strips of 8, 16 and 64 columns), with the output's
/// padding between rows poisoned to show a write outside the product. Each microkernel path
/// the CPU has runs too (on AVX-512 machines the AVX2 one is otherwise never taken), on the
/// shapes it takes.
#[test]
fn step_products_match_gemm() {
    use rocp_gpu::backend::scalar::Isa;
    use rocp_gpu::backend::Scalar;
    let mut paths: Vec<Option<Isa>> = vec![None];
    paths.extend(Isa::all().map(Some));
    eprintln!("paths: {paths:?} (None: f32::step_product, whichever it takes)");
    let mut rng = Rng::fresh("step products");
    for &path in &paths {
        for &m in &[1usize, 4, 6, 7, 10, 13, 64] {
            for &k in &[3usize, 256, 512, 513, 1024, 1100] {
                for &n in &[16usize, 32, 48, 64, 40, 8, 24] {
                    for &strip in &[64usize, 16, 8] {
                        if path.is_some_and(|p| !p.takes(m, k, n, strip)) {
                            continue;
                        }
                        let (lda, ldc) = (k + 3, 4 * n + 5);
                        let a: Vec<f32> = rng.vec(m * lda).iter().map(|&v| v as f32).collect();
                        let p: Vec<f32> = rng.vec(k * n).iter().map(|&v| v as f32).collect();
                        // p ([k][n]) in strips: columns s0..s0 + w as a [k][w] matrix at s0·k
                        let mut packed = vec![f32::NAN; k * n];
                        for s0 in (0..n).step_by(strip) {
                            let w = strip.min(n - s0);
                            for l in 0..k {
                                for u in 0..w {
                                    packed[s0 * k + l * w + u] = p[l * n + s0 + u];
                                }
                            }
                        }
                        let mut got = vec![f32::NAN; m * ldc];
                        let mut want = vec![f32::NAN; m * ldc];
                        // SAFETY: the buffers hold every element the shapes and strides address.
                        unsafe {
                            let pp = packed.as_ptr();
                            match path {
                                None => f32::step_product(m, k, n, a.as_ptr(), lda, pp, strip, got.as_mut_ptr(), ldc),
                                Some(path) => {
                                    path.step_product(m, k, n, a.as_ptr(), lda, pp, strip, got.as_mut_ptr(), ldc)
                                }
                            }
                            f32::gemm_raw(
                                m,
                                k,
                                n,
                                1.0,
                                a.as_ptr(),
                                lda as isize,
                                1,
                                p.as_ptr(),
                                n as isize,
                                1,
                                0.0,
                                want.as_mut_ptr(),
                                ldc as isize,
                                1,
                            );
                        }
                        let case = format!("{path:?}: m {m} k {k} n {n} in strips of {strip}");
                        for i in 0..m {
                            for j in 0..ldc {
                                let (g, w) = (got[i * ldc + j], want[i * ldc + j]);
                                if j >= n {
                                    assert!(g.is_nan(), "{case}: padding ({i}, {j}) written");
                                    continue;
                                }
                                assert_eq!(g.to_bits(), w.to_bits(), "{case}: ({i}, {j}) {g} against gemm's {w}");
                                let exact: f64 = (0..k).map(|l| a[i * lda + l] as f64 * p[l * n + j] as f64).sum();
                                let scale: f64 =
                                    (0..k).map(|l| (a[i * lda + l] as f64 * p[l * n + j] as f64).abs()).sum();
                                assert!(
                                    (g as f64 - exact).abs() <= 1e-6 * scale.max(1e-30),
                                    "{case}: ({i}, {j}) {g} against {exact}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
