//! The networks against PyTorch itself: tests/fixtures/*.safetensors hold weights, inputs,
//! outputs and gradients computed by torch.nn in f64 (see tests/fixtures/README.md). Every
//! backend must reproduce them: the f64 CPU backend to 1e-10, f32 backends to 1e-5.

mod common;

use std::collections::BTreeMap;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Act, Backend, Cell, TensorView};
use rocp_gpu::nn::{HostRng, Mlp, Params, ParamsBuilder, Rnn};

type Tensors = BTreeMap<String, (Vec<usize>, Vec<f64>)>;

fn load(name: &str) -> Tensors {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, t)| (n.clone(), (t.shape().to_vec(), rocp_gpu::nn::params::tensor_f64(&t).unwrap())))
        .collect()
}

/// [B, T, F] batch-first (PyTorch) <-> [T, B, F] time-major (ours).
fn bt_to_tb(x: &[f64], b: usize, t: usize, f: usize) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for bi in 0..b {
        for ti in 0..t {
            y[(ti * b + bi) * f..][..f].copy_from_slice(&x[(bi * t + ti) * f..][..f]);
        }
    }
    y
}
fn tb_to_bt(y: &[f64], b: usize, t: usize, f: usize) -> Vec<f64> {
    let mut x = vec![0.0; y.len()];
    for bi in 0..b {
        for ti in 0..t {
            x[(bi * t + ti) * f..][..f].copy_from_slice(&y[(ti * b + bi) * f..][..f]);
        }
    }
    x
}

fn load_into<B: Backend>(be: &B, ps: &Params<B>, fx: &Tensors, prefix: &str) {
    for e in &ps.entries {
        let (_, data) = &fx[&format!("{prefix}{}", e.name)];
        ps.set_module(be, &e.name, 0, data).unwrap();
    }
}

fn check_grads<B: Backend>(be: &B, ps: &Params<B>, fx: &Tensors, prefix: &str, tol: f64, what: &str) {
    let grads = ps.grads_to_host(be);
    for (name, g) in &grads {
        let (_, want) = &fx[&format!("grad.{prefix}{name}")];
        assert_close(&format!("{what}: grad {name}"), g, want, tol);
    }
}

fn rnn_case<B: Backend>(be: &B, file: &str, cell: Cell, tol: f64) {
    let fx = load(file);
    let (b, t, inp, h) = (3, 6, 5, 7);
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, inp, h, 1, &mut HostRng::new(1));
    let ps = pb.build(be);
    load_into(be, &ps, &fx, "");
    let x = up(be, &bt_to_tb(&fx["x"].1, b, t, inp), &[1, t, b, inp]);
    let mask_bt = &fx["mask"].1;
    let mask_tb: Vec<f64> = (0..t * b).map(|i| mask_bt[(i % b) * t + i / b]).collect();
    let mask = up(be, &mask_tb, &[t, b]);
    let work = rnn.work(be, t + 2, b + 1); // a workspace larger than the batch, as in training
    let out = rnn.forward(be, &ps, &x, t, b, &work, true, None);
    let out_v = tb_to_bt(&down(be, &out), b, t, h);
    assert_close(&format!("{file} [{}]: out", be.describe()), &out_v, &fx["out"].1, tol);
    let g = up(be, &bt_to_tb(&fx["grad_out"].1, b, t, h), &[1, t, b, h]);
    let dx = poisoned(be, &[1, t, b, inp]);
    ps.zero_grads(be);
    rnn.backward(be, &ps, &x, t, b, &work, Some(&mask), &g, Some(&dx));
    check_grads(be, &ps, &fx, "", tol, &format!("{file} [{}]", be.describe()));
    assert_close(&format!("{file}: grad x"), &tb_to_bt(&down(be, &dx), b, t, inp), &fx["grad.x"].1, tol);
    // the loss itself
    let o = down(be, &out);
    let gv = bt_to_tb(&fx["grad_out"].1, b, t, h);
    let loss: f64 = o.iter().zip(&gv).enumerate().map(|(i, (a, g))| mask_tb[i / h] * a * g).sum();
    assert_close(&format!("{file}: loss"), &[loss], &fx["loss"].1, tol);
}

#[test]
fn lstm_gru_rnn_match_pytorch() {
    let gpus = gpu_variants();
    for (file, cell) in
        [("lstm.safetensors", Cell::Lstm), ("gru.safetensors", Cell::Gru), ("rnn.safetensors", Cell::Vrnn)]
    {
        rnn_case(&CpuBackend::<f64>::new(), file, cell, 1e-10);
        rnn_case(&CpuBackend::<f32>::new(), file, cell, 1e-5);
        for g in &gpus[..1] {
            rnn_case(g, file, cell, 1e-5);
        }
    }
}

