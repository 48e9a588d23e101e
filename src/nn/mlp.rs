//! MLP heads: Linear layers with ReLU between them and an optional output activation, laid out
//! like `nn.Sequential(Linear, ReLU, Linear, ReLU, Linear)` (names `0.weight`, `2.weight`, ...).

use std::ops::Range;

use super::{HostRng, Linear, Params, ParamsBuilder};
use crate::backend::{Act, Backend, Binary, Gemm, TensorView};

#[derive(Clone, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub out_act: Act,
}

/// Activations and gradient scratch for batches of up to `rows` rows.
pub struct MlpWork<B: Backend> {
    rows: usize,
    /// Post-activation output of every layer (the last one is the network's output).
    acts: Vec<B::Tensor>,
    /// Gradient of each hidden layer's output (written by the layer above as its `dx`).
    dacts: Vec<B::Tensor>,
    /// Gradient of each layer's pre-activation.
    dpres: Vec<B::Tensor>,
    /// Columns of the first layer's weight (`[M·out, cols]`, see [`Mlp::input_grad`]).
    wcols: B::Tensor,
}

impl Mlp {
    /// `sizes = [in, hidden..., out]`; parameter names `{prefix}{2i}.weight` as in nn.Sequential.
    pub fn declare(
        pb: &mut ParamsBuilder,
        prefix: &str,
        modules: usize,
        sizes: &[usize],
        out_act: Act,
        rng: &mut HostRng,
    ) -> Mlp {
        assert!(sizes.len() >= 2, "an MLP needs input and output sizes");
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::declare(pb, &format!("{prefix}{}.", 2 * i), modules, w[0], w[1], rng))
            .collect();
        Mlp { layers, out_act }
    }

    pub fn modules(&self) -> usize {
        self.layers[0].modules
    }
    pub fn outputs(&self) -> usize {
        self.layers.last().unwrap().outputs
    }

    pub fn work<B: Backend>(&self, be: &B, rows: usize) -> MlpWork<B> {
        let m = self.modules();
        let alloc = || self.layers.iter().map(|l| be.zeros(&[m * rows * l.outputs])).collect::<Vec<_>>();
        let first = &self.layers[0];
        MlpWork {
            rows,
            acts: alloc(),
            dacts: alloc(),
            dpres: alloc(),
            wcols: be.zeros(&[m * first.outputs * first.inputs]),
        }
    }

    fn act_of(&self, i: usize) -> Act {
        if i + 1 == self.layers.len() {
            self.out_act
        } else {
            Act::Relu
        }
    }

    fn view<B: Backend>(&self, t: &B::Tensor, n: usize, width: usize) -> B::Tensor {
        t.sub(0, &[self.modules(), n, width])
    }

    /// Forward over `x` `[Mx, n, in]`; returns the output `[M, n, out]` (a view into `w`).
    pub fn forward<B: Backend>(&self, be: &B, ps: &Params<B>, x: &B::Tensor, n: usize, w: &MlpWork<B>) -> B::Tensor {
        assert!(n <= w.rows, "MLP batch of {n} rows exceeds its workspace of {}", w.rows);
        let mut input = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            let y = self.view::<B>(&w.acts[i], n, l.outputs);
            l.forward(be, ps, &input, &y, self.act_of(i));
            input = y;
        }
        input
    }

    /// Backward from `dout` (gradient of the output, `[M, n, out]`) after a [`Mlp::forward`] on
    /// the same `x`: accumulates parameter gradients, writes `dx` (`[M, n, in]`) if asked.
    #[allow(clippy::too_many_arguments)]
    pub fn backward<B: Backend>(
        &self,
        be: &B,
        ps: &Params<B>,
        x: &B::Tensor,
        n: usize,
        w: &MlpWork<B>,
        dout: &B::Tensor,
        dx: Option<&B::Tensor>,
    ) {
        let last = self.layers.len() - 1;
        for i in (0..=last).rev() {
            let l = &self.layers[i];
            let y = self.view::<B>(&w.acts[i], n, l.outputs);
            let dact = if i == last { dout.clone() } else { self.view::<B>(&w.dacts[i], n, l.outputs) };
            let dpre = self.view::<B>(&w.dpres[i], n, l.outputs);
            match self.act_of(i) {
                Act::Identity => be.copy(&dact, &dpre),
                Act::Relu => be.binary(Binary::ReluGrad, &dact, &y, &dpre),
                Act::Tanh => be.binary(Binary::TanhGrad, &dact, &y, &dpre),
            }
            let (input, dx_i) = if i == 0 {
                (x.clone(), dx.cloned())
            } else {
                let below = &self.layers[i - 1];
                (
                    self.view::<B>(&w.acts[i - 1], n, below.outputs),
                    Some(self.view::<B>(&w.dacts[i - 1], n, below.outputs)),
                )
            };
            l.backward(be, ps, &input, &dpre, dx_i.as_ref());
        }
    }

    /// The input gradient alone, in columns `cols` of the input: `dx = (∂out/∂x[:, cols])ᵀ·dout`
    /// (`[M, n, cols.len()]`), the same values as [`Mlp::backward`]'s `dx` in those columns. No
    /// parameter gradient is computed (the actor's step needs only ∂Q/∂a of the critics).
    #[allow(clippy::too_many_arguments)]
    pub fn input_grad<B: Backend>(
        &self,
        be: &B,
        ps: &Params<B>,
        n: usize,
        w: &MlpWork<B>,
        dout: &B::Tensor,
        cols: Range<usize>,
        dx: &B::Tensor,
    ) {
        let (m, last) = (self.modules(), self.layers.len() - 1);
        let mut dact = dout.clone();
        for i in (0..=last).rev() {
            let l = &self.layers[i];
            let y = self.view::<B>(&w.acts[i], n, l.outputs);
            let dpre = self.view::<B>(&w.dpres[i], n, l.outputs);
            let dpre = match self.act_of(i) {
                Act::Identity => dact.clone(),
                Act::Relu => {
                    be.binary(Binary::ReluGrad, &dact, &y, &dpre);
                    dpre
                }
                Act::Tanh => {
                    be.binary(Binary::TanhGrad, &dact, &y, &dpre);
                    dpre
                }
            };
            if i > 0 {
                dact = self.view::<B>(&w.dacts[i - 1], n, self.layers[i - 1].outputs);
                be.gemm(&dpre, &ps.value(&l.weight), None, &dact, Gemm::nn());
            } else {
                // dx[:, cols] = dpre·W[:, cols]: the weight's columns first, as a [M, out, c] matrix
                let wc = w.wcols.sub(0, &[m, l.outputs, cols.len()]);
                let wv = ps.value(&l.weight).reshape(&[m * l.outputs, l.inputs]);
                be.copy_cols(&wv, cols.start, &wc.reshape(&[m * l.outputs, cols.len()]), 0, cols.len());
                be.gemm(&dpre, &wc, None, dx, Gemm::nn());
            }
        }
    }
}
