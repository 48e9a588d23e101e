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

/// f32, the paper's layer size: every module of an M-module unroll (outputs, parameter and
/// input gradients) equals the same weights unrolled alone, bit for bit, whatever the pool's
/// threads and the L2 size the steps are cut for (1 MiB, 2 MiB, 256 KiB: other blocks, other
/// task orders).
#[test]
fn unrolls_are_bit_identical_whatever_the_plan() {
    let mut rng = Rng::fresh("cpu rnn plans");
    let (t, b, inp, h, m) = (12, 10, 3, 256, 3);
    for cell in [Cell::Lstm, Cell::Gru] {
        let seed = rng.next_u64();
        let xs = rng.vec(t * b * inp);
        let g_all = rng.vec(m * t * b * h);
        // module md alone (M = 1) or all of them
        let run = |modules: usize, md: usize| {
            let be = CpuBackend::<f32>::new();
            let mut pb = ParamsBuilder::new();
            let full = Rnn::declare(&mut pb, "", cell, 2, inp, h, m, &mut HostRng::new(seed));
            let ps_full = pb.build(&be);
            let (rnn, ps) = if modules == m {
                (full, ps_full)
            } else {
                let mut pb = ParamsBuilder::new();
                let one = Rnn::declare(&mut pb, "", cell, 2, inp, h, 1, &mut HostRng::new(0));
                let ps = pb.build(&be);
                ps_full.copy_group_into(&be, md, &ps);
                (one, ps)
            };
            let x = up(&be, &xs, &[1, t, b, inp]);
            let w = rnn.work(&be, t, b);
            let out = down(&be, &rnn.forward(&be, &ps, &x, t, b, &w, true, None));
            let g = if modules == m { g_all.clone() } else { g_all[md * t * b * h..][..t * b * h].to_vec() };
            let g = up(&be, &g, &[modules, t, b, h]);
            let dx = poisoned(&be, &[modules, t, b, inp]);
            ps.zero_grads(&be);
            rnn.backward(&be, &ps, &x, t, b, &w, None, &g, Some(&dx));
            let grads = down(&be, &ps.grads);
            (out, grads, down(&be, &dx), ps)
        };
        let reference: Vec<_> = (0..m).map(|md| pool(1).install(|| run(1, md))).collect();
        for l2 in [None, Some(1 << 20), Some(2 << 20), Some(256 << 10)] {
            rocp_gpu::backend::cpu::force_l2_bytes(l2);
            for threads in [1, 2, 3] {
                let (out, grads, dx, ps) = pool(threads).install(|| run(m, 0));
                for (md, (o1, g1, dx1, _)) in reference.iter().enumerate() {
                    let what = format!("{cell:?} module {md} of {m}, {threads} threads, L2 {l2:?}");
                    let n = t * b * h;
                    assert!(
                        out[md * n..][..n].iter().zip(o1).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what}: output"
                    );
                    let gm = ps.group_slice(&grads, md, m);
                    assert!(gm.iter().zip(g1).all(|(a, b)| a.to_bits() == b.to_bits()), "{what}: parameter gradients");
                    let n = t * b * inp;
                    assert!(
                        dx[md * n..][..n].iter().zip(dx1).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what}: input gradient"
                    );
                }
            }
        }
        rocp_gpu::backend::cpu::force_l2_bytes(None);
    }
}

/// f32 products batched in the module dimension: module md of M equals the same product alone
/// on one thread, bit for bit, for products run as whole modules on the threads (small) and
/// products cut across the threads (large), with 1 to 3 threads.
#[test]
fn batched_products_are_bit_identical_to_one_module() {
    use rocp_gpu::backend::{Act, Gemm};
    let mut rng = Rng::fresh("cpu gemm modules");
    let m_mod = 3;
    // serial (under 32M multiply-adds in all), whole modules on the threads (2010x64x100: 3 x
    // 12.9M), cut across the threads (300x256x256: 19.7M a module)
    for (rows, k, n) in [(100, 33, 64), (2010, 64, 64), (2010, 64, 100), (300, 256, 256)] {
        let av = rng.vec(m_mod * rows * k);
        let bv = rng.vec(m_mod * k * n);
        let biasv = rng.vec(m_mod * n);
        let run = |modules: usize, md: usize| {
            let be = CpuBackend::<f32>::new();
            let sl =
                |v: &Vec<f64>, per: usize| if modules == m_mod { v.clone() } else { v[md * per..][..per].to_vec() };
            let a = up(&be, &sl(&av, rows * k), &[modules, rows, k]);
            let b = up(&be, &sl(&bv, k * n), &[modules, k, n]);
            let bias = up(&be, &sl(&biasv, n), &[modules, n]);
            let out = poisoned(&be, &[modules, rows, n]);
            be.gemm(&a, &b, Some(&bias), &out, Gemm::nn().act(Act::Relu));
            be.read(&out)
        };
        let reference: Vec<Vec<f32>> = (0..m_mod).map(|md| pool(1).install(|| run(1, md))).collect();
        for threads in [1, 2, 3] {
            let got = pool(threads).install(|| run(m_mod, 0));
            for (md, want) in reference.iter().enumerate() {
                let g = &got[md * rows * n..][..rows * n];
                assert!(
                    g.iter().zip(want).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{rows}x{k}x{n}, module {md} of {m_mod}, {threads} threads"
                );
            }
        }
    }
}

