//! The CPU twin of `shaders/rnn.wgsl`: one recurrent step forward and one BPTT step backward.
//!
//! A step is cut into tasks of (module, block of hidden units) that run in parallel on rayon's
//! pool: each task does the recurrent product of its units with the GEMM, then their gate math
//! as plain loops over units, in the same order as the shader. Tasks write disjoint units, and
//! nothing a task writes is read by another within the step.
//!
//! The forward product `h·W_hhᵀ` reads a transposed copy of W_hh (`[H, G·H]`, cached by the
//! backend until the weights are written): at B = 10 rows the GEMM is 3-4x faster with its
//! right operand `[K, N]` than with it as Bᵀ. The backward product `da·W_hh` already is `[K, N]`.

use rayon::prelude::*;

use super::{CpuBackend, CpuTensor, Scalar};
use crate::backend::{Cell, RnnBackward, RnnForward, RnnShape};

/// A buffer the tasks of one step share (see the module note for why this is sound).
#[derive(Clone, Copy)]
struct Shared<T>(*mut T, usize);

// SAFETY: tasks only touch disjoint ranges (module note), the data itself is Send + Sync.
unsafe impl<T: Send> Send for Shared<T> {}
unsafe impl<T: Sync> Sync for Shared<T> {}

impl<T> Shared<T> {
    fn new(v: &mut [T]) -> Self {
        Shared(v.as_mut_ptr(), v.len())
    }
    /// SAFETY: nobody writes `start..start + len` while the slice lives.
    unsafe fn get(&self, start: usize, len: usize) -> &[T] {
        assert!(start + len <= self.1);
        std::slice::from_raw_parts(self.0.add(start), len)
    }
    /// SAFETY: nobody else reads or writes `start..start + len` while the slice lives.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get_mut(&self, start: usize, len: usize) -> &mut [T] {
        assert!(start + len <= self.1);
        std::slice::from_raw_parts_mut(self.0.add(start), len)
    }
}

/// Hidden-unit blocks per module: enough tasks to keep every thread busy with equal shares
/// (M = 5 on 2 threads: 2 blocks each), none on small steps, where a fork costs more than it saves.
fn blocks(s: &RnnShape) -> usize {
    let threads = rayon::current_num_threads();
    if threads == 1 || s.modules * s.batch * s.gh() * s.hidden < 1 << 20 {
        return 1;
    }
    let gcd = (1..=threads.min(s.modules)).rev().find(|d| threads % d == 0 && s.modules % d == 0).unwrap();
    (threads / gcd).min(s.hidden / 16).max(1)
}

/// Runs the tasks `0..n` (in parallel when there are several).
fn run_tasks(n: usize, task: impl Fn(usize) + Sync + Send) {
    if n == 1 {
        task(0)
    } else {
        (0..n).into_par_iter().for_each(task)
    }
}

/// Compiles `$body` (an `#[inline(always)]` function) a second time for AVX2+FMA and calls that
/// version when the CPU has them: the activations' exp polynomial then runs 8 lanes wide (the
/// portable x86-64 build has SSE2 only). Results are the same either way, since Rust never
/// fuses `a·b + c` by itself.
macro_rules! simd_dispatch {
    ($name:ident, $body:ident, $ctx:ident) => {
        fn $name<T: Scalar>(ctx: &$ctx<'_, T>, md: usize, j0: usize, j1: usize) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512<T: Scalar>(ctx: &$ctx<'_, T>, md: usize, j0: usize, j1: usize) {
                    $body(ctx, md, j0, j1)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<T: Scalar>(ctx: &$ctx<'_, T>, md: usize, j0: usize, j1: usize) {
                    $body(ctx, md, j0, j1)
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `avx512` was compiled for.
                    return unsafe { avx512(ctx, md, j0, j1) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above
                    return unsafe { avx2(ctx, md, j0, j1) };
                }
            }
            $body(ctx, md, j0, j1)
        }
    };
}

/// Everything a forward task reads and writes (slices of whole tensor views, so indices are
/// relative to the views).
struct Fwd<'a, T> {
    s: &'a RnnShape,
    t: usize,
    xp: &'a [T],
    bias: &'a [T],
    /// `[M, H, G·H]`
    wt: &'a [T],
    hs: Shared<T>,
    cs: Option<Shared<T>>,
    cache: Option<Shared<T>>,
    /// per task `[B, max(G, cache width), units]`
    scratch: Shared<T>,
    block: usize,
}

