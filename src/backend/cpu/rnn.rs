//! The CPU twin of `shaders/rnn.wgsl`: a recurrent layer's steps forward and its BPTT steps
//! backward, one call per unroll.
//!
//! Each step is cut into tasks of (module, block of hidden units): a task does the recurrent
//! product of its units with the GEMM, then their gate math as plain loops over units, in the
//! same order as the shader (the forward's in f32 on AVX-512 or AVX2: the same loops
//! hand-vectorised, `simd`). With several threads, each has the same share of every step's
//! tasks (its weights stay in its cache) and takes over the others' when they are late; a step
//! starts when the previous one's tasks are all done. Tasks write disjoint units, and nothing a
//! task writes is read by another task of the same step: that is what makes the shared buffers
//! below sound.
//!
//! The forward product `h·W_hhᵀ` reads a transposed copy of W_hh, the backward product `da·W_hh`
//! a copy of W_hh, both packed per task (`CpuBackend::packed`, cached by the backend until the
//! weights are written): at B = 10 rows the GEMM is 3-4x faster with its right operand `[K, N]`
//! than with it as Bᵀ, and each task's weights are contiguous (see `Plan`).

use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

// the hand-vectorised gate kernels exist on x86-64 only
#[cfg(target_arch = "x86_64")]
use super::simd;
use super::{CpuBackend, CpuTensor, Pack, Scalar, GEMM_COLS};
use crate::backend::{Cell, RnnBackward, RnnForward, RnnShape, TensorView};

/// A buffer the step threads share (see the module note for why this is sound).
#[derive(Clone, Copy)]
struct Shared<T>(*mut T, usize);

// SAFETY: the tasks of a step touch disjoint ranges (module note).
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
    /// Rows `row` apart from `start` on, for `simd` to write (f32: the caller checks `T`).
    #[cfg(target_arch = "x86_64")]
    fn rows(&self, start: usize, row: usize) -> simd::Rows {
        assert!(start <= self.1);
        // SAFETY: in bounds (checked); `simd` checks the rows it writes against `len`
        simd::Rows { ptr: unsafe { self.0.add(start) }.cast(), len: self.1 - start, row }
    }
    /// SAFETY: nobody else reads or writes `start..start + len` while the slice lives.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get_mut(&self, start: usize, len: usize) -> &mut [T] {
        assert!(start + len <= self.1);
        std::slice::from_raw_parts_mut(self.0.add(start), len)
    }
}

/// How each step is cut: every module's units in `blocks` blocks of at most `block` units,
/// task `i` being block `i % blocks` of module `i / blocks`; run on up to `threads` threads.
///
/// The recurrent weights are read in packed copies with each task's weights contiguous
/// (`CpuBackend::packed`): a thread's share then spreads over all of its L2's sets (the
/// `[H, G·H]` layout put every task's rows 4 KiB apart, half the sets of a 1 MiB L2 for
/// half a row). When a thread's share of a step's weights is more than half its L2 (one
/// thread on one 2x256 LSTM with 1 MiB of L2, or several modules), its tasks are made small
/// (about L2/8 each, `GEMM_COLS` units at least): run in reverse every other step, the ones
/// last run are still in cache.
/// Every product is made of the same `GEMM_COLS`-column calls whatever the blocks, so the
/// results do not depend on the plan (threads, modules, cache size).
pub(super) struct Plan {
    threads: usize,
    modules: usize,
    blocks: usize,
    pub(super) block: usize,
    hidden: usize,
}

impl Plan {
    fn new<T>(s: &RnnShape, steps: usize) -> Plan {
        let pool = rayon::current_num_threads();
        let l2 = super::l2_bytes();
        let module_bytes = s.gh() * s.hidden * std::mem::size_of::<T>();
        let work = s.modules * s.batch * s.gh() * s.hidden;
        // Threads only pay on long unrolls of big steps: a step of B·G·H·H = 2.6M multiply-adds
        // takes ~50 µs, starting the threads about as long, once per unroll. Several small
        // modules (seeds) go to the threads whole, from a quarter of that.
        let big = work >= 1 << 20 && steps >= 8;
        let many = s.modules >= 2 && work >= 1 << 18 && steps >= 8;
        let threads = if big || many { pool } else { 1 };
        // No block is ever under GEMM_COLS units: narrower ones run gemm's narrower, slower
        // microkernels (1 MiB L2, 32-unit tasks: the one-thread unroll 1.12-1.36x; session 11).
        let max_blocks = s.hidden / GEMM_COLS;
        // about 4 tasks per thread so that shares even out
        let mut blocks = if threads == 1 { 1 } else { (4 * threads).div_ceil(s.modules).min(max_blocks).max(1) };
        // a thread's weights past half its L2: tasks of about L2/8
        // (one thread runs the modules one after the other: one module's weights stay in cache)
        let resident = if threads == 1 { module_bytes } else { s.modules * module_bytes / threads };
        if resident > l2 / 2 {
            blocks = blocks.max(module_bytes.div_ceil(l2 / 8).min(max_blocks).max(1));
        }
        let threads = threads.min(s.modules * blocks);
        Plan { threads, modules: s.modules, blocks, block: s.hidden.div_ceil(blocks), hidden: s.hidden }
    }
    fn tasks(&self) -> usize {
        self.modules * self.blocks
    }
    /// Module and units of task `i`.
    fn task(&self, i: usize) -> (usize, Range<usize>) {
        let blk = i % self.blocks;
        (i / self.blocks, blk * self.block..((blk + 1) * self.block).min(self.hidden))
    }
}

