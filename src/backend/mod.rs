//! The op interface every algorithm talks to, and its two executors.
//!
//! Tensors live on the backend (host memory for [`cpu::CpuBackend`], GPU buffers for
//! [`gpu::GpuBackend`]). Ops *enqueue* work and return immediately; only [`Backend::read`]
//! brings values back to the host (and, on the GPU, submits what was recorded).
//!
//! A tensor is a cheap handle: a view (`offset`, `shape`) into a storage buffer. Views let a
//! whole parameter set live in one flat buffer so Adam, polyak averaging and gradient norms
//! are one dispatch each, while layers see their weights as ordinary matrices.
//!
//! Rules shared by both backends (checked on both, so a bug shows up on the CPU first):
//! - an op's output must not share storage with any of its inputs, except for the ops that are
//!   documented as in-place (`adam`, `polyak`, `clip_by_norm`, `gemm` with `accumulate`);
//! - shapes must agree exactly; there is no implicit broadcasting except the module dimension of
//!   [`Backend::gemm`] and the per-row mask of [`Backend::sum_rows`].

pub mod cpu;
pub mod device;
pub mod gpu;
pub mod losses;
pub mod philox;
pub mod scalar;
pub mod view;

pub use device::{DeviceChoice, DeviceKind};
pub use losses::{AlphaStep, LossShape, SacGrad};
pub use scalar::Scalar;

/// Activation fused into the epilogue of a GEMM (applied after the bias).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Identity,
    Relu,
    Tanh,
}

impl Act {
    pub(crate) fn code(self) -> u32 {
        match self {
            Act::Identity => 0,
            Act::Relu => 1,
            Act::Tanh => 2,
        }
    }
}

/// Options of one (module-batched) matrix product `out[m] = act(op(a[m]) · op(b[m]) + bias[m])`.
///
/// Shapes: `a` is `[Ma, rows, k]` (`[Ma, k, rows]` when `trans_a`), `b` is `[Mb, k, n]`
/// (`[Mb, n, k]` when `trans_b`), `bias` is `[Mbias, n]`, `out` is `[M, rows, n]`. Each of
/// `Ma`, `Mb`, `Mbias` is either `M` (one matrix per module) or 1 (shared by all modules), and a
/// 2-D tensor counts as one module. PyTorch's `nn.Linear` (`y = x·Wᵀ + b`, `W: [out, in]`) is
/// `trans_b = true`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gemm {
    pub trans_a: bool,
    pub trans_b: bool,
    pub act: Act,
    /// `out += op(a)·op(b)` instead of `out = ...` (gradient accumulation; needs `Act::Identity`
    /// and no bias).
    pub accumulate: bool,
}

impl Default for Gemm {
    fn default() -> Self {
        Gemm { trans_a: false, trans_b: false, act: Act::Identity, accumulate: false }
    }
}

impl Gemm {
    pub fn nn() -> Self {
        Self::default()
    }
    pub fn nt() -> Self {
        Gemm { trans_b: true, ..Self::default() }
    }
    pub fn tn() -> Self {
        Gemm { trans_a: true, ..Self::default() }
    }
    pub fn act(mut self, act: Act) -> Self {
        self.act = act;
        self
    }
    pub fn accumulate(mut self) -> Self {
        self.accumulate = true;
        self
    }
}

/// Elementwise ops of one input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    Relu,
    Tanh,
    Sigmoid,
    /// `alpha · x`
    Scale(f32),
}

/// Elementwise ops of two inputs. The `*Grad` ops are the backward passes of the activations,
/// written in terms of the forward *output* `y` (what layers keep): `a = dy`, `b = y`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binary {
    Add,
    Sub,
    Mul,
    /// `dy · [y > 0]`
    ReluGrad,
    /// `dy · (1 − y²)`
    TanhGrad,
    /// `dy · y · (1 − y)`
    SigmoidGrad,
}

/// Hyper-parameters of one bias-corrected Adam step (PyTorch's `torch.optim.Adam`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamStep {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// 1-based step count after this update (used for bias correction).
    pub step: u32,
}

impl AdamStep {
    pub fn new(lr: f32, step: u32) -> Self {
        AdamStep { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, step }
    }
    /// The two bias-correction factors, computed once on the host in f64 so both backends use
    /// the same values.
    pub fn corrections(&self) -> (f64, f64) {
        let t = self.step.max(1) as i32;
        (1.0 - (self.beta1 as f64).powi(t), 1.0 - (self.beta2 as f64).powi(t))
    }
}

