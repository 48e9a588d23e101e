//! `nn.Linear` with a module dimension: `y[m] = act(x[m]·W[m]ᵀ + b[m])`.

use super::{HostRng, Params, ParamsBuilder};
use crate::backend::{Act, Backend, Gemm};

#[derive(Clone, Debug)]
pub struct Linear {
    /// Parameter names: `{prefix}weight` `[M, out, in]`, `{prefix}bias` `[M, out]`.
    pub weight: String,
    pub bias: String,
    pub modules: usize,
    pub inputs: usize,
    pub outputs: usize,
}

impl Linear {
    /// PyTorch's default init: Kaiming-uniform with a = √5 for the weight, which is
    /// U(±1/√in), and U(±1/√in) for the bias.
    pub fn declare(
        pb: &mut ParamsBuilder,
        prefix: &str,
        modules: usize,
        inputs: usize,
        outputs: usize,
        rng: &mut HostRng,
    ) -> Linear {
        let bound = 1.0 / (inputs as f64).sqrt();
        let weight = format!("{prefix}weight");
        let bias = format!("{prefix}bias");
        pb.add(&weight, &[modules, outputs, inputs], || rng.symmetric(bound));
        pb.add(&bias, &[modules, outputs], || rng.symmetric(bound));
        Linear { weight, bias, modules, inputs, outputs }
    }

    /// `x` is `[Mx, N, in]` (Mx = 1: shared by the modules), `y` is `[M, N, out]`.
    pub fn forward<B: Backend>(&self, be: &B, ps: &Params<B>, x: &B::Tensor, y: &B::Tensor, act: Act) {
        be.gemm(x, &ps.value(&self.weight), Some(&ps.value(&self.bias)), y, Gemm::nt().act(act));
    }

    /// Given `dy` (the gradient of the pre-activation, `[M, N, out]`), accumulate `dW += dyᵀ·x`
    /// and `db += Σ_rows dy` into `ps.grads`, and write `dx = dy·W` (`[M, N, in]`) if asked.
    pub fn backward<B: Backend>(&self, be: &B, ps: &Params<B>, x: &B::Tensor, dy: &B::Tensor, dx: Option<&B::Tensor>) {
        be.gemm(dy, x, None, &ps.grad(&self.weight), Gemm::tn().accumulate());
        be.sum_rows(dy, None, &ps.grad(&self.bias), false, true);
        if let Some(dx) = dx {
            be.gemm(dy, &ps.value(&self.weight), None, dx, Gemm::nn());
        }
    }
}