/// Runs `task(t, i, scratch)` for every task `i` of every step `t` in `steps`, step after step,
/// on `plan.threads` of rayon's threads (each with its own `scratch()`): one leads, the others
/// help. All are pool threads, so that no idle pool thread competes with them for a core.
///
/// Each thread has a share of every step's tasks, the same at every step so that its weights
/// stay in its cache, and it takes the others' once its own are done: a helper that the OS has
/// put aside (the machine is shared) delays the lead only while it holds a task, never because
/// it is late. Only the lead waits for a step to finish; helpers spin in between, since a step
/// is shorter than waking a sleeping thread.
fn run_steps<S>(
    plan: &Plan,
    steps: impl Iterator<Item = usize> + Send,
    scratch: impl Fn() -> S + Sync,
    task: impl Fn(usize, usize, &mut S) + Sync,
) {
    let n = plan.tasks();
    // A thread's tasks `first..end` of the k-th step, in reverse every other step: what the
    // last tasks of a step read (their weights) is then still in cache for the next step even
    // when a thread's weights are more than its cache holds (5 modules: 2.5 MB a thread).
    let serpentine =
        |k: u64, first: usize, end: usize| (first..end).map(move |i| if k % 2 == 1 { first + end - 1 - i } else { i });
    if plan.threads == 1 {
        let mut sc = scratch();
        // Several modules (twin critics, seeds) one after the other, each through all its
        // steps: the modules do not depend on each other, and one module's weights stay in
        // the L2 from step to step where all of them, step after step, would not (twin
        // critics, 2 x 1 MB a layer: their unroll 0.87-0.95x, RSAC 0.92-0.94x; session 10).
        if plan.modules > 1 {
            let steps: Vec<usize> = steps.collect();
            let per = n / plan.modules;
            for md in 0..plan.modules {
                for (k, &t) in (0..).zip(&steps) {
                    for i in serpentine(k, md * per, (md + 1) * per) {
                        task(t, i, &mut sc);
                    }
                }
            }
            return;
        }
        for (k, t) in (0..).zip(steps) {
            for i in serpentine(k, 0, n) {
                task(t, i, &mut sc);
            }
        }
        return;
    }
    // `step` = k << 32 | t for the k-th step of the unroll (k = 0: none yet); task i is taken
    // for step k by moving `claimed[i]` from k − 1 to k; `done` counts the step's finished tasks
    let step = AtomicU64::new(0);
    let claimed: Vec<AtomicU64> = (0..n).map(|_| AtomicU64::new(0)).collect();
    let done = AtomicUsize::new(0);
    let (finished, failed) = (AtomicBool::new(false), AtomicBool::new(false));
    // thread w's tasks, then the others'
    let work = |k: u64, t: usize, w: usize, sc: &mut S| {
        let (first, end) = (w * n / plan.threads, (w + 1) * n / plan.threads);
        for i in serpentine(k, first, end).chain(end..n).chain(0..first) {
            if claimed[i].compare_exchange(k - 1, k, Ordering::AcqRel, Ordering::Relaxed).is_ok() {
                task(t, i, sc);
                done.fetch_add(1, Ordering::Release);
            }
        }
    };
    rayon::scope(|sc| {
        for w in 1..plan.threads {
            let (work, scratch, step, finished, failed) = (&work, &scratch, &step, &finished, &failed);
            sc.spawn(move |_| {
                let _guard = SetOnPanic(failed);
                let mut s = scratch();
                let (mut seen, mut idle) = (0, 0u32);
                while !finished.load(Ordering::Acquire) && !failed.load(Ordering::Relaxed) {
                    let c = step.load(Ordering::Acquire);
                    if c >> 32 != seen {
                        (seen, idle) = (c >> 32, 0);
                        work(seen, (c & 0xffff_ffff) as usize, w, &mut s);
                    } else if idle < 1000 {
                        idle += 1;
                        std::hint::spin_loop();
                    } else {
                        // no new step for a while: the lead is slow (busy machine) or alone;
                        // being late costs nothing here, so leave the core to others
                        std::thread::yield_now();
                    }
                }
            });
        }
        let _guard = SetOnPanic(&failed);
        let _finish = SetOnDrop(&finished);
        let mut s = scratch();
        for (k, t) in (1..).zip(steps) {
            done.store(0, Ordering::Relaxed);
            step.store(k << 32 | t as u64, Ordering::Release);
            work(k, t, 0, &mut s);
            let mut spins = 0u32;
            let waiting = std::time::Instant::now();
            while done.load(Ordering::Acquire) < n {
                assert!(!failed.load(Ordering::Relaxed), "rnn: a step thread panicked");
                std::hint::spin_loop();
                spins += 1;
                // A task lasts tens of microseconds: a helper this late lost its core to another
                // process. The lead then goes on alone (helpers stop at their next look), so a
                // busy machine costs one such wait per unroll, not one per step.
                if spins.is_multiple_of(256) && waiting.elapsed() > std::time::Duration::from_millis(1) {
                    finished.store(true, Ordering::Release);
                }
            }
        }
    });
}

/// Sets its flag when dropped during a panic: no thread then waits for the one unwinding.
struct SetOnPanic<'a>(&'a AtomicBool);

impl Drop for SetOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(true, Ordering::Relaxed);
        }
    }
}

/// Sets its flag when dropped (the helpers' signal to stop, also when the lead unwinds).
struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Defines `$name` with the arguments of `$body` (an `#[inline(always)]` fn generic over `T`
/// and `FMA`), which calls a copy of `$body` compiled for AVX-512 or AVX2+FMA when the CPU has
/// them: the activations then run 16 or 8 lanes wide (the portable x86-64 build has SSE2 only)
/// with their polynomials in fused multiply-adds. In f32 the forward's gate loops hand over to
/// the kernels of `simd` on both; each copy rounds the activations its own way, within 3 ulp.
macro_rules! multiversion {
    (fn $name:ident($($arg:ident: $ty:ty),*) => $body:ident) => {
        fn $name<T: Scalar>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512<T: Scalar>($($arg: $ty),*) {
                    $body::<T, true>($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<T: Scalar>($($arg: $ty),*) {
                    $body::<T, true>($($arg),*)
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `avx512` was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: as above
                    return unsafe { avx2($($arg),*) };
                }
            }
            // aarch64 always has FMA
            $body::<T, { cfg!(any(target_arch = "aarch64", target_feature = "fma")) }>($($arg),*)
        }
    };
}

/// A layer's input, for the forward steps to project themselves (`Backend::rnn_layer_forward`).
pub(super) struct Input<'a, T> {
    /// `[Mx, T·B, in]`, Mx = 1 (shared by the modules) or M
    pub x: &'a CpuTensor<T>,
    /// `[M, G·H, in]`
    pub w_ih: &'a CpuTensor<T>,
    /// `[M, G·H]`, when the projection has a bias (GRU)
    pub b_ih: Option<&'a CpuTensor<T>>,
}