/// Geometry of [`Backend::copy_blocks`]: index `(i, j, k, l)` reads
/// `i·src_strides[0] + j·src_strides[1] + k·src_strides[2] + l` and writes the same with
/// `dst_strides`; `l` runs over contiguous elements.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blocks {
    pub dims: [usize; 4],
    pub src_strides: [usize; 3],
    pub dst_strides: [usize; 3],
    /// The fill value when there is no source.
    pub value: f32,
}

impl Blocks {
    /// `count` blocks of `len` contiguous elements, `src_stride` / `dst_stride` apart.
    pub fn rows(count: usize, len: usize, src_stride: usize, dst_stride: usize) -> Blocks {
        Blocks {
            dims: [1, 1, count, len],
            src_strides: [0, 0, src_stride],
            dst_strides: [0, 0, dst_stride],
            value: 0.0,
        }
    }
    pub fn elements(&self) -> usize {
        self.dims.iter().product()
    }
    /// One past the largest index read (`strides`) or written.
    pub fn extent(&self, strides: &[usize; 3]) -> usize {
        if self.elements() == 0 {
            return 0;
        }
        (0..3).map(|i| (self.dims[i] - 1) * strides[i]).sum::<usize>() + self.dims[3]
    }
    /// Both backends' checks: the blocks stay inside the views.
    pub fn check(&self, src_len: Option<usize>, dst_len: usize) {
        assert!(self.extent(&self.dst_strides) <= dst_len, "copy_blocks: {self:?} writes past a view of {dst_len}");
        if let Some(n) = src_len {
            assert!(self.extent(&self.src_strides) <= n, "copy_blocks: {self:?} reads past a view of {n}");
        }
    }
}

/// Recurrent cell types, with PyTorch's gate orders (LSTM i,f,g,o; GRU r,z,n; VRNN = Elman RNN
/// with tanh).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cell {
    Lstm,
    Gru,
    Vrnn,
}

impl Cell {
    /// Gate blocks in `weight_ih` / `weight_hh` (rows = gates · hidden).
    pub fn gates(self) -> usize {
        match self {
            Cell::Lstm => 4,
            Cell::Gru => 3,
            Cell::Vrnn => 1,
        }
    }
    /// Values per hidden unit the forward pass keeps for BPTT (LSTM i,f,g,o; GRU r,z,n and the
    /// recurrent part of n; VRNN keeps nothing beyond its outputs).
    pub fn cache_width(self) -> usize {
        match self {
            Cell::Lstm => 4,
            Cell::Gru => 4,
            Cell::Vrnn => 0,
        }
    }
    pub(crate) fn code(self) -> u32 {
        match self {
            Cell::Lstm => 0,
            Cell::Gru => 1,
            Cell::Vrnn => 2,
        }
    }
}

/// Geometry of a module-batched recurrent layer over `steps` time steps. Sequence tensors are
/// time-major:
///
/// | tensor | shape | content |
/// |---|---|---|
/// | `xp` | `[M, T, B, G·H]` | input projection `x·W_ihᵀ + b_ih` of every step |
/// | `w_hh`, `b_hh` | `[M, G·H, H]`, `[M, G·H]` | recurrent weights (PyTorch layout) |
/// | `hs`, `cs` | `[M, T+1, B, H]` | states; index 0 is the initial state, `t+1` the output of step `t` (`cs`: LSTM only) |
/// | `cache` | `[M, T, B, W·H]` | gate activations kept for BPTT ([`Cell::cache_width`]) |
/// | `dh_out` | `[M, T, B, H]` | upstream gradient of every output `hs[t+1]` |
/// | `mask` | `[T, B]` | 1 on valid steps, 0 on padding: multiplies `dh_out` |
/// | `dxp` | `[M, T, B, G·H]` | gradient of `xp` (so of `b_ih`, `W_ih` and the input) |
/// | `da` | `[M, T, B, G·H]` | GRU only: gradient of the recurrent pre-activations `h·W_hhᵀ + b_hh` (differs from `dxp` in the n block) |
/// | `carry` | `[M, B, H]` | state gradient carried from step t+1 to t (LSTM: dc; GRU: dh·z); zero it before the last step |
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RnnShape {
    pub cell: Cell,
    pub modules: usize,
    pub steps: usize,
    pub batch: usize,
    pub hidden: usize,
}

