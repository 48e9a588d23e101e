//! The CPU backend: the readable reference of every op, and a real executor.
//!
//! Generic over the element type: `CpuBackend<f32>` trains, `CpuBackend<f64>` is the reference
//! that tests compare the GPU against and that finite-difference gradient checks run on.
//! Loops are plain; matrix products go to the `gemm` crate (AVX-512 kernels, per-call
//! threading; chosen over `matrixmultiply` by measurement, see BENCHMARKS.md). Recurrent
//! unrolls cut each step into tasks for rayon's threads (`rnn.rs`).

pub mod count;
mod losses;
mod rnn;
// the f32 AVX-512 and AVX2 gate loops (unused on other architectures)
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
mod simd;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock, RwLockReadGuard, RwLockWriteGuard};

use rayon::prelude::*;

use super::view::{Storage, View};
use super::{
    copy_cols_geometry, philox, sum_rows_geometry, Act, AdamStep, AlphaStep, Backend, Binary, Blocks, Gemm,
    GemmGeometry, LossShape, RnnBackward, RnnForward, RnnShape, SacGrad, Scalar, TensorView, Unary,
};

/// Host memory shared by views.
pub type CpuStorage<T> = Arc<CpuBuffer<T>>;

/// A view into host memory.
pub type CpuTensor<T> = View<CpuStorage<T>>;

/// One host buffer and the stamp of its current contents.
#[derive(Debug)]
pub struct CpuBuffer<T> {
    data: RwLock<Aligned<T>>,
    /// Taken from a process-wide counter at creation and at every write access, so equal
    /// stamps mean equal contents, even for a buffer allocated where a dropped one lived.
    /// Lets data derived from a tensor (the transposed recurrent weights) be cached.
    stamp: AtomicU64,
}

fn next_stamp() -> u64 {
    static STAMPS: AtomicU64 = AtomicU64::new(0);
    STAMPS.fetch_add(1, Ordering::Relaxed)
}

impl<T: Scalar> CpuBuffer<T> {
    fn new(data: Aligned<T>) -> Arc<Self> {
        Arc::new(CpuBuffer { data: RwLock::new(data), stamp: AtomicU64::new(next_stamp()) })
    }
}

impl<T> Storage for CpuStorage<T> {
    fn same(&self, other: &Self) -> bool {
        Arc::ptr_eq(self, other)
    }
}

impl<T: Scalar> View<CpuStorage<T>> {
    fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
    fn r(&self) -> RwLockReadGuard<'_, Aligned<T>> {
        self.storage.data.try_read().expect("tensor is being written by the same op (aliasing)")
    }
    fn w(&self) -> RwLockWriteGuard<'_, Aligned<T>> {
        let g = self.storage.data.try_write().expect("tensor is being read by the same op (aliasing)");
        // under the write lock, so a reader holding the read lock sees the stamp of what it reads
        self.storage.stamp.store(next_stamp(), Ordering::Relaxed);
        g
    }
    /// Stamp of the contents (read it while holding `r()`).
    fn stamp(&self) -> u64 {
        self.storage.stamp.load(Ordering::Relaxed)
    }
}

/// Panics with a clear message when an op's output aliases one of its inputs.
fn no_alias<T: Scalar>(op: &str, out: &CpuTensor<T>, inputs: &[&CpuTensor<T>]) {
    for i in inputs {
        assert!(!out.same_storage(i), "{op}: the output shares storage with an input");
    }
}

pub struct CpuBackend<T: Scalar = f32> {
    /// Packed recurrent weights, most recently used first (see `rnn.rs`).
    packed: Mutex<Vec<Packed<T>>>,
}

/// How `CpuBackend::packed` lays out recurrent weights `W` (`[M, G·H, H]`) per module, in
/// blocks of `block` hidden units (the last may be narrower), block `j0..j0 + n` at `G·H·j0`.
/// Inside a block, each step product's right operand (one per gate and `GEMM_COLS` columns
/// `c0..c0 + nc`) is a contiguous `[K][nc]` matrix in strips of `sw = Scalar::step_strip()`
/// columns (`Scalar::step_product`): strip `s0..s0 + w` is a `[K][w]` matrix at `s0·K`. Each
/// microkernel call then streams one contiguous run, which the prefetchers follow (with a row
/// stride of G·n floats, 4 KiB at one block of 256 units, each row was a demand miss).
/// Below, `P(k, u)` is element `(k, u)` of the `[K][nc]` matrix at `p[base..]`:
/// `p[base + s0·K + k·w + u − s0]` for `u` in strip `s0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Pack {
    /// `Wᵀ` of the block's units of every gate (the forward product `h·W_hhᵀ`, K = H):
    /// `P(k, u) = W[g·H + j0 + c0 + u][k]` at `base = (g·n + c0)·H`; the field is G.
    Forward(usize),
    /// The block's columns of `W` (the backward `da·W_hh`, K = G·H):
    /// `P(r, u) = W[r][j0 + c0 + u]` at `base = c0·G·H`.
    Backward,
    /// `Wᵀ` whole (block = cols): `p[c·rows + r] = W[r][c]`; a narrow
    /// input's `W_ihᵀ` for the steps that project it themselves (`rnn_layer_forward`).
    Transposed,
}

/// Columns of one step product (see `rnn.rs`): fixed, so that every plan makes the same calls
/// per output element (the `gemm` crate's k-blocking depends on the call's shape).
const GEMM_COLS: usize = 64;

/// Widest layer input whose projection the recurrent steps make themselves
/// (`rnn_layer_forward`): about `in` multiply-adds per gate unit and row, against a GEMM's
/// `[T·B, G·H]` written and read back.
const FOLDED_INPUT: usize = 16;