/// The input and its weights as the steps read them.
struct Folded<'a, T> {
    x: &'a [T],
    /// of `x`: T·B·in, or 0 when the modules share it
    module_stride: usize,
    width: usize,
    /// `W_ihᵀ` `[M, in, G·H]`
    wt: &'a [T],
    b_ih: Option<&'a [T]>,
}

/// Everything the forward steps read and write (slices of whole tensor views, so indices are
/// relative to the views).
struct Fwd<'a, T> {
    s: &'a RnnShape,
    /// the projections `xp`, unless `input` is there
    xp: &'a [T],
    input: Option<Folded<'a, T>>,
    bias: &'a [T],
    /// packed `W_hhᵀ` (`Pack::Forward`)
    wt: &'a [T],
    /// its panels' strip width (`Scalar::step_strip`, read once per unroll)
    strip: usize,
    hs: Shared<T>,
    cs: Option<Shared<T>>,
    cache: Option<Shared<T>>,
}

/// Forward steps `steps` (in order): `a = xp[t] + b_hh + hs[t]·W_hhᵀ`, the gates, `hs[t+1]`
/// (LSTM `cs[t+1]`), and the activations into `cache[t]` if there is one. With `input`, each
/// task projects its units' `xp[t]` from the input itself, into its scratch (`xp` is not read):
/// a narrow input's projection then never goes through memory (`CpuBackend::rnn_layer_forward`).
pub(super) fn forward<T: Scalar>(
    be: &CpuBackend<T>,
    s: &RnnShape,
    steps: Range<usize>,
    f: &RnnForward<CpuTensor<T>>,
    input: Option<Input<'_, T>>,
) {
    if steps.is_empty() {
        return;
    }
    s.check_forward(steps.end - 1, f);
    let (m, h, gh) = (s.modules, s.hidden, s.gh());
    let plan = Plan::new::<T>(s, steps.len());
    let wt = be.packed(f.w_hh, m, gh, h, Pack::Forward(s.cell.gates()), plan.block);
    let (xp, bias) = (f.xp.r(), f.b_hh.r());
    let x = input.as_ref().map(|i| i.x.r());
    let b_ih = input.as_ref().and_then(|i| i.b_ih.map(|b| b.r()));
    // W_ihᵀ per module (a few KB for the narrow inputs folded here), cached like W_hh's copies
    let (width, w_ih_t) = match &input {
        Some(i) => {
            let width = i.w_ih.len() / (m * gh);
            assert_eq!(i.w_ih.len(), m * gh * width, "rnn w_ih: {:?} for {s:?}", i.w_ih.shape);
            (width, be.packed(i.w_ih, m, gh, width, Pack::Transposed, width))
        }
        None => (0, Default::default()),
    };
    let folded = input.as_ref().map(|i| {
        let per_module = s.steps * s.batch * width;
        let mx = i.x.len() / per_module.max(1);
        assert!(i.x.len() == mx * per_module && (mx == 1 || mx == m), "rnn input: {:?} for {s:?}", i.x.shape);
        if let Some(b) = i.b_ih {
            assert_eq!(b.len(), m * gh, "rnn b_ih: {:?} for {s:?}", b.shape);
        }
        Folded {
            x: &x.as_ref().unwrap()[i.x.range()],
            module_stride: if mx == 1 { 0 } else { per_module },
            width,
            wt: &w_ih_t,
            b_ih: b_ih.as_ref().map(|g| &g[i.b_ih.unwrap().range()]),
        }
    });
    let mut hs = f.hs.w();
    let mut cs = f.cs.map(|c| c.w());
    let mut cache = f.cache.map(|c| c.w());
    let ctx = Fwd {
        s,
        xp: &xp[f.xp.range()],
        input: folded,
        bias: &bias[f.b_hh.range()],
        wt: &wt,
        strip: T::step_strip(),
        hs: Shared::new(&mut hs[f.hs.range()]),
        cs: cs.as_mut().map(|c| Shared::new(&mut c[f.cs.unwrap().range()])),
        cache: cache.as_mut().map(|c| Shared::new(&mut c[f.cache.unwrap().range()])),
    };
    // per row the G products, then the cache's extra block (GRU); then one row's projections
    let width = (s.batch * s.cell.gates().max(s.cell.cache_width()) + s.cell.gates()) * plan.block;
    run_steps(
        &plan,
        steps,
        || super::Aligned::zeros(width),
        |t, i, scratch| {
            let (md, units) = plan.task(i);
            forward_task(&ctx, t, md, units, scratch)
        },
    );
}