/// A narrow input's projection made inside the steps (`rnn_layer_forward` on the CPU) equals
/// the GEMM into `xp` followed by the steps: every cell (GRU with its projection bias), an input
/// shared by the modules or one per module, widths 1 to 16, units that do not fill a block, one
/// and two threads, with and without the BPTT cache. `xp` is poisoned on the folded side, so a
/// read of it would show as NaN.
#[test]
fn folded_input_projection_equals_the_gemm_path() {
    use rocp_gpu::backend::{Gemm, RnnForward, RnnShape};
    let mut rng = Rng::fresh("cpu rnn folded input");
    for cell in [Cell::Lstm, Cell::Gru, Cell::Vrnn] {
        for (m, mx, width, h, t, b) in [(1, 1, 3, 256, 9, 10), (2, 1, 16, 200, 7, 10), (3, 3, 1, 37, 5, 4)] {
            let gh = cell.gates() * h;
            let s = RnnShape { cell, modules: m, steps: t, batch: b, hidden: h };
            let cw = cell.cache_width();
            let (xs, wih, bih, whh, bhh) = (
                rng.vec(mx * t * b * width),
                rng.vec(m * gh * width),
                rng.vec(m * gh),
                rng.vec(m * gh * h),
                rng.vec(m * gh),
            );
            let h0 = rng.vec(m * b * h);
            for threads in [1, 2] {
                for keep in [false, true] {
                    let run = |folded: bool| {
                        let be = CpuBackend::<f64>::new();
                        let x = up(&be, &xs, &[mx, t * b, width]);
                        let w_ih = up(&be, &wih, &[m, gh, width]);
                        let b_ih = up(&be, &bih, &[m, gh]);
                        let (w_hh, b_hh) = (up(&be, &whh, &[m, gh, h]), up(&be, &bhh, &[m, gh]));
                        let xp = poisoned(&be, &[m, t * b, gh]);
                        // initial state h0 (c0 too), the rest poisoned
                        let mut hv = vec![f64::NAN; m * (t + 1) * b * h];
                        for md in 0..m {
                            hv[md * (t + 1) * b * h..][..b * h].copy_from_slice(&h0[md * b * h..][..b * h]);
                        }
                        let hs = up(&be, &hv, &[m * (t + 1) * b * h]);
                        let cs = up(&be, &hv, &[m * (t + 1) * b * h]);
                        let cache = poisoned(&be, &[(m * t * b * cw * h).max(1)]);
                        let bias = (cell == Cell::Gru).then_some(&b_ih);
                        let f = RnnForward {
                            xp: &xp,
                            w_hh: &w_hh,
                            b_hh: &b_hh,
                            hs: &hs,
                            cs: (cell == Cell::Lstm).then_some(&cs),
                            cache: (keep && cw > 0).then_some(&cache),
                        };
                        pool(threads).install(|| {
                            if folded {
                                be.rnn_layer_forward(&s, &x, &w_ih, bias, &f);
                            } else {
                                be.gemm(&x, &w_ih, bias, &xp, Gemm::nt());
                                be.rnn_forward(&s, &f);
                            }
                        });
                        let mut out = down(&be, &hs);
                        if cell == Cell::Lstm {
                            out.extend(down(&be, &cs));
                        }
                        if keep && cw > 0 {
                            out.extend(down(&be, &cache));
                        }
                        out
                    };
                    let (got, want) = (run(true), run(false));
                    assert!(got.iter().all(|v| v.is_finite()), "{cell:?} M={m}: a folded output was not written");
                    assert_close(
                        &format!("{cell:?} M={m} Mx={mx} in={width} H={h}, {threads} threads, keep {keep}"),
                        &got,
                        &want,
                        1e-12,
                    );
                }
            }
        }
    }
}