/// A buffer whose first element is 64-byte aligned (one cache line): every tensor's storage,
/// the packed recurrent weights, the steps' scratch. A `Vec`'s allocations start 16 bytes
/// into a line (glibc's chunk header), so every 64-byte vector load of a weight panel or an
/// activation row straddled two lines. 1 MiB-L2 Skylake, session 12: the step products over
/// misaligned panels took 1.12x as long (microbenchmark); with every buffer 16 bytes off, the
/// one-thread LSTM forward took 1.12x and the one-thread RSAC update 1.27x as long (runs
/// alternating, medians of 8 and 6 pairs).
#[derive(Debug, Default)]
pub(super) struct Aligned<T> {
    buf: Vec<T>,
    start: usize,
    len: usize,
}

impl<T: Scalar> Aligned<T> {
    /// A copy of `v`.
    fn from_slice(v: &[T]) -> Self {
        let mut a = Self::zeros(v.len());
        a.copy_from_slice(v);
        a
    }
    pub(super) fn zeros(len: usize) -> Self {
        let pad = 64 / std::mem::size_of::<T>();
        let buf = vec![T::ZERO; len + pad];
        // (align_offset may in theory decline: then unaligned, never wrong)
        let start = buf.as_ptr().align_offset(64).min(pad);
        Aligned { buf, start, len }
    }
}

impl<T> std::ops::Deref for Aligned<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf[self.start..self.start + self.len]
    }
}

impl<T> std::ops::DerefMut for Aligned<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

/// The packed copy of the weights at `key` (storage, offset, length, layout, block) as they were
/// at `stamp`.
struct Packed<T> {
    key: (usize, usize, usize, Pack, usize),
    stamp: u64,
    data: Arc<Aligned<T>>,
}

/// Packed weights kept: a few networks' layers, in both layouts, for several seeds' agents;
/// older entries are dropped.
const PACKED_KEPT: usize = 64;

impl<T: Scalar> Default for CpuBackend<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Scalar> CpuBackend<T> {
    pub fn new() -> Self {
        CpuBackend { packed: Mutex::new(Vec::new()) }
    }
    pub fn describe_static(&self) -> String {
        format!("cpu ({}, {} threads for large matrix products)", T::NAME, gemm_threads())
    }

