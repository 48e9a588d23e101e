//! `cpu::count::multiply_adds` (what `bench update`'s GFLOP/s divide): the CPU backend's
//! products counted exactly, against the shapes' own arithmetic. One test in its own binary:
//! the count is process-wide, so no other test may run products meanwhile.

mod common;

use common::*;
use rocp_gpu::backend::cpu::count::multiply_adds;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Backend, Cell, Gemm};
use rocp_gpu::nn::{HostRng, ParamsBuilder, Rnn};

#[test]
fn products_are_counted_exactly() {
    let be = CpuBackend::<f32>::new();
    let mut rng = Rng::fresh("multiply_adds");
    // a batched product: modules x m x k x n, and nothing counted outside `multiply_adds`
    let (md, m, k, n) = (2 + rng.below(3), 1 + rng.below(40), 1 + rng.below(70), 1 + rng.below(30));
    let a = up(&be, &rng.vec(md * m * k), &[md, m, k]);
    let b = up(&be, &rng.vec(md * k * n), &[md, k, n]);
    let c = be.zeros(&[md, m, n]);
    be.gemm(&a, &b, None, &c, Gemm::nn());
    let ((), got) = multiply_adds(|| be.gemm(&a, &b, None, &c, Gemm::nn()));
    assert_eq!(got, (md * m * k * n) as u64, "gemm {md}x{m}x{k}x{n}");
    assert_eq!(multiply_adds(|| ()).1, 0, "a product outside multiply_adds was counted");

    // two-layer recurrent nets, a narrow first input (folded into the gates) and a wide one
    // (projected by a product), every cell: per layer of input width `inp`, the forward makes
    // T·B·(inp + H)·G·H; BPTT the carried gradient's (T − 1)·B·G·H·H, dW_ih T·B·G·H·inp, dW_hh
    // T·B·G·H·H, and the gradient of the layer's input T·B·G·H·inp (below the top layer's, or
    // into dx when asked)
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        for inp in [3, 40] {
            let (mods, t, bt, h) = (1 + rng.below(3), 2 + rng.below(9), 1 + rng.below(10), 8 + rng.below(60));
            let gh = cell.gates() * h;
            let mut pb = ParamsBuilder::new();
            let rnn = Rnn::declare(&mut pb, "", cell, 2, inp, h, mods, &mut HostRng::new(rng.next_u64()));
            let ps = pb.build(&be);
            let x = up(&be, &rng.vec(mods * t * bt * inp), &[mods, t, bt, inp]);
            let w = rnn.work(&be, t, bt);
            let (_, fwd) = multiply_adds(|| rnn.forward(&be, &ps, &x, t, bt, &w, true, None));
            let per_layer = |width: usize| mods * t * bt * (width + h) * gh;
            let want = per_layer(inp) + per_layer(h);
            assert_eq!(fwd, want as u64, "{cell:?} forward, M={mods} T={t} B={bt} in={inp} H={h}");

            let dtop = up(&be, &rng.vec(mods * t * bt * h), &[mods, t, bt, h]);
            let dx = be.zeros(&[mods, t, bt, inp]);
            for with_dx in [false, true] {
                ps.zero_grads(&be);
                let ((), bwd) =
                    multiply_adds(|| rnn.backward(&be, &ps, &x, t, bt, &w, None, &dtop, with_dx.then_some(&dx)));
                let layer = |width: usize, input_grad: bool| {
                    mods * bt * gh * ((t - 1) * h + t * width + t * h + if input_grad { t * width } else { 0 })
                };
                let want = layer(h, true) + layer(inp, with_dx);
                assert_eq!(bwd, want as u64, "{cell:?} BPTT (dx: {with_dx}), M={mods} T={t} B={bt} in={inp} H={h}");
            }
        }
    }
}