fn mlp_case<B: Backend>(be: &B, tol: f64) {
    let fx = load("mlp.safetensors");
    let mut pb = ParamsBuilder::new();
    let mlp = Mlp::declare(&mut pb, "", 1, &[7, 6, 6, 3], Act::Identity, &mut HostRng::new(2));
    let ps = pb.build(be);
    load_into(be, &ps, &fx, "");
    let x = up(be, &fx["x"].1, &[1, 4, 7]);
    let work = mlp.work(be, 9);
    let out = mlp.forward(be, &ps, &x, 4, &work);
    assert_close(&format!("mlp [{}]: out", be.describe()), &down(be, &out), &fx["out"].1, tol);
    let g = up(be, &fx["grad_out"].1, &[1, 4, 3]);
    let dx = poisoned(be, &[1, 4, 7]);
    ps.zero_grads(be);
    mlp.backward(be, &ps, &x, 4, &work, &g, Some(&dx));
    check_grads(be, &ps, &fx, "", tol, &format!("mlp [{}]", be.describe()));
    assert_close("mlp: grad x", &down(be, &dx), &fx["grad.x"].1, tol);
}

#[test]
fn mlp_head_matches_pytorch() {
    let gpus = gpu_variants();
    mlp_case(&CpuBackend::<f64>::new(), 1e-12);
    mlp_case(&CpuBackend::<f32>::new(), 1e-6);
    for g in &gpus {
        mlp_case(g, 1e-6);
    }
}

fn composed_case<B: Backend>(be: &B, tol: f64) {
    let fx = load("summarizer_head.safetensors");
    let (b, t, inp, h, o) = (3, 6, 5, 7, 3);
    let mut pb = ParamsBuilder::new();
    let mut rng = HostRng::new(3);
    let rnn = Rnn::declare(&mut pb, "rnn.", Cell::Lstm, 2, inp, h, 1, &mut rng);
    let head = Mlp::declare(&mut pb, "head.", 1, &[h, 6, 6, o], Act::Identity, &mut rng);
    let ps = pb.build(be);
    load_into(be, &ps, &fx, "");
    let x = up(be, &bt_to_tb(&fx["x"].1, b, t, inp), &[1, t, b, inp]);
    let mask_bt = &fx["mask"].1;
    let mask_tb: Vec<f64> = (0..t * b).map(|i| mask_bt[(i % b) * t + i / b]).collect();
    let mask = up(be, &mask_tb, &[t, b]);
    let rw = rnn.work(be, t, b);
    let hw = head.work(be, t * b);
    let z = rnn.forward(be, &ps, &x, t, b, &rw, true, None);
    let z2 = z.reshape(&[1, t * b, h]);
    let y = head.forward(be, &ps, &z2, t * b, &hw);
    assert_close(
        &format!("summarizer+head [{}]: out", be.describe()),
        &tb_to_bt(&down(be, &y), b, t, o),
        &fx["out"].1,
        tol,
    );
    // masked upstream gradient: the mask enters the loss, so dL/dy = mask · G
    let g: Vec<f64> =
        bt_to_tb(&fx["grad_out"].1, b, t, o).iter().enumerate().map(|(i, &v)| v * mask_tb[i / o]).collect();
    let g = up(be, &g, &[1, t * b, o]);
    let dz = be.zeros(&[1, t * b, h]);
    ps.zero_grads(be);
    head.backward(be, &ps, &z2, t * b, &hw, &g, Some(&dz));
    let dx = poisoned(be, &[1, t, b, inp]);
    rnn.backward(be, &ps, &x, t, b, &rw, Some(&mask), &dz.reshape(&[1, t, b, h]), Some(&dx));
    check_grads(be, &ps, &fx, "", tol, &format!("summarizer+head [{}]", be.describe()));
    assert_close("summarizer+head: grad x", &tb_to_bt(&down(be, &dx), b, t, inp), &fx["grad.x"].1, tol);
}

#[test]
fn summarizer_with_head_matches_pytorch() {
    let gpus = gpu_variants();
    composed_case(&CpuBackend::<f64>::new(), 1e-10);
    composed_case(&CpuBackend::<f32>::new(), 1e-5);
    composed_case(&gpus[0], 1e-5);
}