pub(super) fn step<T: Scalar>(be: &CpuBackend<T>, s: &RnnShape, t: usize, f: &RnnForward<CpuTensor<T>>) {
    s.check_forward(t, f);
    let (m, b, h, gh) = (s.modules, s.batch, s.hidden, s.gh());
    let wt = be.transposed(f.w_hh, m, gh, h);
    let (xp, bias) = (f.xp.r(), f.b_hh.r());
    let mut hs = f.hs.w();
    let mut cs = f.cs.map(|c| c.w());
    let mut cache = f.cache.map(|c| c.w());
    let nblk = blocks(s);
    let block = h.div_ceil(nblk);
    let mut scratch = be.scratch.lock().unwrap();
    scratch.resize(m * nblk * b * s.cell.gates().max(s.cell.cache_width()) * block, T::ZERO);
    let ctx = Fwd {
        s,
        t,
        xp: &xp[f.xp.range()],
        bias: &bias[f.b_hh.range()],
        wt: &wt,
        hs: Shared::new(&mut hs[f.hs.range()]),
        cs: cs.as_mut().map(|c| Shared::new(&mut c[f.cs.unwrap().range()])),
        cache: cache.as_mut().map(|c| Shared::new(&mut c[f.cache.unwrap().range()])),
        scratch: Shared::new(&mut scratch),
        block,
    };
    run_tasks(m * nblk, |i| {
        let (md, blk) = (i / nblk, i % nblk);
        forward_task(&ctx, md, blk * block, ((blk + 1) * block).min(h));
    });
}

simd_dispatch!(forward_task, forward_task_body, Fwd);

/// Units `j0..j1` of module `md`: `a = xp[t] + b_hh + hs[t]·W_hhᵀ`, the gates, `hs[t+1]`
/// (LSTM `cs[t+1]`), and the activations into `cache[t]`.
#[inline(always)]
fn forward_task_body<T: Scalar>(ctx: &Fwd<'_, T>, md: usize, j0: usize, j1: usize) {
    let Fwd { s, t, .. } = *ctx;
    let (tt, b, h, gh, g, cw) = (s.steps, s.batch, s.hidden, s.gh(), s.cell.gates(), s.cell.cache_width());
    let wd = g.max(cw); // scratch blocks per row: the G products, then the cache's extra one (GRU)
    let n = j1 - j0;
    let task = md * h.div_ceil(ctx.block) + j0 / ctx.block;
    let row_of = |md: usize, t: usize| (md * (tt + 1) + t) * b * h; // in hs and cs
                                                                    // SAFETY (all `get`/`get_mut` below): this task alone touches units j0..j1 of module md at
                                                                    // step t+1 and its scratch; hs[t] and cs[t] are only read during the step.
    let a = unsafe { ctx.scratch.get_mut(task * b * wd * ctx.block, b * wd * n) };
    let h_prev = unsafe { ctx.hs.get(row_of(md, t), b * h) };
    for k in 0..g {
        // SAFETY: bounds are the shapes check_forward verified; `a` is this task's scratch.
        unsafe {
            T::gemm_raw(
                b,
                h,
                n,
                T::ONE,
                h_prev.as_ptr(),
                h as isize,
                1,
                ctx.wt[md * h * gh + k * h + j0..].as_ptr(),
                gh as isize,
                1,
                T::ZERO,
                a[k * n..].as_mut_ptr(),
                (wd * n) as isize,
                1,
            );
        }
    }
    let bias = |k: usize| &ctx.bias[md * gh + k * h + j0..][..n];
    for r in 0..b {
        let xo = ((md * tt + t) * b + r) * gh + j0;
        let x = |k: usize| &ctx.xp[xo + k * h..][..n];
        let ar = &mut a[r * wd * n..(r + 1) * wd * n];
        let hn = unsafe { ctx.hs.get_mut(row_of(md, t + 1) + r * h + j0, n) };
        match s.cell {
            Cell::Lstm => {
                let cs = ctx.cs.unwrap();
                let c_prev = unsafe { cs.get(row_of(md, t) + r * h + j0, n) };
                let c_next = unsafe { cs.get_mut(row_of(md, t + 1) + r * h + j0, n) };
                let (ai, rest) = ar.split_at_mut(n);
                let (af, rest) = rest.split_at_mut(n);
                let (ag, ao) = rest.split_at_mut(n);
                let (x, bias) = ([x(0), x(1), x(2), x(3)], [bias(0), bias(1), bias(2), bias(3)]);
                lstm_units(ai, af, ag, ao, x, bias, c_prev, c_next, hn);
            }
            Cell::Gru => {
                let hp = &h_prev[r * h + j0..][..n];
                let (ar_, rest) = ar.split_at_mut(n);
                let (az, rest) = rest.split_at_mut(n);
                let (an, a_rec) = rest.split_at_mut(n);
                let (x, bias) = ([x(0), x(1), x(2)], [bias(0), bias(1), bias(2)]);
                gru_units(ar_, az, an, a_rec, x, bias, hp, hn);
            }
            Cell::Vrnn => {
                vrnn_units(ar, x(0), bias(0), hn);
            }
        }
        if let Some(cache) = ctx.cache {
            let co = ((md * tt + t) * b + r) * cw * h + j0;
            for k in 0..cw {
                unsafe { cache.get_mut(co + k * h, n) }.copy_from_slice(&ar[k * n..(k + 1) * n]);
            }
        }
    }
}