multiversion!(fn forward_task(ctx: &Fwd<'_, T>, t: usize, md: usize, units: Range<usize>, scratch: &mut [T]) => forward_task_body);

/// Units `units` of module `md` at step `t`.
#[inline(always)]
fn forward_task_body<T: Scalar, const FMA: bool>(
    ctx: &Fwd<'_, T>,
    t: usize,
    md: usize,
    units: Range<usize>,
    scratch: &mut [T],
) {
    let s = ctx.s;
    let (tt, b, h, gh, g, cw) = (s.steps, s.batch, s.hidden, s.gh(), s.cell.gates(), s.cell.cache_width());
    let (j0, n) = (units.start, units.len());
    let wd = g.max(cw);
    let (a, rest) = scratch.split_at_mut(b * wd * n);
    let xs = &mut rest[..g * n];
    // row 0 of hs[t] and cs[t]
    let state = |md: usize, t: usize| (md * (tt + 1) + t) * b * h;
    // SAFETY (every `get`, `get_mut` below): this task alone writes `units` of module md at
    // step t+1; step t is only read.
    let h_prev = unsafe { ctx.hs.get(state(md, t), b * h) };
    // This step's input projections of this task's units, into L2 while the products run:
    // each row's are one 4 KiB page, which the hardware prefetchers do not run ahead into
    // (twin critics: 3 % off the forward, 1 % off the one-thread RSAC update; session 8).
    #[cfg(target_arch = "x86_64")]
    if ctx.input.is_none() {
        let line = 64 / std::mem::size_of::<T>();
        for r in 0..b {
            for k in 0..g {
                let row = &ctx.xp[((md * tt + t) * b + r) * gh + k * h + j0..][..n];
                for j in (0..n).step_by(line) {
                    // SAFETY: a prefetch has no effect on memory
                    unsafe {
                        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(row[j..].as_ptr().cast())
                    };
                }
            }
        }
    }
    // this task's panel: a [H][nc] matrix per gate and GEMM_COLS columns, in strips (`Pack::Forward`)
    let panel = &ctx.wt[md * h * gh + j0 * gh..][..h * g * n];
    // counted where they run, so that `multiply_adds` also checks that the tasks cover every unit once
    super::count::add(b * (h + ctx.input.as_ref().map_or(0, |i| i.width)) * g * n);
    for k in 0..g {
        for c0 in (0..n).step_by(GEMM_COLS) {
            let nc = GEMM_COLS.min(n - c0);
            // SAFETY: bounds are the shapes check_forward verified; `a` is this thread's scratch.
            unsafe {
                T::step_product(
                    b,
                    h,
                    nc,
                    h_prev.as_ptr(),
                    h,
                    panel[(k * n + c0) * h..].as_ptr(),
                    ctx.strip,
                    a[k * n + c0..].as_mut_ptr(),
                    wd * n,
                )
            };
        }
    }
    // f32 on AVX-512 or AVX2: the gates of every row in one call, a narrow first-layer input
    // projected there too (one call per row and a separate projection: the one-thread LSTM
    // forward 1.17x as long on a 1 MiB-L2 Zen 5; session 13)
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = simd::is_f32::<T>().then(simd::Isa::detect).flatten() {
        let f = simd::f32s::<T>;
        let input = match &ctx.input {
            None => simd::TaskInput::Projected { xp: &f(ctx.xp)[(md * tt + t) * b * gh + j0..], row: gh, gate: h },
            Some(inp) => simd::TaskInput::Folded {
                x: &f(inp.x)[md * inp.module_stride + t * b * inp.width..],
                width: inp.width,
                w: &f(inp.wt)[md * inp.width * gh + j0..],
                w_in: gh,
                gate: h,
                b_ih: inp.b_ih.map(|bi| &f(bi)[md * gh + j0..]),
            },
        };
        let prev_len = (b - 1) * h + n;
        // SAFETY: the CPU has `isa`; step t is only read, and units `units` of step t+1
        // (and of the cache's step t) are this task's alone
        unsafe {
            let (prev, c) = match s.cell {
                Cell::Lstm => {
                    let cs = ctx.cs.as_ref().unwrap();
                    (cs.get(state(md, t) + j0, prev_len), Some(cs.rows(state(md, t + 1) + j0, h)))
                }
                Cell::Gru => (ctx.hs.get(state(md, t) + j0, prev_len), None),
                Cell::Vrnn => (&[][..], None),
            };
            simd::gates_task::<{ simd::GATE_GROUP }>(
                isa,
                s.cell,
                b,
                n,
                f(a),
                wd * n,
                &input,
                &f(ctx.bias)[md * gh + j0..],
                h,
                f(prev),
                c,
                ctx.hs.rows(state(md, t + 1) + j0, h),
                ctx.cache.filter(|_| cw > 0).map(|c| c.rows((md * tt + t) * b * cw * h + j0, cw * h)),
            )
        };
        return;
    }
    let bias = |k: usize| &ctx.bias[md * gh + k * h + j0..][..n];
    for r in 0..b {
        // this row's projections (start, gate stride): from xp, or made here from the input
        let (xv, xo, stride): (&[T], usize, usize) = match &ctx.input {
            None => (ctx.xp, ((md * tt + t) * b + r) * gh + j0, h),
            Some(inp) => {
                project_row(inp, md, t * b + r, gh, h, j0, xs);
                (xs, 0, n)
            }
        };
        let x = |k: usize| &xv[xo + k * stride..][..n];
        let ar = &mut a[r * wd * n..(r + 1) * wd * n];
        let hn = unsafe { ctx.hs.get_mut(state(md, t + 1) + r * h + j0, n) };
        match s.cell {
            Cell::Lstm => {
                let cs = ctx.cs.unwrap();
                let c_prev = unsafe { cs.get(state(md, t) + r * h + j0, n) };
                let c_next = unsafe { cs.get_mut(state(md, t + 1) + r * h + j0, n) };
                let (ai, rest) = ar.split_at_mut(n);
                let (af, rest) = rest.split_at_mut(n);
                let (ag, ao) = rest.split_at_mut(n);
                let (x, bias) = ([x(0), x(1), x(2), x(3)], [bias(0), bias(1), bias(2), bias(3)]);
                lstm_units::<T, FMA>(ai, af, ag, ao, x, bias, c_prev, c_next, hn);
            }
            Cell::Gru => {
                let hp = &h_prev[r * h + j0..][..n];
                let (ar_, rest) = ar.split_at_mut(n);
                let (az, rest) = rest.split_at_mut(n);
                let (an, a_rec) = rest.split_at_mut(n);
                let (x, bias) = ([x(0), x(1), x(2)], [bias(0), bias(1), bias(2)]);
                gru_units::<T, FMA>(ar_, az, an, a_rec, x, bias, hp, hn);
            }
            Cell::Vrnn => vrnn_units::<T, FMA>(ar, x(0), bias(0), hn),
        }
        if let Some(cache) = ctx.cache {
            let co = ((md * tt + t) * b + r) * cw * h + j0;
            for k in 0..cw {
                unsafe { cache.get_mut(co + k * h, n) }.copy_from_slice(&ar[k * n..(k + 1) * n]);
            }
        }
    }
}

/// Row `row` (t·B + b) of module `md`'s input projection, units `j0..j0 + n` of each gate:
/// `out[k·n + j] = b_ih + Σ_i x[i]·W_ih[k·H + j0 + j][i]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn project_row<T: Scalar>(inp: &Folded<'_, T>, md: usize, row: usize, gh: usize, h: usize, j0: usize, out: &mut [T]) {
    let n = out.len() / (gh / h);
    let xrow = &inp.x[md * inp.module_stride + row * inp.width..][..inp.width];
    for (k, o) in out.chunks_exact_mut(n).enumerate() {
        match inp.b_ih {
            Some(bi) => o.copy_from_slice(&bi[md * gh + k * h + j0..][..n]),
            None => o.fill(T::ZERO),
        }
        for (i, &xi) in xrow.iter().enumerate() {
            let w = &inp.wt[(md * inp.width + i) * gh + k * h + j0..][..n];
            for (oj, &wj) in o.iter_mut().zip(w) {
                *oj += xi * wj;
            }
        }
    }
}

// The gate loops take their slices as separate arguments: `&mut` arguments tell the compiler
// that nothing overlaps, which it needs to vectorise loops over this many pointers (also once
// inlined).

/// LSTM units: the products `a*` (turned into the activations i, f, g, o), input projections
/// `x` and biases `bias` of the four gates, `c_prev` → `c`, output `h`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lstm_units<T: Scalar, const FMA: bool>(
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
        let i = T::sigmoid_in::<FMA>(xi[j] + bi[j] + ai[j]);
        let f = T::sigmoid_in::<FMA>(xf[j] + bf[j] + af[j]);
        let g = T::act_tanh_in::<FMA>(xg[j] + bg[j] + ag[j]);
        let o = T::sigmoid_in::<FMA>(xo[j] + bo[j] + ao[j]);
        let cj = f * c_prev[j] + i * g;
        c[j] = cj;
        h[j] = o * T::act_tanh_in::<FMA>(cj);
        (ai[j], af[j], ag[j], ao[j]) = (i, f, g, o);
    }
}

