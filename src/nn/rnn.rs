//! The recurrent summarizer: L stacked LSTM/GRU/VRNN layers of H units over a batch of
//! sequences, zero initial state, an output at every step; M independent modules (actor, Q1,
//! Q2, targets, seeds) in every dispatch.
//!
//! Per layer the forward pass is one GEMM for the input projection of all steps, then one fused
//! dispatch per step (`Backend::rnn_layer_forward`: `rnn_step` for every step; the CPU folds a
//! narrow input's projection into its steps). BPTT is one fused
//! dispatch per step in reverse time (`Backend::rnn_backward`), then the weight gradients as
//! GEMMs over all steps at once.
//! Sequences are time-major: `x` is `[Mx, T, B, in]` (Mx = 1: one input shared by all modules),
//! outputs are `[M, T, B, H]`. Parameter names are `torch.nn.LSTM`'s: `weight_ih_l{k}`
//! `[G·H, in]`, `weight_hh_l{k}` `[G·H, H]`, `bias_ih_l{k}`, `bias_hh_l{k}` (module dim first).

use super::{HostRng, Params, ParamsBuilder};
use crate::backend::{Backend, Binary, Blocks, Cell, Gemm, RnnBackward, RnnForward, RnnShape, TensorView};

#[derive(Clone, Debug)]
pub struct Rnn {
    pub cell: Cell,
    pub layers: usize,
    pub input: usize,
    pub hidden: usize,
    pub modules: usize,
    pub prefix: String,
}

/// Buffers of one layer, sized for up to `t_max` steps of `b_max` sequences.
struct LayerWork<B: Backend> {
    xp: B::Tensor,
    hs: B::Tensor,
    cs: B::Tensor,
    cache: B::Tensor,
    /// `b_ih + b_hh` (LSTM, VRNN: both only appear summed, so the steps add them at once and
    /// the input projection needs no bias pass over its `T·B·G·H` outputs)
    bias: B::Tensor,
    /// Contiguous outputs `[M, T, B, H]`.
    out: B::Tensor,
    /// Contiguous previous states `hs[0..T]` of every module, for `dW_hh`.
    hprev: B::Tensor,
    dxp: B::Tensor,
    da: B::Tensor,
    carry: B::Tensor,
    /// Gradient of this layer's output (written by the layer above; the top layer's comes from
    /// the caller).
    dout: B::Tensor,
}

pub struct RnnWork<B: Backend> {
    t_max: usize,
    b_max: usize,
    layers: Vec<LayerWork<B>>,
}

/// Carried state for step-by-step inference: per layer `h` (and `c`) of `[M, B, H]`.
pub struct RnnState<B: Backend> {
    pub h: Vec<B::Tensor>,
    pub c: Vec<B::Tensor>,
}

impl Rnn {
    /// PyTorch's init for recurrent layers: every weight and bias U(±1/√H).
    #[allow(clippy::too_many_arguments)]
    pub fn declare(
        pb: &mut ParamsBuilder,
        prefix: &str,
        cell: Cell,
        layers: usize,
        input: usize,
        hidden: usize,
        modules: usize,
        rng: &mut HostRng,
    ) -> Rnn {
        let gh = cell.gates() * hidden;
        let bound = 1.0 / (hidden as f64).sqrt();
        for l in 0..layers {
            let inp = if l == 0 { input } else { hidden };
            pb.add(format!("{prefix}weight_ih_l{l}"), &[modules, gh, inp], || rng.symmetric(bound));
            pb.add(format!("{prefix}weight_hh_l{l}"), &[modules, gh, hidden], || rng.symmetric(bound));
            pb.add(format!("{prefix}bias_ih_l{l}"), &[modules, gh], || rng.symmetric(bound));
            pb.add(format!("{prefix}bias_hh_l{l}"), &[modules, gh], || rng.symmetric(bound));
        }
        Rnn { cell, layers, input, hidden, modules, prefix: prefix.to_string() }
    }

    fn name(&self, what: &str, l: usize) -> String {
        format!("{}{what}_l{l}", self.prefix)
    }

    fn shape(&self, t: usize, b: usize) -> RnnShape {
        RnnShape { cell: self.cell, modules: self.modules, steps: t, batch: b, hidden: self.hidden }
    }

    /// Whether the steps add `b_ih + b_hh` (`LayerWork::bias`) rather than the input projection
    /// `b_ih`: not for GRU, whose `b_hn` sits inside the reset product.
    fn summed_bias(&self) -> bool {
        self.cell != Cell::Gru
    }

    /// Layer outputs `[M, T, B, H]` of the last forward over `t` steps of `b` sequences (a
    /// contiguous copy of `hs[1..]`: one dispatch for every module count, so batching seeds
    /// adds no dispatches). One module's `hs[1..]` is contiguous already: on the CPU, where a
    /// view costs nothing and the copy 2 MB at the paper's size, that is what is returned.
    fn outputs<B: Backend>(&self, be: &B, lw: &LayerWork<B>, t: usize, b: usize) -> B::Tensor {
        if self.states_in_place(be) {
            lw.hs.sub(b * self.hidden, &[1, t, b, self.hidden])
        } else {
            lw.out.sub(0, &[self.modules, t, b, self.hidden])
        }
    }