/// The buffers of one recurrent layer's forward pass (see [`RnnShape`]).
pub struct RnnForward<'a, T> {
    pub xp: &'a T,
    pub w_hh: &'a T,
    pub b_hh: &'a T,
    pub hs: &'a T,
    /// LSTM only.
    pub cs: Option<&'a T>,
    /// None: forward only (targets, acting), nothing kept for BPTT.
    pub cache: Option<&'a T>,
}

/// The buffers of one recurrent layer's backward pass (see [`RnnShape`]).
pub struct RnnBackward<'a, T> {
    pub dh_out: &'a T,
    pub mask: Option<&'a T>,
    pub w_hh: &'a T,
    pub hs: &'a T,
    pub cs: Option<&'a T>,
    pub cache: &'a T,
    pub dxp: &'a T,
    /// GRU only.
    pub da: Option<&'a T>,
    pub carry: &'a T,
}

impl RnnShape {
    pub fn gh(&self) -> usize {
        self.cell.gates() * self.hidden
    }
    /// Checks every buffer's size against the geometry (same message on both backends).
    pub fn check_forward<T: TensorView>(&self, t: usize, f: &RnnForward<T>) {
        let (m, tt, b, h, gh) = (self.modules, self.steps, self.batch, self.hidden, self.gh());
        assert!(t < tt, "rnn step {t} of {tt}");
        let want = |name: &str, x: &T, n: usize| assert_eq!(x.len(), n, "rnn {name}: {:?} for {self:?}", x.shape());
        want("xp", f.xp, m * tt * b * gh);
        want("w_hh", f.w_hh, m * gh * h);
        want("b_hh", f.b_hh, m * gh);
        want("hs", f.hs, m * (tt + 1) * b * h);
        if self.cell == Cell::Lstm {
            want("cs", f.cs.expect("LSTM needs cs"), m * (tt + 1) * b * h);
        }
        if let Some(c) = f.cache.filter(|_| self.cell.cache_width() > 0) {
            want("cache", c, m * tt * b * self.cell.cache_width() * h);
        }
    }
    pub fn check_backward<T: TensorView>(&self, t: usize, g: &RnnBackward<T>) {
        let (m, tt, b, h, gh) = (self.modules, self.steps, self.batch, self.hidden, self.gh());
        assert!(t < tt, "rnn step {t} of {tt}");
        let want = |name: &str, x: &T, n: usize| assert_eq!(x.len(), n, "rnn {name}: {:?} for {self:?}", x.shape());
        want("dh_out", g.dh_out, m * tt * b * h);
        if let Some(mk) = g.mask {
            want("mask", mk, tt * b);
        }
        want("w_hh", g.w_hh, m * gh * h);
        want("hs", g.hs, m * (tt + 1) * b * h);
        if self.cell == Cell::Lstm {
            want("cs", g.cs.expect("LSTM needs cs"), m * (tt + 1) * b * h);
        }
        if self.cell.cache_width() > 0 {
            want("cache", g.cache, m * tt * b * self.cell.cache_width() * h);
        }
        want("dxp", g.dxp, m * tt * b * gh);
        if self.cell == Cell::Gru {
            want("da", g.da.expect("GRU needs da"), m * tt * b * gh);
        }
        want("carry", g.carry, m * b * h);
    }
}

/// What every tensor handle can tell about itself.
pub trait TensorView: Clone {
    fn shape(&self) -> &[usize];
    /// Element offset of this view inside its storage.
    fn offset(&self) -> usize;
    fn len(&self) -> usize {
        self.shape().iter().product()
    }
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Same elements, another shape (the element count must match).
    fn reshape(&self, shape: &[usize]) -> Self;
    /// A contiguous sub-range `[start, start + numel(shape))` of this view, with `shape`.
    fn sub(&self, start: usize, shape: &[usize]) -> Self;
    /// Whether two views share one storage buffer.
    fn same_storage(&self, other: &Self) -> bool;
}

/// The backend interface: device-resident tensors and the ops later layers need.
///
/// All ops are asynchronous on the GPU (recorded into one command encoder); [`Backend::read`]
/// is the only synchronisation point besides [`Backend::flush`].
/// `Send + Sync`: independent work (the seeds of a CPU run) may share one backend across threads.
pub trait Backend: Send + Sync {
    /// Host element type: `f32` on the GPU; `f32` or `f64` on the CPU.
    type Elem: Scalar;
    type Tensor: TensorView + Send + Sync;