/// GRU units: the products `a*` become r, z, n and `a_rec` the recurrent part of n,
/// `W_hn·h + b_hn` (PyTorch puts b_hn inside the reset product); `h_prev` → `h`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gru_units<T: Scalar, const FMA: bool>(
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
        let r = T::sigmoid_in::<FMA>(xr[j] + br[j] + ar[j]);
        let z = T::sigmoid_in::<FMA>(xz[j] + bz[j] + az[j]);
        let rec = bn[j] + an[j];
        let nn = T::act_tanh_in::<FMA>(xn[j] + r * rec);
        h[j] = (T::ONE - z) * nn + z * h_prev[j];
        (ar[j], az[j], an[j], a_rec[j]) = (r, z, nn, rec);
    }
}

#[inline(always)]
fn vrnn_units<T: Scalar, const FMA: bool>(a: &[T], x: &[T], bias: &[T], h: &mut [T]) {
    let n = h.len();
    let (a, x, bias) = (&a[..n], &x[..n], &bias[..n]);
    for j in 0..n {
        h[j] = T::act_tanh_in::<FMA>(x[j] + bias[j] + a[j]);
    }
}

/// Everything the backward steps read and write (slices of whole tensor views).
struct Bwd<'a, T> {
    s: &'a RnnShape,
    dh_out: &'a [T],
    mask: Option<&'a [T]>,
    /// packed `W_hh` (`Pack::Backward`)
    w: &'a [T],
    /// its panels' strip width (`Scalar::step_strip`, read once per unroll)
    strip: usize,
    hs: &'a [T],
    cs: Option<&'a [T]>,
    cache: &'a [T],
    dxp: Shared<T>,
    da: Option<Shared<T>>,
    carry: Shared<T>,
    /// Sums of `dxp` and (GRU) of `da` over the steps so far, `[M, G·H]` each, when the caller
    /// wants the bias gradients: added while the values are in cache, not in another pass.
    sums: Option<(Shared<f64>, Option<Shared<f64>>)>,
}

