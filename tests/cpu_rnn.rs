//! The CPU backend's recurrent steps: threaded unrolls (shapes big enough to be cut into tasks,
//! units that do not divide evenly) equal one-thread unrolls, and the transposed recurrent
//! weights it caches follow every write to the weights.

mod common;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Backend, Cell, TensorView};
use rocp_gpu::nn::{HostRng, ParamsBuilder, Rnn};

/// Outputs, parameter gradients and input gradient of one forward + BPTT with ragged lengths.
fn unroll(be: &CpuBackend<f64>, cell: Cell, m: usize, t: usize, b: usize, h: usize, seed: u64) -> Vec<Vec<f64>> {
    let inp = 4;
    let mut rng = Rng::seeded(seed);
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", cell, 2, inp, h, m, &mut HostRng::new(seed));
    let ps = pb.build(be);
    let x = up(be, &rng.vec(m * t * b * inp), &[m, t, b, inp]);
    let lengths: Vec<usize> = (0..b).map(|i| if i == 0 { t } else { 1 + rng.below(t) }).collect();
    let mask: Vec<f64> = (0..t * b).map(|i| if i / b < lengths[i % b] { 1.0 } else { 0.0 }).collect();
    let mask = up(be, &mask, &[t, b]);
    let w = rnn.work(be, t, b);
    let out = down(be, &rnn.forward(be, &ps, &x, t, b, &w, true, None));
    let g = up(be, &rng.vec(m * t * b * h), &[m, t, b, h]);
    let dx = poisoned(be, &[m, t, b, inp]);
    ps.zero_grads(be);
    rnn.backward(be, &ps, &x, t, b, &w, Some(&mask), &g, Some(&dx));
    vec![out, down(be, &ps.grads), down(be, &dx)]
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
}

#[test]
fn threaded_unrolls_equal_one_thread() {
    let mut rng = Rng::fresh("cpu rnn threads");
    // B·G·H·H is over the threading threshold for every cell; H = 200 makes uneven blocks
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        for (m, h) in [(1, 256), (3, 200)] {
            let seed = rng.next_u64();
            let one = pool(1).install(|| unroll(&CpuBackend::new(), cell, m, 12, 16, h, seed));
            for threads in [2, 3] {
                let got = pool(threads).install(|| unroll(&CpuBackend::new(), cell, m, 12, 16, h, seed));
                for (i, name) in ["output", "parameter gradients", "input gradient"].iter().enumerate() {
                    assert_close(&format!("{cell:?} M={m} H={h} {threads} threads: {name}"), &got[i], &one[i], 1e-13);
                }
            }
        }
    }
}

#[test]
fn cached_transposed_weights_follow_writes() {
    let mut rng = Rng::fresh("cpu rnn weight cache");
    let (t, b, inp, h, m) = (5, 3, 2, 9, 2);
    let be = CpuBackend::<f64>::new();
    let mut pb = ParamsBuilder::new();
    let rnn = Rnn::declare(&mut pb, "", Cell::Lstm, 2, inp, h, m, &mut HostRng::new(rng.next_u64()));
    let ps = pb.build(&be);
    let x = up(&be, &rng.vec(t * b * inp), &[1, t, b, inp]);
    let w = rnn.work(&be, t, b);
    let first = down(&be, &rnn.forward(&be, &ps, &x, t, b, &w, false, None));
    // new weights through a write of the whole parameter buffer, then through a sub-view
    let fresh = |values: &[f64]| {
        let be2 = CpuBackend::<f64>::new();
        let mut pb = ParamsBuilder::new();
        let rnn2 = Rnn::declare(&mut pb, "", Cell::Lstm, 2, inp, h, m, &mut HostRng::new(0));
        let ps2 = pb.build(&be2);
        be2.write(&ps2.values, values);
        let x2 = up(&be2, &down(&be, &x), &[1, t, b, inp]);
        down(&be2, &rnn2.forward(&be2, &ps2, &x2, t, b, &rnn2.work(&be2, t, b), false, None))
    };
    let values = rng.vec(ps.values.len());
    be.write(&ps.values, &values);
    let second = down(&be, &rnn.forward(&be, &ps, &x, t, b, &w, false, None));
    assert!(rel_err(&second, &first) > 1e-3, "new weights must change the output");
    assert_close("after writing all values", &second, &fresh(&values), 1e-15);
    let w_hh = ps.value("weight_hh_l1");
    let new_w = rng.vec(w_hh.len());
    be.write(&w_hh, &new_w);
    let third = down(&be, &rnn.forward(&be, &ps, &x, t, b, &w, false, None));
    let mut values = values;
    values[w_hh.offset()..][..new_w.len()].copy_from_slice(&new_w);
    assert_close("after writing one weight", &third, &fresh(&values), 1e-15);
}