    /// Human-readable description of the executor (printed at start).
    fn describe(&self) -> String;
    /// Whether this is the CPU backend (tensors in host memory, ops run at the call).
    fn is_cpu(&self) -> bool;

    /// A new zero-filled tensor.
    fn zeros(&self, shape: &[usize]) -> Self::Tensor;
    /// A new tensor holding `data` (row-major).
    #[allow(clippy::wrong_self_convention)] // a constructor on the backend, which it needs
    fn from_host(&self, data: &[Self::Elem], shape: &[usize]) -> Self::Tensor;
    /// Overwrite the contents of `t` with `data` (in submission order with the enqueued ops).
    fn write(&self, t: &Self::Tensor, data: &[Self::Elem]);
    /// Read `t` back to the host; waits for every op enqueued so far.
    fn read(&self, t: &Self::Tensor) -> Vec<Self::Elem>;
    /// Submit recorded work without waiting (no-op on the CPU).
    fn flush(&self);

    /// `t[i] = value`
    fn fill(&self, t: &Self::Tensor, value: f32);
    /// `dst = src` (same element count)
    fn copy(&self, src: &Self::Tensor, dst: &Self::Tensor);

    /// Module-batched matrix product with optional transposes, bias and fused activation.
    fn gemm(&self, a: &Self::Tensor, b: &Self::Tensor, bias: Option<&Self::Tensor>, out: &Self::Tensor, g: Gemm);

    fn unary(&self, op: Unary, x: &Self::Tensor, out: &Self::Tensor);
    fn binary(&self, op: Binary, a: &Self::Tensor, b: &Self::Tensor, out: &Self::Tensor);

    /// Column sums over rows: `x` is `[M, N, C]` (or `[N, C]`), `out` is `[M, C]`,
    /// `out[m, c] (+)= Σ_n mask[n] · x[m, n, c]`, divided by `Σ_n mask[n]` (or `N` without a mask)
    /// when `mean`. `mask` is `[N]`, shared by the modules. `accumulate` adds to `out`.
    fn sum_rows(&self, x: &Self::Tensor, mask: Option<&Self::Tensor>, out: &Self::Tensor, mean: bool, accumulate: bool);

    /// Copy `ncols` columns: `dst[r, dst_col + j] = src[r, src_col + j]` for every row `r`
    /// (the last dimension is the column; all leading dimensions are rows and must agree).
    /// Concatenation and slicing along features are both made of this.
    fn copy_cols(&self, src: &Self::Tensor, src_col: usize, dst: &Self::Tensor, dst_col: usize, ncols: usize);

    /// A strided 4-D copy (or fill, `src = None`): for every `(i, j, k, l) < b.dims`,
    /// `dst[i·ds₀ + j·ds₁ + k·ds₂ + l] = src[i·ss₀ + j·ss₁ + k·ss₂ + l]` (or `b.value`), indices
    /// relative to each view. One dispatch moves every module's or seed's block at once
    /// (initial states, step ranges of sequences, concatenated critic inputs).
    fn copy_blocks(&self, src: Option<&Self::Tensor>, dst: &Self::Tensor, b: &Blocks);

    /// `out[i, :] = src[idx[i], :]` over the last dimension (`src` `[R, C]`, `out` `[len(idx), C]`).
    fn gather_rows(&self, src: &Self::Tensor, idx: &[u32], out: &Self::Tensor);

    /// One bias-corrected Adam step, in place over `params`, `m`, `v` (flat, same length as
    /// `grads`).
    fn adam(&self, params: &Self::Tensor, grads: &Self::Tensor, m: &Self::Tensor, v: &Self::Tensor, step: AdamStep);

    /// `target = rho · target + (1 − rho) · source`, in place.
    fn polyak(&self, target: &Self::Tensor, source: &Self::Tensor, rho: f32);

    /// Row sums of squares: with `G = out.len()` rows, `x` is `[G, L]` and `out[g] = Σ_i x[g, i]²`
    /// (for gradient norms; one row: the whole view; one row per seed: per-seed norms).
    fn sum_squares(&self, x: &Self::Tensor, out: &Self::Tensor);