/// BPTT steps `steps`, last first: `dh = mask·dh_out[t] + da[t+1]·W_hh`, then the gate
/// gradients into `dxp[t]` (GRU also `da[t]`) and the new `carry`; the bias gradients into
/// `bias_grads` (see `Backend::rnn_backward`).
pub(super) fn backward<T: Scalar>(
    be: &CpuBackend<T>,
    s: &RnnShape,
    steps: Range<usize>,
    g: &RnnBackward<CpuTensor<T>>,
    bias_grads: Option<(&CpuTensor<T>, &CpuTensor<T>)>,
) {
    if steps.is_empty() {
        return;
    }
    s.check_backward(steps.end - 1, g);
    let plan = Plan::new::<T>(s, steps.len());
    let w = be.packed(g.w_hh, s.modules, s.gh(), s.hidden, Pack::Backward, plan.block);
    let (dh_out, hs, cache) = (g.dh_out.r(), g.hs.r(), g.cache.r());
    let mask = g.mask.map(|m| m.r());
    let cs = g.cs.map(|c| c.r());
    let mut dxp = g.dxp.w();
    let mut da = g.da.map(|d| d.w());
    let mut carry = g.carry.w();
    let (m, gh) = (s.modules, s.gh());
    // f64 like `sum_rows`, whose sums these replace
    let mut sum_x = vec![0.0f64; if bias_grads.is_some() { m * gh } else { 0 }];
    let mut sum_a = vec![0.0f64; if bias_grads.is_some() && g.da.is_some() { m * gh } else { 0 }];
    let ctx = Bwd {
        s,
        dh_out: &dh_out[g.dh_out.range()],
        mask: mask.as_ref().map(|v| &v[g.mask.unwrap().range()]),
        w: &w,
        strip: T::step_strip(),
        hs: &hs[g.hs.range()],
        cs: cs.as_ref().map(|v| &v[g.cs.unwrap().range()]),
        cache: &cache[g.cache.range()],
        dxp: Shared::new(&mut dxp[g.dxp.range()]),
        da: da.as_mut().map(|v| Shared::new(&mut v[g.da.unwrap().range()])),
        carry: Shared::new(&mut carry[g.carry.range()]),
        sums: bias_grads.map(|_| (Shared::new(&mut sum_x), g.da.map(|_| Shared::new(&mut sum_a)))),
    };
    run_steps(
        &plan,
        steps.rev(),
        || super::Aligned::zeros(s.batch * plan.block),
        |t, i, scratch| {
            let (md, units) = plan.task(i);
            backward_task(&ctx, t, md, units, scratch)
        },
    );
    drop((dh_out, hs, cache, mask, cs, dxp, da, carry));
    if let Some((db_ih, db_hh)) = bias_grads {
        let add = |db: &CpuTensor<T>, sums: &[f64]| {
            assert_eq!(db.len(), m * gh, "rnn bias gradient: {:?} for {s:?}", db.shape);
            let r = db.range();
            for (o, &v) in db.w()[r].iter_mut().zip(sums) {
                *o += T::from_f64(v);
            }
        };
        add(db_ih, &sum_x);
        add(db_hh, if g.da.is_some() { &sum_a } else { &sum_x });
    }
}