    /// `w` (`[M, rows = G·H, cols = H]`) packed per module in blocks of `block` units (`Pack`),
    /// from the cache while `w`'s storage has not been written since.
    fn packed(
        &self,
        w: &CpuTensor<T>,
        modules: usize,
        rows: usize,
        cols: usize,
        pack: Pack,
        block: usize,
    ) -> Arc<Aligned<T>> {
        let wd = w.r();
        let key = (Arc::as_ptr(&w.storage) as usize, w.offset, w.len(), pack, block);
        let stamp = w.stamp();
        let mut old = None;
        {
            let mut cache = self.packed.lock().unwrap();
            if let Some(i) = cache.iter().position(|e| e.key == key) {
                let e = cache.remove(i);
                if e.stamp == stamp {
                    let data = e.data.clone();
                    cache.insert(0, e);
                    return data;
                }
                // the weights changed (an Adam step): refill the old copy unless a caller still holds it
                old = Arc::try_unwrap(e.data).ok();
            }
        } // packed without the lock: seeds updating side by side pack their own weights at once
        let src = &wd[w.range()];
        let mut data = old.unwrap_or_else(|| Aligned::zeros(src.len()));
        assert_eq!(data.len(), modules * rows * cols, "packed: weights of {modules} modules of {rows}x{cols}");
        let (h, sw) = (cols, T::step_strip());
        // block `blk` of module `md`, units j0.., is rows·n long (n = its width)
        let fill = |md: usize, blk: usize, d: &mut [T]| {
            let s = &src[md * rows * cols..][..rows * cols];
            let (j0, n) = (blk * block, d.len() / rows);
            for c0 in (0..n).step_by(GEMM_COLS) {
                let nc = GEMM_COLS.min(n - c0);
                match pack {
                    Pack::Transposed => {
                        for u in c0..c0 + nc {
                            for (r, v) in d[u * rows..][..rows].iter_mut().enumerate() {
                                *v = s[r * h + u];
                            }
                        }
                    }
                    Pack::Backward => {
                        let d = &mut d[c0 * rows..][..rows * nc];
                        for s0 in (0..nc).step_by(sw) {
                            let w = sw.min(nc - s0);
                            for (r, d) in d[s0 * rows..][..rows * w].chunks_exact_mut(w).enumerate() {
                                d.copy_from_slice(&s[r * h + j0 + c0 + s0..][..w]);
                            }
                        }
                    }
                    Pack::Forward(g) => {
                        for gi in 0..g {
                            let d = &mut d[(gi * n + c0) * h..][..h * nc];
                            #[cfg(target_arch = "x86_64")]
                            if simd::is_f32::<T>() && simd::Isa::detect() == Some(simd::Isa::Avx512) && sw >= nc {
                                let units = &s[(gi * h + j0 + c0) * h..][..nc * h];
                                // SAFETY: the CPU has AVX-512F; the lengths are checked inside
                                unsafe { simd::transpose(simd::f32s(units), h, nc, h, simd::f32s_mut(d), nc) };
                                continue;
                            }
                            for s0 in (0..nc).step_by(sw) {
                                let w = sw.min(nc - s0);
                                let d = &mut d[s0 * h..][..h * w];
                                // 16 source rows (units) at a time, read along k while they stay in L1
                                for u0 in (0..w).step_by(16) {
                                    for k in 0..h {
                                        for u in u0..(u0 + 16).min(w) {
                                            d[k * w + u] = s[(gi * h + j0 + c0 + s0 + u) * h + k];
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        };
        // a small network's weights (tens of KiB) are packed here: handing microseconds of work
        // to the pool only wakes its threads (end to end, within this VM's noise)
        if data.len() >= PACK_PAR {
            data.par_chunks_mut(rows * cols)
                .enumerate()
                .for_each(|(md, dm)| dm.par_chunks_mut(rows * block).enumerate().for_each(|(blk, d)| fill(md, blk, d)));
        } else {
            for (md, dm) in data.chunks_mut(rows * cols).enumerate() {
                dm.chunks_mut(rows * block).enumerate().for_each(|(blk, d)| fill(md, blk, d));
            }
        }
        let data = Arc::new(data);
        let mut cache = self.packed.lock().unwrap();
        cache.insert(0, Packed { key, stamp, data: data.clone() });
        cache.truncate(PACKED_KEPT);
        data
    }
}

/// Recurrent weights from this many values are packed on the pool's threads (one 2x256 LSTM
/// layer: 262k).
const PACK_PAR: usize = 1 << 16;

/// Elementwise ops from this many values run on the pool's threads, in chunks of
/// `ELEMENTWISE_CHUNK` (several seeds' activations: 10 modules x 2000 rows x 64).
const ELEMENTWISE_PAR: usize = 1 << 18;
const ELEMENTWISE_CHUNK: usize = 1 << 15;

/// `y = act(y + bias)` on every row (`n` values) of `c`; big outputs on rayon's threads.
fn epilogue<T: Scalar>(c: &mut [T], n: usize, bias: Option<&[T]>, act: Act) {
    if bias.is_none() && act == Act::Identity {
        return;
    }
    if c.len() >= 1 << 18 {
        let rows = ((1 << 16) / n).max(1);
        c.par_chunks_mut(rows * n).for_each(|c| epilogue_rows(c, n, bias, act));
    } else {
        epilogue_rows(c, n, bias, act);
    }
}

/// The activation is chosen outside the loops, so that they vectorise.
fn epilogue_rows<T: Scalar>(c: &mut [T], n: usize, bias: Option<&[T]>, act: Act) {
    #[inline(always)]
    fn add_bias<T: Scalar>(c: &mut [T], bias: &[T], act: impl Fn(T) -> T) {
        for row in c.chunks_exact_mut(bias.len()) {
            for (y, &b) in row.iter_mut().zip(bias) {
                *y = act(*y + b);
            }
        }
    }
    match (bias.map(|b| &b[..n]), act) {
        (Some(b), Act::Identity) => add_bias(c, b, |y| y),
        (Some(b), Act::Relu) => add_bias(c, b, T::relu),
        (Some(b), Act::Tanh) => add_bias(c, b, T::act_tanh),
        (None, Act::Identity) => {}
        (None, Act::Relu) => c.iter_mut().for_each(|y| *y = y.relu()),
        (None, Act::Tanh) => c.iter_mut().for_each(|y| *y = y.act_tanh()),
    }
}

/// `os[i] = f(xs[i], ys[i])`, on rayon's threads in fixed chunks when large.
#[inline(always)]
fn zip_map<T: Scalar>(os: &mut [T], xs: &[T], ys: &[T], f: impl Fn(T, T) -> T + Sync) {
    let run = |os: &mut [T], xs: &[T], ys: &[T]| {
        for ((o, &x), &y) in os.iter_mut().zip(xs).zip(ys) {
            *o = f(x, y);
        }
    };
    if os.len() >= ELEMENTWISE_PAR {
        os.par_chunks_mut(ELEMENTWISE_CHUNK)
            .zip(xs.par_chunks(ELEMENTWISE_CHUNK))
            .zip(ys.par_chunks(ELEMENTWISE_CHUNK))
            .for_each(|((o, x), y)| run(o, x, y));
    } else {
        run(os, xs, ys);
    }
}

impl<T: Scalar> Backend for CpuBackend<T> {
    type Elem = T;
    type Tensor = CpuTensor<T>;

    fn describe(&self) -> String {
        self.describe_static()
    }

    fn is_cpu(&self) -> bool {
        true
    }

    fn zeros(&self, shape: &[usize]) -> CpuTensor<T> {
        let n = shape.iter().product();
        View::new(CpuBuffer::new(Aligned::zeros(n)), shape)
    }

    fn from_host(&self, data: &[T], shape: &[usize]) -> CpuTensor<T> {
        assert_eq!(data.len(), shape.iter().product::<usize>(), "from_host: {} values for shape {shape:?}", data.len());
        View::new(CpuBuffer::new(Aligned::from_slice(data)), shape)
    }

    fn write(&self, t: &CpuTensor<T>, data: &[T]) {
        assert_eq!(data.len(), t.len(), "write: {} values into {:?}", data.len(), t.shape);
        let r = t.range();
        t.w()[r].copy_from_slice(data);
    }

    fn read(&self, t: &CpuTensor<T>) -> Vec<T> {
        t.r()[t.range()].to_vec()
    }

    fn flush(&self) {}

    fn fill(&self, t: &CpuTensor<T>, value: f32) {
        let r = t.range();
        t.w()[r].fill(T::from_f64(value as f64));
    }

    fn copy(&self, src: &CpuTensor<T>, dst: &CpuTensor<T>) {
        assert_eq!(src.len(), dst.len(), "copy: {:?} -> {:?}", src.shape, dst.shape);
        no_alias("copy", dst, &[src]);
        let s = src.r();
        dst.w()[dst.range()].copy_from_slice(&s[src.range()]);
    }

    fn gemm(&self, a: &CpuTensor<T>, b: &CpuTensor<T>, bias: Option<&CpuTensor<T>>, out: &CpuTensor<T>, g: Gemm) {
        let geo = GemmGeometry::new(&a.shape, &b.shape, bias.map(|t| t.shape()), &out.shape, &g);
        no_alias("gemm", out, &[a, b]);
        if let Some(bias) = bias {
            no_alias("gemm", out, &[bias]);
        }
        let (ad, bd) = (a.r(), b.r());
        let bb = bias.map(|b| b.r());
        let mut od = out.w();
        let beta = if g.accumulate { T::ONE } else { T::ZERO };
        let (m, n, k) = (geo.m, geo.n, geo.k);
        count::add(geo.modules * m * n * k);
        let (ad, bd) = (&ad[..], &bd[..]);
        // module md's product into its output block `c`
        let one = |md: usize, c: &mut [T]| {
            let ao = a.offset + md * geo.a_strides[2];
            let bo = b.offset + md * geo.b_strides[2];
            if k == 0 {
                if !g.accumulate {
                    c.fill(T::ZERO);
                }
            } else if let Some(wg) = WeightGradient::route(&geo, &ad[ao..], &bd[bo..], g.accumulate) {
                wg.run(c);
            } else {
                // SAFETY: the geometry check bounds every index by the tensors' shapes, and the
                // output slice is borrowed mutably and disjoint from the inputs (no_alias).
                unsafe {
                    T::gemm_raw(
                        m,
                        k,
                        n,
                        T::ONE,
                        ad[ao..].as_ptr(),
                        geo.a_strides[0] as isize,
                        geo.a_strides[1] as isize,
                        bd[bo..].as_ptr(),
                        geo.b_strides[0] as isize,
                        geo.b_strides[1] as isize,
                        beta,
                        c.as_mut_ptr(),
                        n as isize,
                        1,
                    );
                }
            }
            let brow = bias.zip(bb.as_ref()).map(|(b, bb)| &bb[b.offset + md * geo.bias_module_stride..][..n]);
            epilogue(c, n, brow, g.act);
        };
        let outs = &mut od[out.offset..out.offset + geo.modules * m * n];
        // Several modules (seeds, twin critics) too small to be threaded one by one: whole
        // modules on the pool's threads, each computed exactly as alone. From 32M multiply-adds
        // in all: below, waking a sleeping worker costs about what it saves. The small networks'
        // twin critics (2 x 8M) took the most wake-ups of a small RSAC update on 2 threads;
        // serial, the update went from 13.0 to 12.4 ms (medians of 5-7 alternating runs).
        // Modules big enough to be threaded one by one go to the threads whole too when they
        // share out evenly (twin critics on two cores): each product then runs on one core
        // from start to end, with no splitting and joining (session 9: the 2-thread twin-critic
        // BPTT's weight gradients took 1.7x less than on one thread when split, not 2x).
        let work = geo.modules * m * n * k.max(1);
        let threads = rayon::current_num_threads();
        let whole = !super::scalar::gemm_threaded(m, n, k)
            || (threads > 1 && (geo.modules.is_multiple_of(threads) || geo.modules >= 4 * threads));
        if geo.modules > 1 && m * n > 0 && whole && work >= 1 << 25 {
            outs.par_chunks_mut(m * n).enumerate().for_each(|(md, c)| super::scalar::serial_products(|| one(md, c)));
        } else if m * n > 0 {
            outs.chunks_mut(m * n).enumerate().for_each(|(md, c)| one(md, c));
        }
    }

    fn unary(&self, op: Unary, x: &CpuTensor<T>, out: &CpuTensor<T>) {
        assert_eq!(x.len(), out.len(), "unary {op:?}: {:?} -> {:?}", x.shape, out.shape);
        no_alias("unary", out, &[x]);
        let xd = x.r();
        let mut od = out.w();
        let (xs, os) = (&xd[x.range()], &mut od[out.range()]);
        let run = |os: &mut [T], xs: &[T]| match op {
            Unary::Relu => os.iter_mut().zip(xs).for_each(|(o, &v)| *o = v.relu()),
            Unary::Tanh => os.iter_mut().zip(xs).for_each(|(o, &v)| *o = v.act_tanh()),
            Unary::Sigmoid => os.iter_mut().zip(xs).for_each(|(o, &v)| *o = v.sigmoid()),
            Unary::Scale(s) => {
                let s = T::from_f64(s as f64);
                os.iter_mut().zip(xs).for_each(|(o, &v)| *o = s * v)
            }
        };
        if os.len() >= ELEMENTWISE_PAR {
            os.par_chunks_mut(ELEMENTWISE_CHUNK).zip(xs.par_chunks(ELEMENTWISE_CHUNK)).for_each(|(o, x)| run(o, x));
        } else {
            run(os, xs);
        }
    }

    fn binary(&self, op: Binary, a: &CpuTensor<T>, b: &CpuTensor<T>, out: &CpuTensor<T>) {
        assert!(
            a.len() == out.len() && b.len() == out.len(),
            "binary {op:?}: {:?}, {:?} -> {:?}",
            a.shape,
            b.shape,
            out.shape
        );
        no_alias("binary", out, &[a, b]);
        let (ad, bd) = (a.r(), b.r());
        let mut od = out.w();
        let (xs, ys, os) = (&ad[a.range()], &bd[b.range()], &mut od[out.range()]);
        // One monomorphized loop per op (a `fn` pointer here costs an indirect call per element
        // and blocks vectorisation: a quarter of a small-network update once).
        match op {
            Binary::Add => zip_map(os, xs, ys, |a, b| a + b),
            Binary::Sub => zip_map(os, xs, ys, |a, b| a - b),
            Binary::Mul => zip_map(os, xs, ys, |a, b| a * b),
            // NaN must not vanish: a NaN y passes through, and `dy · 0` keeps a NaN dy visible.
            Binary::ReluGrad => zip_map(os, xs, ys, |dy, y| {
                if y > T::ZERO {
                    dy
                } else if y.is_nan() {
                    y
                } else {
                    dy * T::ZERO
                }
            }),
            Binary::TanhGrad => zip_map(os, xs, ys, |dy, y| dy * (T::ONE - y * y)),
            Binary::SigmoidGrad => zip_map(os, xs, ys, |dy, y| dy * y * (T::ONE - y)),
        }
    }

    fn sum_rows(
        &self,
        x: &CpuTensor<T>,
        mask: Option<&CpuTensor<T>>,
        out: &CpuTensor<T>,
        mean: bool,
        accumulate: bool,
    ) {
        let (m, n, c) = sum_rows_geometry(&x.shape, mask.map(|t| t.shape()), &out.shape);
        no_alias("sum_rows", out, &[x]);
        let xd = x.r();
        let maskv: Option<Vec<T>> = mask.map(|t| {
            no_alias("sum_rows", out, &[t]);
            t.r()[t.range()].to_vec()
        });
        let denom = match (&maskv, mean) {
            (_, false) => T::ONE,
            (Some(mv), true) => mv.iter().fold(T::ZERO, |s, &v| s + v),
            (None, true) => T::from_f64(n as f64),
        };
        let mut od = out.w();
        // Accumulated in f64 (masked means over B·T rows feed the losses).
        let denom = denom.to_f64();
        let xs = &xd[x.range()];
        // columns c0.. of module md into `o`
        let sum_cols = |md: usize, c0: usize, o: &mut [T]| {
            let mut acc = vec![0.0f64; o.len()];
            for r in 0..n {
                let row = &xs[(md * n + r) * c + c0..][..o.len()];
                match &maskv {
                    Some(mv) => {
                        let w = mv[r].to_f64();
                        acc.iter_mut().zip(row).for_each(|(s, &v)| *s += w * v.to_f64())
                    }
                    None => acc.iter_mut().zip(row).for_each(|(s, &v)| *s += v.to_f64()),
                }
            }
            for (oo, s) in o.iter_mut().zip(acc) {
                let v = T::from_f64(s / denom);
                *oo = if accumulate { *oo + v } else { v };
            }
        };
        let outs = &mut od[out.range()];
        if m * n * c >= 1 << 18 {
            // big (bias gradients over all steps): column blocks on rayon's threads, each
            // summing its columns in the same order as one thread would
            const COLS: usize = 128;
            outs.par_chunks_mut(c)
                .enumerate()
                .for_each(|(md, o)| o.par_chunks_mut(COLS).enumerate().for_each(|(k, o)| sum_cols(md, k * COLS, o)));
        } else {
            outs.chunks_mut(c.max(1)).enumerate().for_each(|(md, o)| sum_cols(md, 0, o));
        }
    }

    fn copy_cols(&self, src: &CpuTensor<T>, src_col: usize, dst: &CpuTensor<T>, dst_col: usize, ncols: usize) {
        let (rows, sc, dc) = copy_cols_geometry(&src.shape, src_col, &dst.shape, dst_col, ncols);
        no_alias("copy_cols", dst, &[src]);
        let s = src.r();
        let mut d = dst.w();
        for r in 0..rows {
            let si = src.offset + r * sc + src_col;
            let di = dst.offset + r * dc + dst_col;
            d[di..di + ncols].copy_from_slice(&s[si..si + ncols]);
        }
    }

    fn copy_blocks(&self, src: Option<&CpuTensor<T>>, dst: &CpuTensor<T>, b: &Blocks) {
        b.check(src.map(|s| s.len()), dst.len());
        if let Some(s) = src {
            no_alias("copy_blocks", dst, &[s]);
        }
        let [d0, d1, d2, len] = b.dims;
        let (ss, ds) = (b.src_strides, b.dst_strides);
        let s = src.map(|s| (s.r(), s.offset));
        let mut d = dst.w();
        let value = T::from_f64(b.value as f64);
        for i in 0..d0 {
            for j in 0..d1 {
                for k in 0..d2 {
                    let di = dst.offset + i * ds[0] + j * ds[1] + k * ds[2];
                    match &s {
                        Some((sv, so)) => {
                            let si = so + i * ss[0] + j * ss[1] + k * ss[2];
                            d[di..di + len].copy_from_slice(&sv[si..si + len]);
                        }
                        None => d[di..di + len].fill(value),
                    }
                }
            }
        }
    }

    fn gather_rows(&self, src: &CpuTensor<T>, idx: &[u32], out: &CpuTensor<T>) {
        let c = *src.shape.last().unwrap();
        let rows = src.len() / c;
        assert_eq!(out.len(), idx.len() * c, "gather_rows: out {:?} for {} indices of width {c}", out.shape, idx.len());
        no_alias("gather_rows", out, &[src]);
        let s = src.r();
        let mut d = out.w();
        for (i, &j) in idx.iter().enumerate() {
            assert!((j as usize) < rows, "gather_rows: index {j} out of {rows} rows");
            let si = src.offset + j as usize * c;
            let di = out.offset + i * c;
            d[di..di + c].copy_from_slice(&s[si..si + c]);
        }
    }

    fn adam(&self, params: &CpuTensor<T>, grads: &CpuTensor<T>, m: &CpuTensor<T>, v: &CpuTensor<T>, st: AdamStep) {
        let n = params.len();
        assert!(grads.len() == n && m.len() == n && v.len() == n, "adam: lengths differ");
        no_alias("adam", params, &[grads, m, v]);
        no_alias("adam", m, &[grads, v]);
        no_alias("adam", v, &[grads]);
        let (c1, c2) = st.corrections();
        let f = |x: f64| T::from_f64(x);
        let (b1, b2, eps) = (f(st.beta1 as f64), f(st.beta2 as f64), f(st.eps as f64));
        // PyTorch: p -= lr / c1 · m / (sqrt(v) / sqrt(c2) + eps)
        let step = f(st.lr as f64 / c1);
        let inv_sqrt_c2 = f(1.0 / c2.sqrt());
        let g = grads.r();
        let (mut pd, mut md, mut vd) = (params.w(), m.w(), v.w());
        let (ps, ms, vs, gs) = (&mut pd[params.range()], &mut md[m.range()], &mut vd[v.range()], &g[grads.range()]);
        // separate slices, so that the loop vectorises
        let run = |p: &mut [T], m: &mut [T], v: &mut [T], g: &[T]| {
            for (((p, m), v), &g) in p.iter_mut().zip(m).zip(v).zip(g) {
                *m = b1 * *m + (T::ONE - b1) * g;
                *v = b2 * *v + (T::ONE - b2) * g * g;
                let denom = v.sqrt() * inv_sqrt_c2 + eps;
                *p = *p - step * *m / denom;
            }
        };
        if n >= 1 << 16 {
            const CHUNK: usize = 1 << 14;
            ps.par_chunks_mut(CHUNK)
                .zip(ms.par_chunks_mut(CHUNK))
                .zip(vs.par_chunks_mut(CHUNK))
                .zip(gs.par_chunks(CHUNK))
                .for_each(|(((p, m), v), g)| run(p, m, v, g));
        } else {
            run(ps, ms, vs, gs);
        }
    }

    fn polyak(&self, target: &CpuTensor<T>, source: &CpuTensor<T>, rho: f32) {
        assert_eq!(target.len(), source.len(), "polyak: lengths differ");
        no_alias("polyak", target, &[source]);
        let rho = T::from_f64(rho as f64);
        let s = source.r();
        let mut t = target.w();
        let (ts, ss) = (&mut t[target.range()], &s[source.range()]);
        let run = |t: &mut [T], s: &[T]| {
            for (x, &y) in t.iter_mut().zip(s) {
                *x = rho * *x + (T::ONE - rho) * y;
            }
        };
        if ts.len() >= 1 << 16 {
            const CHUNK: usize = 1 << 14;
            ts.par_chunks_mut(CHUNK).zip(ss.par_chunks(CHUNK)).for_each(|(t, s)| run(t, s));
        } else {
            run(ts, ss);
        }
    }

    fn sum_squares(&self, x: &CpuTensor<T>, out: &CpuTensor<T>) {
        let rows = out.len();
        assert!(rows > 0 && x.len().is_multiple_of(rows), "sum_squares: {:?} is not {rows} rows", x.shape);
        no_alias("sum_squares", out, &[x]);
        let len = x.len() / rows;
        let xs = x.r();
        let mut o = out.w();
        for r in 0..rows {
            // Accumulated in f64: the f32 executor should not lose digits on long vectors.
            let row = &xs[x.offset + r * len..][..len];
            o[out.offset + r] = T::from_f64(row.iter().fold(0.0f64, |s, &v| s + v.to_f64() * v.to_f64()));
        }
    }

    fn clip_by_norm(&self, g: &CpuTensor<T>, sumsq: &CpuTensor<T>, max_norm: f32) {
        let rows = sumsq.len();
        assert!(rows > 0 && g.len().is_multiple_of(rows), "clip_by_norm: {:?} is not {rows} rows", g.shape);
        no_alias("clip_by_norm", g, &[sumsq]);
        let len = g.len() / rows;
        let maxn = T::from_f64(max_norm as f64);
        let ss = sumsq.r();
        let mut gw = g.w();
        for r in 0..rows {
            let norm = ss[sumsq.offset + r].sqrt();
            // NaN norm gives a NaN scale, so a diverged gradient stays visible.
            let scale = if norm > maxn || norm.is_nan() { maxn / norm } else { T::ONE };
            gw[g.offset + r * len..][..len].iter_mut().for_each(|x| *x = *x * scale);
        }
    }

    fn randn(&self, out: &CpuTensor<T>, key: u64, counter: u64) {
        let r = out.range();
        randn_into::<T>(&mut out.w()[r], key, counter);
    }

    fn randn_streams(&self, out: &CpuTensor<T>, keys: &CpuTensor<T>, counter: u64) {
        no_alias("randn_streams", out, &[keys]);
        losses::randn_streams(out, keys, counter);
    }

    fn td_target(
        &self,
        sh: &LossShape,
        q_next: &CpuTensor<T>,
        logp: Option<&CpuTensor<T>>,
        log_alpha: &CpuTensor<T>,
        rew: &CpuTensor<T>,
        done: &CpuTensor<T>,
        gamma: f64,
        y: &CpuTensor<T>,
    ) {
        losses::td_target(sh, q_next, logp, log_alpha, rew, done, gamma, y);
    }

    fn squash(&self, sh: &LossShape, head: &CpuTensor<T>, eps: &CpuTensor<T>, a: &CpuTensor<T>, logp: &CpuTensor<T>) {
        losses::squash(sh, head, eps, a, logp);
    }

    fn smooth_action(&self, mu: &CpuTensor<T>, eps: &CpuTensor<T>, noise: f64, clip: f64, out: &CpuTensor<T>) {
        losses::smooth_action(mu, eps, noise, clip, out);
    }

    fn critic_loss(
        &self,
        sh: &LossShape,
        q: &CpuTensor<T>,
        y: &CpuTensor<T>,
        w: &CpuTensor<T>,
        dq: &CpuTensor<T>,
        stats: &CpuTensor<T>,
        update: u64,
    ) {
        losses::critic_loss(sh, q, y, w, dq, stats, update);
    }

    fn actor_loss(
        &self,
        sh: &LossShape,
        qa: &CpuTensor<T>,
        logp: Option<&CpuTensor<T>>,
        log_alpha: &CpuTensor<T>,
        w: &CpuTensor<T>,
        twin_min: bool,
        dqa: &CpuTensor<T>,
        stats: &CpuTensor<T>,
        update: u64,
    ) {
        losses::actor_loss(sh, qa, logp, log_alpha, w, twin_min, dqa, stats, update);
    }

    fn actor_grad(
        &self,
        sh: &LossShape,
        dxa: &CpuTensor<T>,
        sac: Option<SacGrad<'_, CpuTensor<T>>>,
        dout: &CpuTensor<T>,
    ) {
        losses::actor_grad(sh, dxa, sac, dout);
    }

    fn alpha_step(
        &self,
        sh: &LossShape,
        logp: &CpuTensor<T>,
        w_alpha: &CpuTensor<T>,
        log_alpha: &CpuTensor<T>,
        alpha_opt: &CpuTensor<T>,
        stats: &CpuTensor<T>,
        step: AlphaStep,
    ) {
        losses::alpha_step(sh, logp, w_alpha, log_alpha, alpha_opt, stats, step);
    }

    fn rnn_step(&self, shape: &RnnShape, t: usize, f: &RnnForward<CpuTensor<T>>) {
        rnn::forward(self, shape, t..t + 1, f, None);
    }

    fn rnn_step_backward(&self, shape: &RnnShape, t: usize, g: &RnnBackward<CpuTensor<T>>) {
        rnn::backward(self, shape, t..t + 1, g, None);
    }

    fn rnn_forward(&self, shape: &RnnShape, f: &RnnForward<CpuTensor<T>>) {
        rnn::forward(self, shape, 0..shape.steps, f, None);
    }

    /// An input of at most `FOLDED_INPUT` features (observations and actions: the first layer
    /// of every summarizer here) is projected inside the steps, a row at a time into L1:
    /// the `[T·B, G·H]` projections (8 MB at the paper's size) are then neither written nor
    /// read back. Wider inputs go through one GEMM, as on the GPU.
    fn rnn_layer_forward(
        &self,
        shape: &RnnShape,
        x: &CpuTensor<T>,
        w_ih: &CpuTensor<T>,
        b_ih: Option<&CpuTensor<T>>,
        f: &RnnForward<CpuTensor<T>>,
    ) {
        if *x.shape.last().unwrap_or(&0) <= FOLDED_INPUT {
            rnn::forward(self, shape, 0..shape.steps, f, Some(rnn::Input { x, w_ih, b_ih }));
        } else {
            self.gemm(x, w_ih, b_ih, f.xp, Gemm::nt());
            self.rnn_forward(shape, f);
        }
    }

    fn rnn_backward(
        &self,
        shape: &RnnShape,
        g: &RnnBackward<CpuTensor<T>>,
        bias_grads: Option<(&CpuTensor<T>, &CpuTensor<T>)>,
    ) {
        rnn::backward(self, shape, 0..shape.steps, g, bias_grads);
    }
}

/// A weight gradient `c (+)= op(A)·B` (`dxpᵀ·x`), `op(A)` `[m, k]` stored transposed as rows
/// of `m` (`a[l·a_row + i]`), at a shape where one of the CPU backend's own routes beats the
/// `gemm` crate called directly.
struct WeightGradient<'a, T> {
    m: usize,
    n: usize,
    k: usize,
    a: &'a [T],
    a_row: usize,
    b: &'a [T],
    b_strides: [usize; 3],
    accumulate: bool,
    route: Route,
}

#[derive(Clone, Copy)]
enum Route {
    /// n ≤ `NARROW_TN`, m ≥ 64, k ≥ 64: `WeightGradient::narrow`.
    Narrow,
    /// m > n, m ≥ 256, n ≥ 64, k ≥ 1000: `WeightGradient::transposed`. (Zen 5, AVX2, the
    /// product alone: n = 32 1.09-1.68x as long that way, n = 64 1.34x as fast; an RSAC update
    /// at T = 50, k = 510, where the transposed add eats the product's gain of about a tenth,
    /// 1.00-1.02x as long, at T = 200 0.95-1.00x.)
    Transposed,
}

/// Widest output `WeightGradient::narrow` computes.
const NARROW_TN: usize = 8;

thread_local! {
    /// `WeightGradient::transposed`'s product, kept between calls (taken while in use, so a
    /// call nested on this thread by rayon's work stealing allocates its own).
    static TRANSPOSED_SCRATCH: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl<'a, T: Scalar> WeightGradient<'a, T> {
    /// The product of one module (`a`, `b` from its offsets) if a route fits it.
    fn route(geo: &GemmGeometry, a: &'a [T], b: &'a [T], accumulate: bool) -> Option<Self> {
        let (m, n, k) = (geo.m, geo.n, geo.k);
        if geo.a_strides[0] != 1 {
            return None;
        }
        let route = if n <= NARROW_TN && m >= 64 && k >= 64 {
            Route::Narrow
        } else if m > n && m >= 256 && n >= 64 && k >= 1000 {
            Route::Transposed
        } else {
            return None;
        };
        Some(WeightGradient { m, n, k, a, a_row: geo.a_strides[1], b, b_strides: geo.b_strides, accumulate, route })
    }

    fn run(&self, c: &mut [T]) {
        match self.route {
            Route::Narrow => self.narrow(c),
            Route::Transposed => self.transposed(c),
        }
    }

    /// A narrow `n`: one pass down the rows of A, each row scaled into `n` accumulator rows
    /// that stay in L1. The first layer's `dW_ih += dxpᵀ·x` (1024 x 3, summed over 2010 rows)
    /// took the `gemm` crate 1.8 ms, about 7 GFLOP/s; this is one read of `dxp`.
    fn narrow(&self, c: &mut [T]) {
        let (m, n, b, bs) = (self.m, self.n, self.b, self.b_strides);
        let mut acc = vec![T::ZERO; n * m];
        for l in 0..self.k {
            let arow = &self.a[l * self.a_row..][..m];
            for (j, accj) in acc.chunks_exact_mut(m).enumerate() {
                let blj = b[l * bs[0] + j * bs[1]];
                for (s, &v) in accj.iter_mut().zip(arow) {
                    *s += v * blj;
                }
            }
        }
        for (i, row) in c.chunks_exact_mut(n).enumerate() {
            for (j, o) in row.iter_mut().enumerate() {
                let v = acc[j * m + i];
                *o = if self.accumulate { *o + v } else { v };
            }
        }
    }

    /// A wide `dxp` (an LSTM's is 4H wide) and a narrower `B` (`x` or `h`): computed as
    /// `cᵀ = Bᵀ·op(A)ᵀ` into a scratch and added back transposed. The `gemm` crate (it
    /// transposes a row-major output itself) then reads the wide `dxp` in whole cache lines
    /// when it packs it: computed directly, it gathers panels a few columns wide from rows 4 KiB
    /// apart, which share L1 sets. On a Zen 5, the LSTM's `dW_hh` (1024 x 256, summed over 2010
    /// rows) alone: 1.14-1.18x as fast with AVX2, 1.13x with AVX-512; inside an RSAC update,
    /// where `dxp` is no longer in cache, 57-64 -> 81-89 GFLOP/s (AVX2, a slow minute of the
    /// VM). The whole update: 0.95-1.00x as long.
    fn transposed(&self, c: &mut [T]) {
        let (m, n, k, a, b, accumulate) = (self.m, self.n, self.k, self.a, self.b, self.accumulate);
        let words = (m * n * std::mem::size_of::<T>()).div_ceil(8);
        let mut buf = TRANSPOSED_SCRATCH.with(|s| s.take());
        if buf.len() < words {
            buf = vec![0.0; words];
        }
        let s: &mut [T] = &mut bytemuck::cast_slice_mut(&mut buf[..words])[..m * n];
        // SAFETY: sᵀ[j, i] = Σ_l B[l, j]·A[l, i] reads a[l·a_row + i] (l < k, i < m) and
        // b[l·b0 + j·b1] (j < n), the same elements the direct product reads; `s` is m·n long.
        unsafe {
            T::gemm_raw(
                n,
                k,
                m,
                T::ONE,
                b.as_ptr(),
                self.b_strides[1] as isize,
                self.b_strides[0] as isize,
                a.as_ptr(),
                self.a_row as isize,
                1,
                T::ZERO,
                s.as_mut_ptr(),
                m as isize,
                1,
            );
        }
        // c[i, j] (+)= s[j, i], 32 rows of c at a time, each read along the rows of s (for an
        // LSTM they are 4 KiB apart: read down its columns instead, the add took 2x as long). On
        // the pool's threads when the product was: with the add serial, a two-thread AVX-512 RSAC
        // update took 1.00-1.03x as long as without this route, 0.95-0.97x with it split.
        const ROWS: usize = 32;
        let s = &*s;
        let add = |i0: usize, rows: &mut [T]| {
            for j in 0..n {
                let sj = &s[j * m + i0..][..rows.len() / n];
                for (r, &v) in sj.iter().enumerate() {
                    let o = &mut rows[r * n + j];
                    *o = if accumulate { *o + v } else { v };
                }
            }
        };
        if super::scalar::products_threaded(n, m, k) {
            c[..m * n].par_chunks_mut(ROWS * n).enumerate().for_each(|(b, rows)| add(b * ROWS, rows));
        } else {
            c[..m * n].chunks_mut(ROWS * n).enumerate().for_each(|(b, rows)| add(b * ROWS, rows));
        }
        TRANSPOSED_SCRATCH.with(|w| w.replace(buf));
    }
}

/// The LSTM gate kernel of one step task (10 rows of `n` units, data in L1, the BPTT cache
/// written or not) on `isa` with `group` vectors at a time (1, 2, 4 or 8; the steps use
/// `GATE_GROUP`): ns per unit over `calls` calls (`bench kernels`). None off x86-64 or without
/// `isa`.
pub fn lstm_gates_ns(
    isa: crate::backend::scalar::Isa,
    group: usize,
    n: usize,
    with_cache: bool,
    calls: usize,
) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if crate::backend::scalar::Isa::all().any(|i| i == isa) {
        return Some(simd::lstm_gates_ns(isa, group, n, with_cache, calls));
    }
    let _ = (isa, group, n, with_cache, calls);
    None
}

/// The vectors at a time `gates_task` runs its activations on.
#[cfg(target_arch = "x86_64")]
pub const GATE_GROUP: usize = simd::GATE_GROUP;

/// Threads the `gemm` crate may use for large products (rayon's pool: `RAYON_NUM_THREADS`, else
/// the core count); products with fewer than 64 rows run on one thread. Recurrent unrolls of big
/// steps use the same pool.
pub fn gemm_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// L2 cache bytes per core, read once: `ROCP_L2_BYTES` if set (e.g. `1048576`, `1M`, `2048K`),
/// else Linux's `/sys/devices/system/cpu/cpu0/cache/index*/size` of the level-2 data or unified
/// cache, else 1 MiB (the smaller of the machines this was tuned on). The recurrent steps are
/// cut for it (`rnn.rs`).
pub fn l2_bytes() -> usize {
    static L2: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let forced = L2_FORCED.load(Ordering::Relaxed) as usize;
    if forced > 0 {
        return forced;
    }
    *L2.get_or_init(|| {
        let parse = |s: &str| {
            let s = s.trim();
            let (num, mult) = match s.chars().last() {
                Some('K' | 'k') => (&s[..s.len() - 1], 1usize << 10),
                Some('M' | 'm') => (&s[..s.len() - 1], 1 << 20),
                _ => (s, 1),
            };
            num.trim().parse::<usize>().ok().map(|n| n * mult).filter(|&n| n > 0)
        };
        if let Some(n) = std::env::var("ROCP_L2_BYTES").ok().as_deref().and_then(parse) {
            return n;
        }
        for i in 0..8 {
            let dir = format!("/sys/devices/system/cpu/cpu0/cache/index{i}");
            let read = |f: &str| std::fs::read_to_string(format!("{dir}/{f}")).ok();
            let (Some(level), Some(kind), Some(size)) = (read("level"), read("type"), read("size")) else { continue };
            if level.trim() == "2" && kind.trim() != "Instruction" {
                if let Some(n) = parse(&size) {
                    return n;
                }
            }
        }
        1 << 20
    })
}

static L2_FORCED: AtomicU64 = AtomicU64::new(0);

/// Makes `l2_bytes` answer `bytes` from now on (None: back to what it read), for tests that check
/// that results do not depend on how steps are cut.
#[doc(hidden)]
pub fn force_l2_bytes(bytes: Option<usize>) {
    L2_FORCED.store(bytes.unwrap_or(0) as u64, Ordering::Relaxed);
}

/// Normal numbers `counter .. counter + o.len()` of stream `key` into `o`.
fn randn_into<T: Scalar>(o: &mut [T], key: u64, counter: u64) {
    let mut i = 0usize;
    while i < o.len() {
        let idx = counter + i as u64;
        let (block, lane) = (idx / 4, (idx % 4) as usize);
        // f32 backends use the f32 formula so they match the GPU bit for bit in the words
        // and to rounding in the transcendental functions.
        let vals: [f64; 4] = if std::mem::size_of::<T>() == 4 {
            philox::normal_block_f32(key, block).map(|v| v as f64)
        } else {
            philox::normal_block_f64(key, block)
        };
        for &v in &vals[lane..] {
            if i >= o.len() {
                break;
            }
            o[i] = T::from_f64(v);
            i += 1;
        }
    }
}