    /// In place, per row: with `G = sumsq.len()` rows of `g` (`[G, L]`),
    /// `g[r, :] *= min(1, max_norm / sqrt(sumsq[r]))` (gradient-norm clipping that stays on the
    /// device; a NaN norm spreads).
    fn clip_by_norm(&self, g: &Self::Tensor, sumsq: &Self::Tensor, max_norm: f32);

    /// Standard normal noise from the counter-based Philox4x32-10 generator: element `i` of
    /// `out` is normal number `counter + i` of stream `key` (see [`philox`]). The same key and
    /// counter give the same numbers on every backend (to float rounding of `ln`/`cos`/`sin`).
    fn randn(&self, out: &Self::Tensor, key: u64, counter: u64);

    /// Standard normals of one stream per seed: `out` is `[S, L]` and row `s` holds normal
    /// numbers `counter .. counter + L` of stream `keys[s]` (`keys` is `[S, 4]`, each key as
    /// four 16-bit words: [`losses::key_words`]). The same stream as [`Backend::randn`].
    fn randn_streams(&self, out: &Self::Tensor, keys: &Self::Tensor, counter: u64);

    // The loss algebra of an update (see [`losses`] for shapes and the statistics layout).

    /// The TD target `y = rew + γ(1 − done)·(min_k q_next[k] − α·logp)`, the minimum over the
    /// seed's critics (NaN wins), `α = exp(log_alpha[s])`; `logp` is SAC's log π of the next
    /// action (None: no entropy term).
    #[allow(clippy::too_many_arguments)]
    fn td_target(
        &self,
        sh: &LossShape,
        q_next: &Self::Tensor,
        logp: Option<&Self::Tensor>,
        log_alpha: &Self::Tensor,
        rew: &Self::Tensor,
        done: &Self::Tensor,
        gamma: f64,
        y: &Self::Tensor,
    );

    /// SAC's reparameterised sample from `head` (mean, log σ): `a = tanh(μ + σ ε)` with
    /// `σ = exp(clamp(log σ))`, and `logp = Σ_d log N(u; μ, σ) − log(1 − tanh²u)` per row.
    fn squash(&self, sh: &LossShape, head: &Self::Tensor, eps: &Self::Tensor, a: &Self::Tensor, logp: &Self::Tensor);

    /// TD3's smoothed target action `out = clamp(μ + clamp(noise·ε, −clip, clip), −1, 1)`
    /// (elementwise; NaN passes).
    fn smooth_action(&self, mu: &Self::Tensor, eps: &Self::Tensor, noise: f64, clip: f64, out: &Self::Tensor);

    /// The critics' masked squared error: `dq = 2w(q − y)` for every critic; adds each seed's
    /// Q means, losses and the Pearson r of Q1, Q2 to `stats`, and records the first
    /// non-finite loss with `update`.
    #[allow(clippy::too_many_arguments)]
    fn critic_loss(
        &self,
        sh: &LossShape,
        q: &Self::Tensor,
        y: &Self::Tensor,
        w: &Self::Tensor,
        dq: &Self::Tensor,
        stats: &Self::Tensor,
        update: u64,
    );

    /// The actor loss `Σ w (α·logp − Q_k(a))`, with `k` the smaller of twin critics
    /// (`twin_min`, SAC) or critic 1 (DDPG, TD3), and without the entropy term when `logp` is
    /// None; `dqa = ∂L/∂Q` (−w at the chosen critic, 0 at the other). Adds the loss and the
    /// entropy `−Σ w logp` to `stats`; records a non-finite loss with `update`.
    #[allow(clippy::too_many_arguments)]
    fn actor_loss(
        &self,
        sh: &LossShape,
        qa: &Self::Tensor,
        logp: Option<&Self::Tensor>,
        log_alpha: &Self::Tensor,
        w: &Self::Tensor,
        twin_min: bool,
        dqa: &Self::Tensor,
        stats: &Self::Tensor,
        update: u64,
    );

    /// The gradient of the actor loss with respect to the actor's output, from the critics'
    /// action-input gradients `dxa` (`[S·K, n, A]`, summed over the seed's critics): the actions
    /// themselves (DDPG, TD3: `dout` `[S, n, A]`), or through SAC's sample and its
    /// log-probability into (μ, log σ) (`dout` `[S, n, 2A]`; no gradient where log σ is clamped).
    fn actor_grad(
        &self,
        sh: &LossShape,
        dxa: &Self::Tensor,
        sac: Option<SacGrad<'_, Self::Tensor>>,
        dout: &Self::Tensor,
    );