    /// Whether `outputs` and BPTT's `h_prev` are views of `hs` rather than copies.
    fn states_in_place<B: Backend>(&self, be: &B) -> bool {
        self.modules == 1 && be.is_cpu()
    }

    pub fn work<B: Backend>(&self, be: &B, t_max: usize, b_max: usize) -> RnnWork<B> {
        let (m, h, gh) = (self.modules, self.hidden, self.cell.gates() * self.hidden);
        let n = t_max * b_max;
        let layers = (0..self.layers)
            .map(|_| LayerWork {
                xp: be.zeros(&[m * n * gh]),
                hs: be.zeros(&[m * (t_max + 1) * b_max * h]),
                cs: be.zeros(&[m * (t_max + 1) * b_max * h]),
                cache: be.zeros(&[(m * n * self.cell.cache_width() * h).max(1)]),
                bias: be.zeros(&[m * gh]),
                // views of hs instead (`states_in_place`): nothing to hold
                out: be.zeros(&[if self.states_in_place(be) { 1 } else { m * n * h }]),
                hprev: be.zeros(&[if self.states_in_place(be) { 1 } else { m * n * h }]),
                dxp: be.zeros(&[m * n * gh]),
                da: be.zeros(&[m * n * gh]),
                carry: be.zeros(&[m * b_max * h]),
                dout: be.zeros(&[m * n * h]),
            })
            .collect();
        RnnWork { t_max, b_max, layers }
    }

    pub fn zero_state<B: Backend>(&self, be: &B, batch: usize) -> RnnState<B> {
        let z = || (0..self.layers).map(|_| be.zeros(&[self.modules, batch, self.hidden])).collect();
        RnnState { h: z(), c: z() }
    }