/// Everything a backward task reads and writes (slices of whole tensor views).
struct Bwd<'a, T> {
    s: &'a RnnShape,
    t: usize,
    dh_out: &'a [T],
    mask: Option<&'a [T]>,
    w: &'a [T],
    hs: &'a [T],
    cs: Option<&'a [T]>,
    cache: &'a [T],
    dxp: Shared<T>,
    da: Option<Shared<T>>,
    carry: Shared<T>,
    /// per task `[B, units]`
    scratch: Shared<T>,
    block: usize,
}

pub(super) fn step_backward<T: Scalar>(be: &CpuBackend<T>, s: &RnnShape, t: usize, g: &RnnBackward<CpuTensor<T>>) {
    s.check_backward(t, g);
    let (m, b, h) = (s.modules, s.batch, s.hidden);
    let (dh_out, w, hs, cache) = (g.dh_out.r(), g.w_hh.r(), g.hs.r(), g.cache.r());
    let mask = g.mask.map(|m| m.r());
    let cs = g.cs.map(|c| c.r());
    let mut dxp = g.dxp.w();
    let mut da = g.da.map(|d| d.w());
    let mut carry = g.carry.w();
    let nblk = blocks(s);
    let block = h.div_ceil(nblk);
    let mut scratch = be.scratch.lock().unwrap();
    scratch.resize(m * nblk * b * block, T::ZERO);
    let ctx = Bwd {
        s,
        t,
        dh_out: &dh_out[g.dh_out.range()],
        mask: mask.as_ref().map(|v| &v[g.mask.unwrap().range()]),
        w: &w[g.w_hh.range()],
        hs: &hs[g.hs.range()],
        cs: cs.as_ref().map(|v| &v[g.cs.unwrap().range()]),
        cache: &cache[g.cache.range()],
        dxp: Shared::new(&mut dxp[g.dxp.range()]),
        da: da.as_mut().map(|v| Shared::new(&mut v[g.da.unwrap().range()])),
        carry: Shared::new(&mut carry[g.carry.range()]),
        scratch: Shared::new(&mut scratch),
        block,
    };
    run_tasks(m * nblk, |i| {
        let (md, blk) = (i / nblk, i % nblk);
        backward_task(&ctx, md, blk * block, ((blk + 1) * block).min(h));
    });
}

// The gate loops take their slices as separate arguments: `&mut` arguments tell the compiler
// that nothing overlaps, which it needs to vectorise loops over this many pointers (also once
// inlined).

/// LSTM units: the products `a*` (turned into the activations i, f, g, o), input projections
/// `x` and biases `bias` of the four gates, `c_prev` → `c`, output `h`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lstm_units<T: Scalar>(
    ai: &mut [T],
    af: &mut [T],
    ag: &mut [T],
    ao: &mut [T],
    x: [&[T]; 4],
    bias: [&[T]; 4],
    c_prev: &[T],
    c: &mut [T],
    h: &mut [T],
) {
    let n = h.len();
    let (ai, af, ag, ao, c_prev, c) =
        (&mut ai[..n], &mut af[..n], &mut ag[..n], &mut ao[..n], &c_prev[..n], &mut c[..n]);
    let [xi, xf, xg, xo] = x.map(|v| &v[..n]);
    let [bi, bf, bg, bo] = bias.map(|v| &v[..n]);
    for j in 0..n {
        let i = (xi[j] + bi[j] + ai[j]).sigmoid();
        let f = (xf[j] + bf[j] + af[j]).sigmoid();
        let g = (xg[j] + bg[j] + ag[j]).act_tanh();
        let o = (xo[j] + bo[j] + ao[j]).sigmoid();
        let cj = f * c_prev[j] + i * g;
        c[j] = cj;
        h[j] = o * cj.act_tanh();
        (ai[j], af[j], ag[j], ao[j]) = (i, f, g, o);
    }
}