    /// SAC's temperature: `g = Σ w_alpha (−logp − H̄)`, the loss `log α · g` (before the step)
    /// into `stats`, one Adam step of `log_alpha` on `g` (`alpha_opt` holds m, v, step count),
    /// and `α` after the step into `stats`. Seeds whose `w_alpha` sums to 0 are left alone.
    #[allow(clippy::too_many_arguments)]
    fn alpha_step(
        &self,
        sh: &LossShape,
        logp: &Self::Tensor,
        w_alpha: &Self::Tensor,
        log_alpha: &Self::Tensor,
        alpha_opt: &Self::Tensor,
        stats: &Self::Tensor,
        step: AlphaStep,
    );

    /// Step `t` of a recurrent layer, fused: `a = xp[t] + hs[t]·W_hhᵀ + b_hh`, the cell's gate
    /// nonlinearities and state update, writing `hs[t+1]` (and `cs[t+1]`, `cache[t]`).
    fn rnn_step(&self, shape: &RnnShape, t: usize, f: &RnnForward<Self::Tensor>);

    /// Reverse step `t` of BPTT (call for `t = T−1 … 0`), fused: `dh = mask·dh_out[t] +
    /// da[t+1]·W_hh (+ carry)`, then the gate gradients of step `t` into `dxp[t]` (`da[t]`) and
    /// the new `carry`.
    fn rnn_step_backward(&self, shape: &RnnShape, t: usize, g: &RnnBackward<Self::Tensor>);

    /// Every step of a recurrent layer forward, `t = 0 … T−1` ([`Backend::rnn_step`] each).
    /// One call per layer lets an executor keep its threads across steps (the CPU does).
    fn rnn_forward(&self, shape: &RnnShape, f: &RnnForward<Self::Tensor>) {
        for t in 0..shape.steps {
            self.rnn_step(shape, t, f);
        }
    }

    /// A whole layer forward from its input: `f.xp = x·W_ihᵀ (+ b_ih)` for every step (`x`
    /// `[Mx, T·B, in]`, Mx = 1 or M; `w_ih` `[M, G·H, in]`), then [`Backend::rnn_forward`].
    /// `f.xp` is then workspace: an executor may fold a narrow input's projection into the steps
    /// and leave it unwritten (the CPU does, see `CpuBackend`).
    fn rnn_layer_forward(
        &self,
        shape: &RnnShape,
        x: &Self::Tensor,
        w_ih: &Self::Tensor,
        b_ih: Option<&Self::Tensor>,
        f: &RnnForward<Self::Tensor>,
    ) {
        self.gemm(x, w_ih, b_ih, f.xp, Gemm::nt());
        self.rnn_forward(shape, f);
    }

    /// Every BPTT step, `t = T−1 … 0` ([`Backend::rnn_step_backward`] each). With `bias_grads`
    /// `(db_ih, db_hh)` (each `[M, G·H]`), also the bias gradients: `db_ih += Σ_{t,b} dxp` and
    /// `db_hh += Σ_{t,b} da` (`dxp` for LSTM and VRNN), as [`Backend::sum_rows`] would add them;
    /// an executor may sum while the steps write (the CPU does).
    fn rnn_backward(
        &self,
        shape: &RnnShape,
        g: &RnnBackward<Self::Tensor>,
        bias_grads: Option<(&Self::Tensor, &Self::Tensor)>,
    ) {
        for t in (0..shape.steps).rev() {
            self.rnn_step_backward(shape, t, g);
        }
        if let Some((db_ih, db_hh)) = bias_grads {
            let rows = [shape.modules, shape.steps * shape.batch, shape.gh()];
            self.sum_rows(&g.dxp.reshape(&rows), None, db_ih, false, true);
            self.sum_rows(&g.da.unwrap_or(g.dxp).reshape(&rows), None, db_hh, false, true);
        }
    }
}

/// Number of modules and the matrix shape `(rows, cols)` of a tensor: a 2-D tensor is one
/// module, a 3-D tensor's first dimension is the module count.
pub fn module_shape(shape: &[usize]) -> (usize, usize, usize) {
    match shape.len() {
        1 => (1, 1, shape[0]),
        2 => (1, shape[0], shape[1]),
        3 => (shape[0], shape[1], shape[2]),
        _ => panic!("expected a 1-, 2- or 3-D tensor, got shape {shape:?}"),
    }
}

