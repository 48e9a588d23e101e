//! MLP heads: Linear layers with ReLU between them and an optional output activation, laid out
//! like `nn.Sequential(Linear, ReLU, Linear, ReLU, Linear)` (names `0.weight`, `2.weight`, ...).

use super::{HostRng, Linear, Params, ParamsBuilder};
use crate::backend::{Act, Backend, Binary, TensorView};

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
        MlpWork { rows, acts: alloc(), dacts: alloc(), dpres: alloc() }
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
}