/// GRU units: the products `a*` become r, z, n and `a_rec` the recurrent part of n,
/// `W_hn·h + b_hn` (PyTorch puts b_hn inside the reset product); `h_prev` → `h`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gru_units<T: Scalar>(
    ar: &mut [T],
    az: &mut [T],
    an: &mut [T],
    a_rec: &mut [T],
    x: [&[T]; 3],
    bias: [&[T]; 3],
    h_prev: &[T],
    h: &mut [T],
) {
    let n = h.len();
    let (ar, az, an, a_rec, h_prev) = (&mut ar[..n], &mut az[..n], &mut an[..n], &mut a_rec[..n], &h_prev[..n]);
    let [xr, xz, xn] = x.map(|v| &v[..n]);
    let [br, bz, bn] = bias.map(|v| &v[..n]);
    for j in 0..n {
        let r = (xr[j] + br[j] + ar[j]).sigmoid();
        let z = (xz[j] + bz[j] + az[j]).sigmoid();
        let rec = bn[j] + an[j];
        let nn = (xn[j] + r * rec).act_tanh();
        h[j] = (T::ONE - z) * nn + z * h_prev[j];
        (ar[j], az[j], an[j], a_rec[j]) = (r, z, nn, rec);
    }
}

#[inline(always)]
fn vrnn_units<T: Scalar>(a: &[T], x: &[T], bias: &[T], h: &mut [T]) {
    let n = h.len();
    let (a, x, bias) = (&a[..n], &x[..n], &bias[..n]);
    for j in 0..n {
        h[j] = (x[j] + bias[j] + a[j]).act_tanh();
    }
}

simd_dispatch!(backward_task, backward_task_body, Bwd);