    /// Run over `t` steps of `b` sequences. With `keep`, activations are stored for
    /// [`Rnn::backward`]; without, this is the forward-only mode of targets and acting. With
    /// `state`, the initial state is taken from it and the final state written back (step-by-step
    /// inference); otherwise it is zero. Returns the top layer's outputs `[M, T, B, H]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward<B: Backend>(
        &self,
        be: &B,
        ps: &Params<B>,
        x: &B::Tensor,
        t: usize,
        b: usize,
        w: &RnnWork<B>,
        keep: bool,
        state: Option<&RnnState<B>>,
    ) -> B::Tensor {
        assert!(t >= 1 && t <= w.t_max && b <= w.b_max, "rnn: {t} steps x {b} sequences exceed the workspace");
        let (m, h, gh) = (self.modules, self.hidden, self.cell.gates() * self.hidden);
        let shape = self.shape(t, b);
        let lstm = self.cell == Cell::Lstm;
        let mut input = x.clone();
        for (l, lw) in w.layers.iter().enumerate() {
            let xp = lw.xp.sub(0, &[m, t * b, gh]);
            let inp = input.reshape(&[
                input.len() / (t * b * if l == 0 { self.input } else { h }),
                t * b,
                if l == 0 { self.input } else { h },
            ]);
            let (b_ih, b_hh) = (ps.value(&self.name("bias_ih", l)), ps.value(&self.name("bias_hh", l)));
            // the projection's bias: none when the steps add b_ih + b_hh
            let (bias, proj_bias) = if self.summed_bias() {
                let sum = lw.bias.sub(0, &[m, gh]);
                be.binary(Binary::Add, &b_ih, &b_hh, &sum);
                (sum, None)
            } else {
                (b_hh, Some(&b_ih))
            };
            let hs = lw.hs.sub(0, &[m, t + 1, b, h]);
            let cs = lw.cs.sub(0, &[m, t + 1, b, h]);
            // initial states of every module at once: hs[md][0] (module stride (T+1)·B·H)
            let (bh, seq) = (b * h, (t + 1) * b * h);
            match state {
                Some(st) => {
                    be.copy_blocks(Some(&st.h[l]), &hs, &Blocks::rows(m, bh, bh, seq));
                    if lstm {
                        be.copy_blocks(Some(&st.c[l]), &cs, &Blocks::rows(m, bh, bh, seq));
                    }
                }
                None => {
                    be.copy_blocks(None, &hs, &Blocks::rows(m, bh, 0, seq));
                    if lstm {
                        be.copy_blocks(None, &cs, &Blocks::rows(m, bh, 0, seq));
                    }
                }
            }
            let cache = lw.cache.sub(0, &[(m * t * b * self.cell.cache_width() * h).max(1)]);
            let f = RnnForward {
                xp: &xp,
                w_hh: &ps.value(&self.name("weight_hh", l)),
                b_hh: &bias,
                hs: &hs,
                cs: lstm.then_some(&cs),
                cache: (keep && self.cell != Cell::Vrnn).then_some(&cache),
            };
            be.rnn_layer_forward(&shape, &inp, &ps.value(&self.name("weight_ih", l)), proj_bias, &f);
            // contiguous outputs [M, T, B, H] for the next layer and the heads
            let out = self.outputs(be, lw, t, b);
            if !self.states_in_place(be) {
                let after_first = hs.sub(bh, &[m * seq - bh]);
                be.copy_blocks(Some(&after_first), &out, &Blocks::rows(m, t * bh, seq, t * bh));
            }
            if let Some(st) = state {
                let last = hs.sub(t * bh, &[m * seq - t * bh]);
                be.copy_blocks(Some(&last), &st.h[l], &Blocks::rows(m, bh, seq, bh));
                if lstm {
                    be.copy_blocks(Some(&cs.sub(t * bh, &[m * seq - t * bh])), &st.c[l], &Blocks::rows(m, bh, seq, bh));
                }
            }
            input = out;
        }
        input
    }

    /// BPTT after a `forward(keep = true)` on the same `x`, `t`, `b`: `d_top` is the gradient of
    /// the outputs `[M, T, B, H]`, `mask` `[T, B]` zeroes padded steps. Accumulates every
    /// parameter gradient into `ps.grads` and writes `dx` (`[M, T, B, in]`) if asked.
    #[allow(clippy::too_many_arguments)]
    pub fn backward<B: Backend>(
        &self,
        be: &B,
        ps: &Params<B>,
        x: &B::Tensor,
        t: usize,
        b: usize,
        w: &RnnWork<B>,
        mask: Option<&B::Tensor>,
        d_top: &B::Tensor,
        dx: Option<&B::Tensor>,
    ) {
        let (m, h, gh) = (self.modules, self.hidden, self.cell.gates() * self.hidden);
        let shape = self.shape(t, b);
        let lstm = self.cell == Cell::Lstm;
        let gru = self.cell == Cell::Gru;
        for l in (0..self.layers).rev() {
            let lw = &w.layers[l];
            let hs = lw.hs.sub(0, &[m, t + 1, b, h]);
            let cs = lw.cs.sub(0, &[m, t + 1, b, h]);
            let dxp = lw.dxp.sub(0, &[m, t * b, gh]);
            let da = lw.da.sub(0, &[m, t * b, gh]);
            let carry = lw.carry.sub(0, &[m, b, h]);
            let cache = lw.cache.sub(0, &[(m * t * b * self.cell.cache_width() * h).max(1)]);
            let dout = if l + 1 == self.layers { d_top.clone() } else { lw.dout.sub(0, &[m, t, b, h]) };
            let w_hh = ps.value(&self.name("weight_hh", l));
            be.fill(&carry, 0.0);
            let g = RnnBackward {
                dh_out: &dout,
                mask,
                w_hh: &w_hh,
                hs: &hs,
                cs: lstm.then_some(&cs),
                cache: if self.cell == Cell::Vrnn { &hs } else { &cache },
                dxp: &dxp,
                da: gru.then_some(&da),
                carry: &carry,
            };
            let (db_ih, db_hh) = (ps.grad(&self.name("bias_ih", l)), ps.grad(&self.name("bias_hh", l)));
            be.rnn_backward(&shape, &g, Some((&db_ih, &db_hh)));
            let rec = if gru { &da } else { &dxp };
            let (in_dim, input) = if l == 0 {
                (self.input, x.reshape(&[x.len() / (t * b * self.input), t * b, self.input]))
            } else {
                (h, self.outputs(be, &w.layers[l - 1], t, b).reshape(&[m, t * b, h]))
            };
            // input weights: dW_ih += dxpᵀ·x (all steps at once; the biases' came with BPTT)
            be.gemm(&dxp, &input, None, &ps.grad(&self.name("weight_ih", l)), Gemm::tn().accumulate());
            // recurrent weights: dW_hh += daᵀ·h_prev (h_prev = hs[0..T] of every module, gathered
            // contiguous: one product for all modules)
            let gw = ps.grad(&self.name("weight_hh", l));
            let hp = if self.states_in_place(be) {
                hs.sub(0, &[m, t * b, h])
            } else {
                let hp = lw.hprev.sub(0, &[m, t * b, h]);
                be.copy_blocks(Some(&hs), &hp, &Blocks::rows(m, t * b * h, (t + 1) * b * h, t * b * h));
                hp
            };
            be.gemm(&rec.reshape(&[m, t * b, gh]), &hp, None, &gw, Gemm::tn().accumulate());
            // gradient of the input: the layer below's output, or the caller's dx
            let w_ih = ps.value(&self.name("weight_ih", l));
            if l > 0 {
                be.gemm(&dxp, &w_ih, None, &w.layers[l - 1].dout.sub(0, &[m, t * b, h]), Gemm::nn());
            } else if let Some(dx) = dx {
                be.gemm(&dxp, &w_ih, None, &dx.reshape(&[m, t * b, in_dim]), Gemm::nn());
            }
        }
    }
}
