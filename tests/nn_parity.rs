//! Networks on the wgpu backend (software adapter) against the CPU backend: forward, BPTT and
//! one Adam step from identical weights, on fresh random shapes (hidden sizes that are not
//! multiples of the workgroup, M = 1 and 5, T = 1 and long T); step-by-step inference equals
//! the unrolled forward; parameter sets survive a safetensors round trip.

mod common;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Backend, Cell, TensorView};
use rocp_gpu::nn::{HostRng, ParamsBuilder, Rnn};

#[derive(Clone, Copy, Debug)]
struct Case {
    cell: Cell,
    modules: usize,
    shared_input: bool,
    t: usize,
    b: usize,
    inp: usize,
    h: usize,
    seed: u64,
}

/// Outputs, every gradient, the input gradient and the parameters after one Adam step. The
/// Adam step uses `adam_grads` (the reference's gradients) when given: its first step moves each
/// parameter by ±lr whatever |g| is, so gradients near zero that round to the other sign in f32
/// would say nothing about the optimiser.
fn run<B: Backend>(be: &B, c: Case, adam_grads: Option<&[f64]>) -> Vec<Vec<f64>> {
    let mut rng = Rng::seeded(c.seed);
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", c.cell, 2, c.inp, c.h, c.modules, &mut HostRng::new(c.seed));
    let mut ps = pb.build(be);
    let mx = if c.shared_input { 1 } else { c.modules };
    let x = up(be, &rng.vec(mx * c.t * c.b * c.inp), &[mx, c.t, c.b, c.inp]);
    let lengths: Vec<usize> = (0..c.b).map(|i| if i == 0 { c.t } else { 1 + rng.below(c.t) }).collect();
    let mask: Vec<f64> = (0..c.t * c.b).map(|i| if i / c.b < lengths[i % c.b] { 1.0 } else { 0.0 }).collect();
    let mask = up(be, &mask, &[c.t, c.b]);
    let w = rnn.work(be, c.t, c.b);
    let out = rnn.forward(be, &ps, &x, c.t, c.b, &w, true, None);
    let o = down(be, &out);
    let g = up(be, &rng.vec(c.modules * c.t * c.b * c.h), &[c.modules, c.t, c.b, c.h]);
    let dx = poisoned(be, &[c.modules, c.t, c.b, c.inp]);
    ps.zero_grads(be);
    rnn.backward(be, &ps, &x, c.t, c.b, &w, Some(&mask), &g, Some(&dx));
    let grads = down(be, &ps.grads);
    if let Some(g) = adam_grads {
        be.write(
            &ps.grads,
            &g.iter().map(|&x| <B::Elem as rocp_gpu::backend::Scalar>::from_f64(x)).collect::<Vec<_>>(),
        );
    }
    ps.adam(be, 1e-2, None);
    vec![o, grads, down(be, &dx), down(be, &ps.values)]
}

#[test]
fn gpu_networks_match_cpu() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("nn parity");
    let mut cases = vec![];
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        cases.push(Case { cell, modules: 1, shared_input: true, t: 1, b: 1, inp: 3, h: 7, seed: rng.next_u64() });
        cases.push(Case {
            cell,
            modules: 5,
            shared_input: true,
            t: 3 + rng.below(5),
            b: 10,
            inp: 5,
            h: 65,
            seed: rng.next_u64(),
        });
        cases.push(Case { cell, modules: 2, shared_input: false, t: 60, b: 3, inp: 4, h: 17, seed: rng.next_u64() });
    }
    for c in cases {
        let want = run(&CpuBackend::<f64>::new(), c, None);
        let got32 = run(&CpuBackend::<f32>::new(), c, Some(&want[1]));
        let got = run(&gpu, c, Some(&want[1]));
        for (i, name) in ["output", "parameter gradients", "input gradient", "parameters after Adam"].iter().enumerate()
        {
            // f32 through up to 60 recurrent steps
            let tol = 2e-5;
            assert_close(&format!("{c:?} cpu f32: {name}"), &got32[i], &want[i], tol);
            assert_close(&format!("{c:?} gpu: {name}"), &got[i], &want[i], tol);
        }
    }
}