/// Units `j0..j1` of module `md`: `dh = mask·dh_out[t] + da[t+1]·W_hh`, then the gate
/// gradients into `dxp[t]` (GRU also `da[t]`) and the new `carry`.
#[inline(always)]
fn backward_task_body<T: Scalar>(ctx: &Bwd<'_, T>, md: usize, j0: usize, j1: usize) {
    let Bwd { s, t, .. } = *ctx;
    let (tt, b, h, gh, cw) = (s.steps, s.batch, s.hidden, s.gh(), s.cell.cache_width());
    let n = j1 - j0;
    let task = md * h.div_ceil(ctx.block) + j0 / ctx.block;
    // SAFETY (all `get`/`get_mut` below): this task alone touches units j0..j1 of module md at
    // step t (dxp, da, carry) and its scratch; step t+1 is only read during the step.
    let dh = unsafe { ctx.scratch.get_mut(task * b * ctx.block, b * n) };
    if t + 1 < tt {
        let rec = ctx.da.unwrap_or(ctx.dxp);
        let src = unsafe { rec.get((md * tt + t + 1) * b * gh, b * gh) };
        // SAFETY: bounds are the shapes check_backward verified; `dh` is this task's scratch.
        unsafe {
            T::gemm_raw(
                b,
                gh,
                n,
                T::ONE,
                src.as_ptr(),
                gh as isize,
                1,
                ctx.w[md * gh * h + j0..].as_ptr(),
                h as isize,
                1,
                T::ZERO,
                dh.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    } else {
        dh.fill(T::ZERO);
    }
    for r in 0..b {
        let mr = ctx.mask.map(|mk| mk[t * b + r]).unwrap_or(T::ONE);
        let dh_out = &ctx.dh_out[((md * tt + t) * b + r) * h + j0..][..n];
        let dh = &dh[r * n..(r + 1) * n];
        let ci = ((md * tt + t) * b + r) * cw * h + j0;
        let gate = |k: usize| &ctx.cache[ci + k * h..][..n];
        let xi = ((md * tt + t) * b + r) * gh + j0;
        let dx = |k: usize| unsafe { ctx.dxp.get_mut(xi + k * h, n) };
        let carry = unsafe { ctx.carry.get_mut((md * b + r) * h + j0, n) };
        let so = ((md * (tt + 1) + t) * b + r) * h + j0; // hs[t], cs[t] (hs[t+1] is b·h further)
        match s.cell {
            Cell::Lstm => {
                let cs = ctx.cs.unwrap();
                let (c_prev, c) = (&cs[so..][..n], &cs[so + b * h..][..n]);
                let gates = [gate(0), gate(1), gate(2), gate(3)];
                lstm_grads(dh, mr, dh_out, gates, c_prev, c, carry, dx(0), dx(1), dx(2), dx(3));
            }
            Cell::Gru => {
                let da = ctx.da.unwrap();
                // SAFETY: as dx, in da
                let da = |k: usize| unsafe { da.get_mut(xi + k * h, n) };
                let gates = [gate(0), gate(1), gate(2), gate(3)];
                let hp = &ctx.hs[so..][..n];
                gru_grads(dh, mr, dh_out, gates, hp, carry, dx(0), dx(1), dx(2), da(0), da(1), da(2));
            }
            Cell::Vrnn => {
                let y = &ctx.hs[so + b * h..][..n];
                let dv = dx(0);
                for j in 0..n {
                    let d = dh[j] + mr * dh_out[j];
                    dv[j] = d * (T::ONE - y[j] * y[j]);
                }
            }
        }
    }
}

/// LSTM gate gradients of one row: `dh + mask·dh_out` is the gradient of h, `gates` the cached
/// i, f, g, o; `carry` holds dc of the step after and becomes this step's.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lstm_grads<T: Scalar>(
    dh: &[T],
    mask: T,
    dh_out: &[T],
    gates: [&[T]; 4],
    c_prev: &[T],
    c: &[T],
    carry: &mut [T],
    di: &mut [T],
    df: &mut [T],
    dg: &mut [T],
    d_o: &mut [T],
) {
    let n = carry.len();
    let (dh, dh_out, c_prev, c) = (&dh[..n], &dh_out[..n], &c_prev[..n], &c[..n]);
    let [gi, gf, gg, go] = gates.map(|v| &v[..n]);
    let (di, df, dg, d_o) = (&mut di[..n], &mut df[..n], &mut dg[..n], &mut d_o[..n]);
    for j in 0..n {
        let d = dh[j] + mask * dh_out[j];
        let (i, f, g, o) = (gi[j], gf[j], gg[j], go[j]);
        let tc = c[j].act_tanh();
        let dc = carry[j] + d * o * (T::ONE - tc * tc);
        di[j] = dc * g * i * (T::ONE - i);
        df[j] = dc * c_prev[j] * f * (T::ONE - f);
        dg[j] = dc * i * (T::ONE - g * g);
        d_o[j] = d * tc * o * (T::ONE - o);
        carry[j] = dc * f;
    }
}

/// GRU gate gradients of one row (`gates`: cached r, z, n and the recurrent part of n):
/// `dxp` gets the pre-activation gradients, `da` those of `h·W_hhᵀ + b_hh` (n: times r).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gru_grads<T: Scalar>(
    dh: &[T],
    mask: T,
    dh_out: &[T],
    gates: [&[T]; 4],
    h_prev: &[T],
    carry: &mut [T],
    dxr: &mut [T],
    dxz: &mut [T],
    dxn: &mut [T],
    dar: &mut [T],
    daz: &mut [T],
    dan: &mut [T],
) {
    let n = carry.len();
    let (dh, dh_out, h_prev) = (&dh[..n], &dh_out[..n], &h_prev[..n]);
    let [gr, gz, gn, grec] = gates.map(|v| &v[..n]);
    let (dxr, dxz, dxn) = (&mut dxr[..n], &mut dxz[..n], &mut dxn[..n]);
    let (dar, daz, dan) = (&mut dar[..n], &mut daz[..n], &mut dan[..n]);
    for j in 0..n {
        let d = dh[j] + mask * dh_out[j] + carry[j];
        let (r, z, nn, rec) = (gr[j], gz[j], gn[j], grec[j]);
        let dn = d * (T::ONE - z) * (T::ONE - nn * nn);
        let dz = d * (h_prev[j] - nn) * z * (T::ONE - z);
        let dr = dn * rec * r * (T::ONE - r);
        (dxr[j], dxz[j], dxn[j]) = (dr, dz, dn);
        (dar[j], daz[j], dan[j]) = (dr, dz, dn * r);
        carry[j] = d * z;
    }
}
