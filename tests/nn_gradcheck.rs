//! Finite-difference gradient checks in f64 on the CPU backend: every analytic backward pass
//! (Linear, MLP, each cell type with 2 layers and ragged lengths, summarizer + head) against
//! central differences of a scalar loss L = Σ mask · G ⊙ output.

mod common;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Act, Backend, Cell, TensorView};
use rocp_gpu::nn::{HostRng, Linear, Mlp, Params, ParamsBuilder, Rnn};

type Be = CpuBackend<f64>;

/// Compare `analytic` (by parameter name, and the input) with central differences of `loss`.
fn fd_check(
    be: &Be,
    ps: &Params<Be>,
    loss: &dyn Fn() -> f64,
    analytic_x: Option<(&<Be as Backend>::Tensor, Vec<f64>)>,
    what: &str,
) {
    let grads = ps.grads_to_host(be);
    let eps = 1e-6;
    let all = be.read(&ps.values);
    let mut worst = 0.0f64;
    for e in &ps.entries {
        let g = &grads[&e.name];
        let mut fd = vec![0.0; e.len()];
        for i in 0..e.len() {
            let mut v = all.clone();
            v[e.offset + i] += eps;
            be.write(&ps.values, &v);
            let lp = loss();
            v[e.offset + i] -= 2.0 * eps;
            be.write(&ps.values, &v);
            let lm = loss();
            fd[i] = (lp - lm) / (2.0 * eps);
        }
        be.write(&ps.values, &all);
        let err = rel_err(g, &fd);
        worst = worst.max(err);
        assert!(agrees(g, &fd), "{what}: {} analytic vs finite differences: relative error {err:.2e}", e.name);
    }
    if let Some((x, gx)) = analytic_x {
        let xv = be.read(x);
        let mut fd = vec![0.0; xv.len()];
        for i in 0..xv.len() {
            let mut v = xv.clone();
            v[i] += eps;
            be.write(x, &v);
            let lp = loss();
            v[i] -= 2.0 * eps;
            be.write(x, &v);
            fd[i] = (lp - loss()) / (2.0 * eps);
        }
        be.write(x, &xv);
        let err = rel_err(&gx, &fd);
        assert!(agrees(&gx, &fd), "{what}: input gradient relative error {err:.2e}");
    }
    eprintln!("{what}: worst parameter relative error {worst:.2e}");
}