multiversion!(fn backward_task(ctx: &Bwd<'_, T>, t: usize, md: usize, units: Range<usize>, scratch: &mut [T]) => backward_task_body);

/// Units `units` of module `md` at step `t`.
#[inline(always)]
fn backward_task_body<T: Scalar, const FMA: bool>(
    ctx: &Bwd<'_, T>,
    t: usize,
    md: usize,
    units: Range<usize>,
    scratch: &mut [T],
) {
    let s = ctx.s;
    let (tt, b, h, gh, cw) = (s.steps, s.batch, s.hidden, s.gh(), s.cell.cache_width());
    let (j0, n) = (units.start, units.len());
    let dh = &mut scratch[..b * n];
    // SAFETY (every `get`, `get_mut` below): this task alone writes `units` of module md at
    // step t (dxp, da) and in carry; step t+1 is only read.
    if t + 1 < tt {
        let rec = ctx.da.unwrap_or(ctx.dxp);
        let src = unsafe { rec.get((md * tt + t + 1) * b * gh, b * gh) };
        // this task's panel: a [G·H][nc] matrix per GEMM_COLS columns, in strips (`Pack::Backward`)
        let panel = &ctx.w[md * gh * h + j0 * gh..][..gh * n];
        super::count::add(b * gh * n);
        for c0 in (0..n).step_by(GEMM_COLS) {
            let nc = GEMM_COLS.min(n - c0);
            // SAFETY: bounds are the shapes check_backward verified; `dh` is this thread's scratch.
            unsafe {
                T::step_product(
                    b,
                    gh,
                    nc,
                    src.as_ptr(),
                    gh,
                    panel[c0 * gh..].as_ptr(),
                    ctx.strip,
                    dh[c0..].as_mut_ptr(),
                    n,
                )
            };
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
        let so = ((md * (tt + 1) + t) * b + r) * h + j0; // hs[t], cs[t] (step t+1 is b·h further)
        match s.cell {
            Cell::Lstm => {
                let cs = ctx.cs.unwrap();
                let (c_prev, c) = (&cs[so..][..n], &cs[so + b * h..][..n]);
                let gates = [gate(0), gate(1), gate(2), gate(3)];
                lstm_grads::<T, FMA>(dh, mr, dh_out, gates, c_prev, c, carry, dx(0), dx(1), dx(2), dx(3));
            }
            Cell::Gru => {
                let da = ctx.da.unwrap();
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
        if let Some((sum_x, sum_a)) = ctx.sums {
            // SAFETY: as above (the sums of `units` of module md are this task's alone)
            let add = |sums: Shared<f64>, src: Shared<T>| {
                for k in 0..s.cell.gates() {
                    let (acc, d) = unsafe { (sums.get_mut(md * gh + k * h + j0, n), src.get(xi + k * h, n)) };
                    acc.iter_mut().zip(d).for_each(|(a, &v)| *a += v.to_f64());
                }
            };
            add(sum_x, ctx.dxp);
            if let Some(sum_a) = sum_a {
                add(sum_a, ctx.da.unwrap());
            }
        }
    }
}

/// LSTM gate gradients of one row: `dh + mask·dh_out` is the gradient of h, `gates` the cached
/// i, f, g, o; `carry` holds dc of the step after and becomes this step's.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lstm_grads<T: Scalar, const FMA: bool>(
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
        let tc = T::act_tanh_in::<FMA>(c[j]);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// Past `n` every f32 buffer holds this; a kernel that writes there is caught.
    const POISON: f32 = 1234.5;
    const PAD: usize = 16;

    /// Random pre-activation parts, a few far out (saturated gates) among them.
    fn inputs(rng: &mut rand::rngs::StdRng, n: usize) -> Vec<f64> {
        (0..n)
            .map(
                |_| {
                    if rng.random::<f64>() < 0.05 {
                        rng.random_range(-60.0..60.0)
                    } else {
                        rng.random_range(-4.0..4.0)
                    }
                },
            )
            .collect()
    }

    /// `v` in f32 with `PAD` poisoned elements after it.
    fn padded(v: &[f64]) -> Vec<f32> {
        v.iter().map(|&x| x as f32).chain(std::iter::repeat_n(POISON, PAD)).collect()
    }

    /// An f32 output against the f64 reference, and nothing written past `n`.
    fn check(what: &str, got: &[f32], want: &[f64]) {
        let n = want.len();
        for (j, (g, w)) in got[..n].iter().zip(want).enumerate() {
            let err = (*g as f64 - w).abs() / w.abs().max(1.0);
            assert!(err <= 1e-6, "{what}[{j}] = {g}, want {w} (error {err:.1e})");
        }
        assert!(got[n..].iter().all(|&g| g == POISON), "{what}: written past its {n} units");
    }

    /// The portable gate loops in f32 (what the forward runs on CPUs with neither AVX-512 nor
    /// AVX2, and the backward everywhere) against f64 on the same inputs, row lengths around
    /// the 16 lanes included.
    #[test]
    fn f32_gate_loops_match_f64() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for n in [1, 7, 15, 16, 17, 33, 64, 77] {
            let p: Vec<Vec<f64>> = (0..13).map(|_| inputs(&mut rng, n)).collect();
            let q: Vec<Vec<f32>> = p.iter().map(|v| padded(v)).collect();
            let (x64, b64) = ([&p[4][..], &p[5], &p[6], &p[7]], [&p[8][..], &p[9], &p[10], &p[11]]);
            let (x32, b32) =
                ([&q[4][..n], &q[5][..n], &q[6][..n], &q[7][..n]], [&q[8][..n], &q[9][..n], &q[10][..n], &q[11][..n]]);

            // LSTM: the products of four gates (turned into i, f, g, o), c_prev → c, h
            let [mut a0, mut a1, mut a2, mut a3] = [0, 1, 2, 3].map(|k| p[k].clone());
            let (mut c64, mut h64) = (vec![0.0; n], vec![0.0; n]);
            lstm_units::<f64, false>(&mut a0, &mut a1, &mut a2, &mut a3, x64, b64, &p[12], &mut c64, &mut h64);
            let [mut g0, mut g1, mut g2, mut g3] = [0, 1, 2, 3].map(|k| q[k].clone());
            let (mut c32, mut h32) = (vec![POISON; n + PAD], vec![POISON; n + PAD]);
            lstm_units::<f32, true>(
                &mut g0[..n],
                &mut g1[..n],
                &mut g2[..n],
                &mut g3[..n],
                x32,
                b32,
                &q[12][..n],
                &mut c32[..n],
                &mut h32[..n],
            );
            for (what, got, want) in [
                ("i", &g0, &a0),
                ("f", &g1, &a1),
                ("g", &g2, &a2),
                ("o", &g3, &a3),
                ("c", &c32, &c64),
                ("h", &h32, &h64),
            ] {
                check(&format!("lstm {what}, n = {n}"), got, want);
            }

            // GRU: the products of r, z, n and the recurrent slot, h_prev → h
            let [mut a0, mut a1, mut a2, mut a3] = [0, 1, 2, 3].map(|k| p[k].clone());
            let mut h64 = vec![0.0; n];
            let (x64, b64) = ([x64[0], x64[1], x64[2]], [b64[0], b64[1], b64[2]]);
            gru_units::<f64, false>(&mut a0, &mut a1, &mut a2, &mut a3, x64, b64, &p[12], &mut h64);
            let [mut g0, mut g1, mut g2, mut g3] = [0, 1, 2, 3].map(|k| q[k].clone());
            let mut h32 = vec![POISON; n + PAD];
            let (x, b) = ([x32[0], x32[1], x32[2]], [b32[0], b32[1], b32[2]]);
            gru_units::<f32, true>(
                &mut g0[..n],
                &mut g1[..n],
                &mut g2[..n],
                &mut g3[..n],
                x,
                b,
                &q[12][..n],
                &mut h32[..n],
            );
            for (what, got, want) in
                [("r", &g0, &a0), ("z", &g1, &a1), ("n", &g2, &a2), ("rec", &g3, &a3), ("h", &h32, &h64)]
            {
                check(&format!("gru {what}, n = {n}"), got, want);
            }

            // VRNN
            let mut h64 = vec![0.0; n];
            vrnn_units::<f64, false>(&p[0], &p[4], &p[8], &mut h64);
            let mut h32 = vec![POISON; n + PAD];
            vrnn_units::<f32, true>(&q[0][..n], &q[4][..n], &q[8][..n], &mut h32[..n]);
            check(&format!("vrnn h, n = {n}"), &h32, &h64);
        }
    }

    /// `simd::gates_task` (every row of a task in one call) against the f64 portable loops,
    /// for each cell: three rows of a task's `n` units inside wider rows (units `J0..J0 + n`
    /// of `H`), the input projected or folded (with and without `b_ih`), with and without the
    /// cache. Every output element outside the task's units is poisoned and must stay so.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn gates_task_matches_f64() {
        let isas: Vec<simd::Isa> = simd::Isa::all().collect();
        if isas.is_empty() {
            eprintln!("neither AVX-512F nor AVX2 + FMA on this CPU: gates_task is not used here");
        }
        for isa in isas {
            gates_task_matches_f64_on(isa);
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn gates_task_matches_f64_on(isa: simd::Isa) {
        const J0: usize = 5;
        let rows = 3;
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let back = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
            let (g, cw) = (cell.gates(), cell.cache_width());
            for n in [1, 7, 16, 17, 33, 64, 77] {
                let h = J0 + n + 3;
                let a_row = g * n + 3;
                let a = f32s(&inputs(&mut rng, rows * a_row));
                let xp = f32s(&inputs(&mut rng, rows * g * h));
                let bias = f32s(&inputs(&mut rng, g * h));
                let prev: Vec<f32> = (0..rows * h).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let width = 3;
                let x: Vec<f32> = (0..rows * width).map(|_| rng.random_range(-1.5f32..1.5)).collect();
                let w: Vec<f32> = (0..width * g * h).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let b_ih = f32s(&inputs(&mut rng, g * h));
                for (folded, with_b_ih, with_cache) in
                    [(false, false, false), (false, false, true), (true, false, false), (true, true, true)]
                {
                    let with_cache = with_cache && cw > 0;
                    let input = if folded {
                        simd::TaskInput::Folded {
                            x: &x,
                            width,
                            w: &w[J0..],
                            w_in: g * h,
                            gate: h,
                            b_ih: with_b_ih.then(|| &b_ih[J0..]),
                        }
                    } else {
                        simd::TaskInput::Projected { xp: &xp[J0..], row: g * h, gate: h }
                    };
                    let (mut c, mut hh, mut cache) =
                        (vec![POISON; rows * h], vec![POISON; rows * h], vec![POISON; rows * cw.max(1) * h]);
                    let view = |v: &mut Vec<f32>, row| simd::Rows { ptr: v[J0..].as_mut_ptr(), len: v.len() - J0, row };
                    let (cv, hv, kv) = (view(&mut c, h), view(&mut hh, h), view(&mut cache, cw * h));
                    let is_lstm = matches!(cell, Cell::Lstm);
                    // SAFETY: the CPU has `isa`; the views cover these buffers alone
                    unsafe {
                        simd::gates_task::<{ simd::GATE_GROUP }>(
                            isa,
                            cell,
                            rows,
                            n,
                            &a,
                            a_row,
                            &input,
                            &bias[J0..],
                            h,
                            &prev[J0..],
                            is_lstm.then_some(cv),
                            hv,
                            with_cache.then_some(kv),
                        )
                    };
                    let what =
                        format!("{isa:?}: {cell:?}, n = {n}, folded {folded}, b_ih {with_b_ih}, cache {with_cache}");
                    for r in 0..rows {
                        let units = |v: &[f32], start: usize| back(&v[start + J0..start + J0 + n]);
                        // the reference: the projection as `project_row` makes it (f32: the
                        // large b_ih among the inputs make its sum ill-conditioned), then the
                        // portable loop in f64
                        let xs: Vec<Vec<f64>> = (0..g)
                            .map(|k| {
                                if !folded {
                                    return units(&xp, r * g * h + k * h);
                                }
                                (0..n)
                                    .map(|j| {
                                        let b0 = if with_b_ih { b_ih[k * h + J0 + j] } else { 0.0 };
                                        (0..width).fold(b0, |v, i| v + x[r * width + i] * w[i * g * h + k * h + J0 + j])
                                            as f64
                                    })
                                    .collect()
                            })
                            .collect();
                        let bs: Vec<Vec<f64>> = (0..g).map(|k| units(&bias, k * h)).collect();
                        // the products, and the GRU's slot for its recurrent part
                        let mut gates: Vec<Vec<f64>> =
                            (0..g).map(|k| back(&a[r * a_row + k * n..r * a_row + (k + 1) * n])).collect();
                        gates.push(vec![0.0; n]);
                        let (mut c64, mut h64) = (vec![0.0; n], vec![0.0; n]);
                        let p64 = units(&prev, r * h);
                        match &mut gates[..] {
                            [g0, g1, g2, g3, _] => lstm_units::<f64, false>(
                                g0,
                                g1,
                                g2,
                                g3,
                                [&xs[0][..], &xs[1], &xs[2], &xs[3]],
                                [&bs[0][..], &bs[1], &bs[2], &bs[3]],
                                &p64,
                                &mut c64,
                                &mut h64,
                            ),
                            [g0, g1, g2, g3] => gru_units::<f64, false>(
                                g0,
                                g1,
                                g2,
                                g3,
                                [&xs[0][..], &xs[1], &xs[2]],
                                [&bs[0][..], &bs[1], &bs[2]],
                                &p64,
                                &mut h64,
                            ),
                            [g0, _] => vrnn_units::<f64, false>(g0, &xs[0], &bs[0], &mut h64),
                            _ => unreachable!(),
                        }
                        let close = |name: &str, got: &[f32], want: &[f64]| {
                            for (j, (gv, wv)) in got.iter().zip(want).enumerate() {
                                let err = (*gv as f64 - wv).abs() / wv.abs().max(1.0);
                                assert!(err <= 1e-6, "{what}: {name}[row {r}, unit {j}] = {gv}, want {wv} ({err:.1e})");
                            }
                        };
                        if is_lstm {
                            close("c", &c[r * h + J0..][..n], &c64);
                        }
                        close("h", &hh[r * h + J0..][..n], &h64);
                        if with_cache {
                            for (k, gk) in gates.iter().take(cw).enumerate() {
                                close(&format!("cache {k}"), &cache[r * cw * h + k * h + J0..][..n], gk);
                            }
                        }
                    }
                    // nothing outside the task's units (c: nothing at all but for the LSTM)
                    let outside = |v: &[f32], row: usize, gates: usize, used: bool| {
                        v.iter().enumerate().all(|(e, &gv)| {
                            let (r, k, u) = (e / row.max(1), e % row.max(1) / h, e % h);
                            let ours = used && r < rows && k < gates && (J0..J0 + n).contains(&u);
                            ours || gv.to_bits() == POISON.to_bits()
                        })
                    };
                    assert!(outside(&c, h, 1, is_lstm) && outside(&hh, h, 1, true), "{what}: c or h written outside");
                    assert!(outside(&cache, cw * h, cw, with_cache), "{what}: cache written outside");
                }
            }
        }
    }
}