/// Resolved geometry of a GEMM call, shared by both backends so shape errors read the same.
#[derive(Clone, Copy, Debug)]
pub struct GemmGeometry {
    pub modules: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// Element strides of `a` viewed as `op(a)`: row, column, module (0 = shared).
    pub a_strides: [usize; 3],
    pub b_strides: [usize; 3],
    pub bias_module_stride: usize,
}

impl GemmGeometry {
    pub fn new(a: &[usize], b: &[usize], bias: Option<&[usize]>, out: &[usize], g: &Gemm) -> GemmGeometry {
        let (ma, ar, ac) = module_shape(a);
        let (mb, br, bc) = module_shape(b);
        let (mo, m, n) = module_shape(out);
        let (am, ak) = if g.trans_a { (ac, ar) } else { (ar, ac) };
        let (bk, bn) = if g.trans_b { (bc, br) } else { (br, bc) };
        assert!(
            am == m && bn == n && ak == bk,
            "gemm: op(a) is {am}x{ak}, op(b) is {bk}x{bn}, out is {m}x{n} (a {a:?}, b {b:?}, out {out:?}, {g:?})"
        );
        assert!(
            (ma == mo || ma == 1) && (mb == mo || mb == 1),
            "gemm: module counts a={ma}, b={mb} must be 1 or out's {mo}"
        );
        assert!(
            !(g.accumulate && (g.act != Act::Identity || bias.is_some())),
            "gemm: accumulate needs Act::Identity and no bias"
        );
        // op(a)[i, kk] = a[i, kk] or a[kk, i]
        let a_strides = if g.trans_a { [1, ac, ar * ac] } else { [ac, 1, ar * ac] };
        let b_strides = if g.trans_b { [1, bc, br * bc] } else { [bc, 1, br * bc] };
        let a_strides = [a_strides[0], a_strides[1], if ma == 1 { 0 } else { a_strides[2] }];
        let b_strides = [b_strides[0], b_strides[1], if mb == 1 { 0 } else { b_strides[2] }];
        let bias_module_stride = match bias {
            None => 0,
            Some(s) => {
                let (mbias, r, c) = module_shape(s);
                let (mbias, c) = if s.len() == 1 {
                    (1, c)
                } else if s.len() == 2 {
                    (r, c)
                } else {
                    (mbias * r, c)
                };
                assert!(c == n, "gemm: bias has {c} columns, out has {n}");
                assert!(mbias == 1 || mbias == mo, "gemm: bias module count {mbias} must be 1 or {mo}");
                if mbias == 1 {
                    0
                } else {
                    n
                }
            }
        };
        GemmGeometry { modules: mo, m, n, k: ak, a_strides, b_strides, bias_module_stride }
    }

    pub fn flops(&self) -> f64 {
        2.0 * (self.modules * self.m * self.n * self.k) as f64
    }
}

/// Shared shape check for `sum_rows`: returns `(modules, rows, cols)`.
pub fn sum_rows_geometry(x: &[usize], mask: Option<&[usize]>, out: &[usize]) -> (usize, usize, usize) {
    let (m, n, c) = module_shape(x);
    let (mo, co) = match out.len() {
        1 => (1, out[0]),
        2 => (out[0], out[1]),
        _ => panic!("sum_rows: out must be [M, C] or [C], got {out:?}"),
    };
    assert!(mo == m && co == c, "sum_rows: x {x:?} gives [{m}, {c}], out is {out:?}");
    if let Some(ms) = mask {
        assert!(ms.iter().product::<usize>() == n, "sum_rows: mask {ms:?} must have {n} elements");
    }
    (m, n, c)
}

/// Shared shape check for `copy_cols`: returns `(rows, src_cols, dst_cols)`.
pub fn copy_cols_geometry(
    src: &[usize],
    src_col: usize,
    dst: &[usize],
    dst_col: usize,
    ncols: usize,
) -> (usize, usize, usize) {
    let sc = *src.last().expect("copy_cols: scalar src");
    let dc = *dst.last().expect("copy_cols: scalar dst");
    let sr: usize = src[..src.len() - 1].iter().product();
    let dr: usize = dst[..dst.len() - 1].iter().product();
    assert!(sr == dr, "copy_cols: src {src:?} and dst {dst:?} have different row counts");
    assert!(src_col + ncols <= sc && dst_col + ncols <= dc, "copy_cols: columns out of range");
    (sr, sc, dc)
}