/// ‖g − fd‖ ≤ 1e-6·‖fd‖ + 1e-8·√n: relative, with a floor for the central difference's own
/// absolute error (about 1e-10 per element at eps = 1e-6), which dominates for tensors whose
/// gradient is small (a layer-0 recurrent weight behind a head can have ‖g‖ ≈ 5e-4).
fn agrees(g: &[f64], fd: &[f64]) -> bool {
    let diff = g.iter().zip(fd).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
    let norm = fd.iter().map(|v| v * v).sum::<f64>().sqrt();
    diff <= 1e-6 * norm + 1e-8 * (g.len() as f64).sqrt()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[test]
fn linear_gradients() {
    let be = Be::new();
    let mut rng = Rng::fresh("fd linear");
    for (modules, act) in [(1, Act::Identity), (3, Act::Tanh)] {
        let mut pb = ParamsBuilder::new();
        let lin = Linear::declare(&mut pb, "", modules, 5, 4, &mut HostRng::new(rng.next_u64()));
        let ps = pb.build(&be);
        let x = up(&be, &rng.vec(modules * 6 * 5), &[modules, 6, 5]);
        let g = rng.vec(modules * 6 * 4);
        let y = be.zeros(&[modules, 6, 4]);
        let loss = || {
            lin.forward(&be, &ps, &x, &y, act);
            dot(&be.read(&y), &g)
        };
        loss();
        // dL/dpre = G ⊙ act'(y)
        let yv = be.read(&y);
        let dpre: Vec<f64> =
            g.iter().zip(&yv).map(|(&g, &y)| if act == Act::Tanh { g * (1.0 - y * y) } else { g }).collect();
        let dpre = up(&be, &dpre, &[modules, 6, 4]);
        let dx = be.zeros(&[modules, 6, 5]);
        ps.zero_grads(&be);
        lin.backward(&be, &ps, &x, &dpre, Some(&dx));
        fd_check(&be, &ps, &loss, Some((&x, be.read(&dx))), &format!("linear M={modules} {act:?}"));
    }
}

#[test]
fn mlp_gradients() {
    let be = Be::new();
    let mut rng = Rng::fresh("fd mlp");
    for (modules, out_act) in [(1, Act::Identity), (2, Act::Tanh)] {
        let mut pb = ParamsBuilder::new();
        let mlp = Mlp::declare(&mut pb, "", modules, &[4, 8, 8, 3], out_act, &mut HostRng::new(rng.next_u64()));
        let ps = pb.build(&be);
        // shared input across modules, as critics share the observation
        let x = up(&be, &rng.vec(5 * 4), &[1, 5, 4]);
        let g = rng.vec(modules * 5 * 3);
        let w = mlp.work(&be, 5);
        let loss = || dot(&be.read(&mlp.forward(&be, &ps, &x, 5, &w)), &g);
        loss();
        ps.zero_grads(&be);
        let gt = up(&be, &g, &[modules, 5, 3]);
        let dx = be.zeros(&[modules, 5, 4]);
        mlp.backward(&be, &ps, &x, 5, &w, &gt, Some(&dx));
        // the shared input's gradient is the sum over modules
        let dxv = be.read(&dx);
        let summed: Vec<f64> = (0..20).map(|i| (0..modules).map(|m| dxv[m * 20 + i]).sum()).collect();
        fd_check(&be, &ps, &loss, Some((&x, summed)), &format!("mlp M={modules} {out_act:?}"));
    }
}

/// `Mlp::input_grad` gives `Mlp::backward`'s input gradient in the asked columns, and leaves the
/// parameter gradients alone.
#[test]
fn mlp_input_grad_equals_backward_columns() {
    let be = Be::new();
    let mut rng = Rng::fresh("mlp input grad");
    for (modules, out_act) in [(1, Act::Tanh), (2, Act::Identity)] {
        let mut pb = ParamsBuilder::new();
        let mlp = Mlp::declare(&mut pb, "", modules, &[6, 8, 8, 1], out_act, &mut HostRng::new(rng.next_u64()));
        let ps = pb.build(&be);
        let x = up(&be, &rng.vec(modules * 5 * 6), &[modules, 5, 6]);
        let w = mlp.work(&be, 5);
        mlp.forward(&be, &ps, &x, 5, &w);
        let gt = up(&be, &rng.vec(modules * 5), &[modules, 5, 1]);
        let dx = be.zeros(&[modules, 5, 6]);
        ps.zero_grads(&be);
        mlp.backward(&be, &ps, &x, 5, &w, &gt, Some(&dx));
        let full = be.read(&dx);
        let before = be.read(&ps.grads);
        let cols = be.zeros(&[modules, 5, 2]);
        mlp.input_grad(&be, &ps, 5, &w, &gt, 4..6, &cols);
        let want: Vec<f64> = (0..modules * 5).flat_map(|r| full[r * 6 + 4..r * 6 + 6].to_vec()).collect();
        let got = be.read(&cols);
        let err = rel_err(&got, &want);
        assert!(err < 1e-14, "M={modules}: input_grad vs backward's dx columns: relative error {err:.2e}");
        assert_eq!(be.read(&ps.grads), before, "input_grad changed the parameter gradients");
    }
}

fn rnn_fd(cell: Cell, modules: usize, rng: &mut Rng) {
    let be = Be::new();
    let (t, b, inp, h) = (5, 3, 3, 4);
    let lengths = [5usize, 2, 1];
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, inp, h, modules, &mut HostRng::new(rng.next_u64()));
    let ps = pb.build(&be);
    let x = up(&be, &rng.vec(modules * t * b * inp), &[modules, t, b, inp]);
    let mask: Vec<f64> = (0..t * b).map(|i| if i / b < lengths[i % b] { 1.0 } else { 0.0 }).collect();
    let g = rng.vec(modules * t * b * h);
    let gm: Vec<f64> = g.iter().enumerate().map(|(i, &v)| v * mask[(i / h) % (t * b)]).collect();
    let w = rnn.work(&be, t, b);
    let loss = || dot(&be.read(&rnn.forward(&be, &ps, &x, t, b, &w, true, None)), &gm);
    loss();
    ps.zero_grads(&be);
    let mk = up(&be, &mask, &[t, b]);
    let gt = up(&be, &g, &[modules, t, b, h]); // unmasked: the backward applies the mask itself
    let dx = be.zeros(&[modules, t, b, inp]);
    rnn.backward(&be, &ps, &x, t, b, &w, Some(&mk), &gt, Some(&dx));
    let dxv = be.read(&dx);
    // padding is masked out of every gradient: nothing reaches padded inputs
    for (i, &v) in dxv.iter().enumerate() {
        if mask[(i / inp) % (t * b)] == 0.0 {
            assert_eq!(v, 0.0, "{cell:?}: gradient reached a padded input");
        }
    }
    fd_check(&be, &ps, &loss, Some((&x, dxv)), &format!("{cell:?} L=2 M={modules} ragged"));
}