fn stepwise<B: Backend>(be: &B, cell: Cell, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let (t, b, inp, h, m) = (7, 2, 3, 9, 2);
    let mut rng = Rng::seeded(seed);
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, inp, h, m, &mut HostRng::new(seed));
    let ps = pb.build(be);
    let xs = rng.vec(t * b * inp);
    let x = up(be, &xs, &[1, t, b, inp]);
    let w = rnn.work(be, t, b);
    let unrolled = down(be, &rnn.forward(be, &ps, &x, t, b, &w, false, None));
    // one step at a time with carried state
    let w1 = rnn.work(be, 1, b);
    let state = rnn.zero_state(be, b);
    let mut steps = vec![0.0; m * t * b * h];
    for s in 0..t {
        let xt = up(be, &xs[s * b * inp..(s + 1) * b * inp], &[1, 1, b, inp]);
        let y = down(be, &rnn.forward(be, &ps, &xt, 1, b, &w1, false, Some(&state)));
        for md in 0..m {
            steps[(md * t + s) * b * h..][..b * h].copy_from_slice(&y[md * b * h..][..b * h]);
        }
    }
    (unrolled, steps)
}

#[test]
fn single_step_inference_equals_unrolled_forward() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("stepwise");
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        let seed = rng.next_u64();
        let (u, s) = stepwise(&CpuBackend::<f64>::new(), cell, seed);
        assert_close(&format!("{cell:?} cpu f64"), &s, &u, 1e-14);
        let (u, s) = stepwise(&gpu, cell, seed);
        assert_close(&format!("{cell:?} gpu"), &s, &u, 1e-6);
    }
}

#[test]
fn safetensors_round_trip_and_errors() {
    let be = CpuBackend::<f32>::new();
    let dir = std::env::temp_dir().join(format!("rocp-st-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut pb = ParamsBuilder::new();
    let _rnn = Rnn::declare(&mut pb, "", Cell::Lstm, 2, 3, 8, 2, &mut HostRng::new(5));
    let ps = pb.build(&be);
    let path = dir.join("m1.safetensors");
    ps.save_module(&be, 1, "", &path).unwrap();
    let mut pb2 = ParamsBuilder::new();
    let _ = Rnn::declare(&mut pb2, "", Cell::Lstm, 2, 3, 8, 1, &mut HostRng::new(6));
    let ps2 = pb2.build(&be);
    ps2.load_module(&be, 0, "", &path).unwrap();
    let (a, b) = (ps.to_host(&be), ps2.to_host(&be));
    for (name, (shape, v)) in &a {
        let per = v.len() / shape[0];
        assert_eq!(&v[per..], &b[name].1[..], "{name}");
    }
    // PyTorch's shapes in the file (module dimension dropped)
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("weight_ih_l0").unwrap().shape(), &[32, 3]);
    assert_eq!(st.tensor("weight_hh_l1").unwrap().shape(), &[32, 8]);
    // corrupt and mismatched files are clear errors
    std::fs::write(dir.join("bad.safetensors"), b"not a safetensors file").unwrap();
    let e = ps2.load_module(&be, 0, "", &dir.join("bad.safetensors")).unwrap_err().to_string();
    assert!(e.contains("not a valid safetensors"), "{e}");
    let mut pb3 = ParamsBuilder::new();
    let _ = Rnn::declare(&mut pb3, "", Cell::Lstm, 2, 4, 8, 1, &mut HostRng::new(6));
    let e = pb3.build(&be).load_module(&be, 0, "", &path).unwrap_err().to_string();
    assert!(e.contains("weight_ih_l0") && e.contains("shape"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(ps.values.len() % 4, 0);
}