#[test]
fn recurrent_cell_gradients() {
    let mut rng = Rng::fresh("fd rnn");
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        rnn_fd(cell, 1, &mut rng);
        rnn_fd(cell, 2, &mut rng);
    }
}

#[test]
fn summarizer_plus_head_gradients() {
    let be = Be::new();
    let mut rng = Rng::fresh("fd composed");
    let (t, b, inp, h) = (4, 2, 3, 5);
    let mut pb = ParamsBuilder::new();
    let mut hr = HostRng::new(rng.next_u64());
    let rnn = Rnn::declare(&mut pb, "rnn.", Cell::Lstm, 2, inp, h, 1, &mut hr);
    let head = Mlp::declare(&mut pb, "head.", 1, &[h, 6, 2], Act::Identity, &mut hr);
    let ps = pb.build(&be);
    let x = up(&be, &rng.vec(t * b * inp), &[1, t, b, inp]);
    let mask: Vec<f64> = (0..t * b).map(|i| if i % b == 1 && i / b >= 2 { 0.0 } else { 1.0 }).collect();
    let g: Vec<f64> = rng.vec(t * b * 2).iter().enumerate().map(|(i, &v)| v * mask[i / 2]).collect();
    let rw = rnn.work(&be, t, b);
    let hw = head.work(&be, t * b);
    let loss = || {
        let z = rnn.forward(&be, &ps, &x, t, b, &rw, true, None).reshape(&[1, t * b, h]);
        dot(&be.read(&head.forward(&be, &ps, &z, t * b, &hw)), &g)
    };
    loss();
    ps.zero_grads(&be);
    let z = rw_out(&rnn, &be, &ps, &x, t, b, &rw);
    let _ = head.forward(&be, &ps, &z, t * b, &hw);
    let dz = be.zeros(&[1, t * b, h]);
    head.backward(&be, &ps, &z, t * b, &hw, &up(&be, &g, &[1, t * b, 2]), Some(&dz));
    let mk = up(&be, &mask, &[t, b]);
    let dx = be.zeros(&[1, t, b, inp]);
    rnn.backward(&be, &ps, &x, t, b, &rw, Some(&mk), &dz.reshape(&[1, t, b, h]), Some(&dx));
    fd_check(&be, &ps, &loss, Some((&x, be.read(&dx))), "LSTM summarizer + MLP head");
}

fn rw_out(
    rnn: &Rnn,
    be: &Be,
    ps: &Params<Be>,
    x: &<Be as Backend>::Tensor,
    t: usize,
    b: usize,
    rw: &rocp_gpu::nn::RnnWork<Be>,
) -> <Be as Backend>::Tensor {
    rnn.forward(be, ps, x, t, b, rw, true, None).reshape(&[1, t * b, rnn.hidden])
}
