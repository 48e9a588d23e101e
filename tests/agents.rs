//! The update rules on tiny fixed batches, checked against values computed independently here
//! (plain f64 MLP evaluation of the agent's own weights): targets, twin-min, masks, the α step,
//! RSAC-Share's gradient routing, SAC's actor gradient against finite differences; each on the
//! f64 CPU backend and on wgpu (f32 tolerances); and the wgpu backend against the CPU backend
//! from identical weights and batches.

mod common;

use std::collections::BTreeMap;

use common::*;
use rocp_gpu::algo::{Agent, AgentConfig};
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::{Backend, Scalar};
use rocp_gpu::replay::Batch;

type Be = CpuBackend<f64>;
type Weights = BTreeMap<String, (Vec<usize>, Vec<f64>)>;

fn small(id: &str) -> AgentConfig {
    let mut c = AgentConfig::paper(id).unwrap();
    c.mlp_hidden = vec![8, 8];
    c.rnn_hidden = 6;
    c.rnn_layers = 2;
    c
}

fn weights<B: Backend>(be: &B, agent: &Agent<B>, role: &str) -> Weights {
    agent.params().into_iter().find(|(r, _)| *r == role).unwrap_or_else(|| panic!("no {role}")).1.to_host(be)
}

/// Module `m` of an MLP laid out as nn.Sequential (`0.weight`, `2.weight`, ...), ReLU between
/// layers, evaluated on one input row.
fn mlp(w: &Weights, m: usize, x: &[f64], tanh_out: bool) -> Vec<f64> {
    let mut h = x.to_vec();
    let layers = w.keys().filter(|k| k.ends_with(".weight")).count();
    for l in 0..layers {
        let (ws, wv) = &w[&format!("{}.weight", 2 * l)];
        let (_, bv) = &w[&format!("{}.bias", 2 * l)];
        let (o, i) = (ws[1], ws[2]);
        let mut y = vec![0.0; o];
        for r in 0..o {
            y[r] = bv[m * o + r] + (0..i).map(|c| wv[m * o * i + r * i + c] * h[c]).sum::<f64>();
            if l + 1 < layers {
                y[r] = y[r].max(0.0);
            } else if tanh_out {
                y[r] = y[r].tanh();
            }
        }
        h = y;
    }
    h
}

/// A transition batch (T = 1) of `b` random transitions, some terminal.
fn transitions(rng: &mut Rng, b: usize, od: usize, ad: usize) -> Batch {
    Batch {
        t: 1,
        b,
        obs: rng.vec(2 * b * od).iter().map(|&x| x as f32).collect(),
        act: rng.vec(b * ad).iter().map(|&x| x as f32).collect(),
        rew: rng.vec(b).iter().map(|&x| x as f32).collect(),
        done: (0..b).map(|i| (i % 3 == 0) as u8 as f32).collect(),
        mask: vec![1.0; b],
    }
}

fn row(v: &[f32], i: usize, w: usize) -> Vec<f64> {
    v[i * w..(i + 1) * w].iter().map(|&x| x as f64).collect()
}

#[test]
fn ddpg_and_td3_targets_match_hand_computation() {
    ddpg_and_td3_targets_match_hand_computation_on(&Be::new(), 1e-10);
    ddpg_and_td3_targets_match_hand_computation_on(&test_gpu(), 1e-4);
}

fn ddpg_and_td3_targets_match_hand_computation_on<B: Backend>(be: &B, tol: f64) {
    let mut rng = Rng::fresh("targets");
    let (od, ad, b) = (3, 2, 6);
    for id in ["ddpg", "td3"] {
        let mut cfg = small(id);
        cfg.target_noise = 0.0; // TD3 smoothing off: the target is the twin minimum itself
        let mut agent = Agent::new(be, cfg.clone(), od, ad, 1, b, rng.next_u64());
        let batch = transitions(&mut rng, b, od, ad);
        let (actor_t, critic_t, critic) =
            (weights(be, &agent, "actor_target"), weights(be, &agent, "critic_target"), weights(be, &agent, "critic"));
        let nq = cfg.critics();
        let (mut loss, mut qmean) = (vec![0.0; nq], 0.0);
        for i in 0..b {
            let s = row(&batch.obs, i, od);
            let s2 = row(&batch.obs, b + i, od);
            let a = row(&batch.act, i, ad);
            let a2 = mlp(&actor_t, 0, &s2, true);
            let qn = (0..nq)
                .map(|k| mlp(&critic_t, k, &[s2.clone(), a2.clone()].concat(), false)[0])
                .fold(f64::INFINITY, f64::min);
            let y = batch.rew[i] as f64 + cfg.gamma * (1.0 - batch.done[i] as f64) * qn;
            for (k, lk) in loss.iter_mut().enumerate().take(nq) {
                let q = mlp(&critic, k, &[s.clone(), a.clone()].concat(), false)[0];
                *lk += (q - y).powi(2) / b as f64;
                if k == 0 {
                    qmean += q / b as f64;
                }
            }
        }
        let st = agent.update(be, &batch).unwrap();
        assert!(
            (st.qf1_loss - loss[0]).abs() < tol * loss[0].max(1.0),
            "{id}: qf1 loss {} vs {}",
            st.qf1_loss,
            loss[0]
        );
        assert!((st.qf1_values - qmean).abs() < tol * qmean.abs().max(1.0), "{id}: q values");
        if nq == 2 {
            assert!((st.qf2_loss.unwrap() - loss[1]).abs() < tol * loss[1].max(1.0), "{id}: qf2 loss");
            // policy delay 2: no actor step on the first update, one on the second
            assert!(st.actor_loss.is_none(), "td3 must delay its first actor step");
            assert!(agent.update(be, &batch).unwrap().actor_loss.is_some());
        } else {
            assert!(st.actor_loss.is_some());
        }
    }
}

#[test]
fn td3_target_smoothing_is_clipped() {
    td3_target_smoothing_is_clipped_on(&Be::new(), 1e-10);
    td3_target_smoothing_is_clipped_on(&test_gpu(), 1e-4);
}

fn td3_target_smoothing_is_clipped_on<B: Backend>(be: &B, tol: f64) {
    // With huge target noise, the clipped noise is ±0.5 and actions stay in [-1, 1], so the
    // target lies between the twin-min Q' of the clipped extremes.
    let mut rng = Rng::fresh("smoothing");
    let (od, ad, b) = (2, 1, 4);
    let mut cfg = small("td3");
    cfg.target_noise = 1e6;
    let mut agent = Agent::new(be, cfg.clone(), od, ad, 1, b, rng.next_u64());
    let batch = transitions(&mut rng, b, od, ad);
    let (actor_t, critic_t, critic) =
        (weights(be, &agent, "actor_target"), weights(be, &agent, "critic_target"), weights(be, &agent, "critic"));
    // the loss is a function of y only; enumerate both signs of the clipped noise per row
    let mut candidates = vec![0.0f64];
    for i in 0..b {
        let s = row(&batch.obs, i, od);
        let s2 = row(&batch.obs, b + i, od);
        let mu = mlp(&actor_t, 0, &s2, true)[0];
        let q = mlp(&critic, 0, &[s.clone(), row(&batch.act, i, ad)].concat(), false)[0];
        let ys: Vec<f64> = [-0.5, 0.5]
            .iter()
            .map(|e| {
                let a2 = (mu + e).clamp(-1.0, 1.0);
                let qn = (0..2)
                    .map(|k| mlp(&critic_t, k, &[s2.clone(), vec![a2]].concat(), false)[0])
                    .fold(f64::INFINITY, f64::min);
                batch.rew[i] as f64 + cfg.gamma * (1.0 - batch.done[i] as f64) * qn
            })
            .collect();
        candidates = candidates.iter().flat_map(|c| ys.iter().map(move |y| c + (q - y).powi(2) / b as f64)).collect();
    }
    let st = agent.update(be, &batch).unwrap();
    assert!(
        candidates.iter().any(|c| (c - st.qf1_loss).abs() < tol * c.abs().max(1.0)),
        "qf1 loss {} not among {candidates:?}",
        st.qf1_loss
    );
}

#[test]
fn sac_alpha_takes_one_adam_step_on_the_entropy_gap() {
    sac_alpha_takes_one_adam_step_on_the_entropy_gap_on(&Be::new(), 1e-8);
    sac_alpha_takes_one_adam_step_on_the_entropy_gap_on(&test_gpu(), 1e-4);
}

fn sac_alpha_takes_one_adam_step_on_the_entropy_gap_on<B: Backend>(be: &B, tol: f64) {
    let mut rng = Rng::fresh("alpha");
    let (od, ad, b) = (3, 2, 8);
    let cfg = small("sac");
    let mut agent = Agent::new(be, cfg.clone(), od, ad, 1, b, rng.next_u64());
    let st = agent.update(be, &transitions(&mut rng, b, od, ad)).unwrap();
    // ∂L/∂log α = E[−log π] − H̄ = entropy + |A|; Adam's first step is lr·g/(|g| + eps)
    let g = st.entropy.unwrap() + ad as f64;
    let want = -cfg.lr * g / (g.abs() + 1e-8);
    let la = agent.log_alpha(be, 0);
    assert!((la - want).abs() < tol * want.abs(), "log alpha {la} vs {want}");
    assert!((st.alpha.unwrap() - want.exp()).abs() < tol);
    assert!((st.alpha_loss.unwrap() - 0.0).abs() < tol, "α loss uses the pre-update log α = 0");
}

/// Two episodes of lengths `t` and `short`, padded; `garbage` fills the padding.
fn episodes(rng: &mut Rng, t: usize, short: usize, od: usize, ad: usize, garbage: f32) -> Batch {
    let b = 2;
    let mut bt = Batch {
        t,
        b,
        obs: rng.vec((t + 1) * b * od).iter().map(|&x| x as f32).collect(),
        act: rng.vec(t * b * ad).iter().map(|&x| x as f32).collect(),
        rew: rng.vec(t * b).iter().map(|&x| x as f32).collect(),
        done: vec![0.0; t * b],
        mask: vec![1.0; t * b],
    };
    for s in 0..t {
        if s >= short {
            bt.mask[s * b + 1] = 0.0;
            bt.rew[s * b + 1] = garbage;
            bt.done[s * b + 1] = garbage;
            for d in 0..ad {
                bt.act[(s * b + 1) * ad + d] = garbage;
            }
        }
        if s > short {
            for d in 0..od {
                bt.obs[(s * b + 1) * od + d] = garbage;
            }
        }
    }
    bt.obs.iter_mut().skip(((t) * b + 1) * od).take(od).for_each(|x| {
        if short < t {
            *x = garbage
        }
    });
    bt
}

#[test]
fn padding_never_reaches_an_update() {
    padding_never_reaches_an_update_on(&Be::new());
    padding_never_reaches_an_update_on(&test_gpu());
}

fn padding_never_reaches_an_update_on<B: Backend>(be: &B) {
    let mut rng = Rng::fresh("masks");
    let (od, ad, t) = (2, 1, 5);
    for id in ["rdpg", "rtd3", "rsac", "rsac-share"] {
        let seed = rng.next_u64();
        let data_seed = rng.next_u64();
        let run = |garbage: f32| {
            let mut agent = Agent::new(be, small(id), od, ad, t, 2, seed);
            let batch = episodes(&mut Rng::seeded(data_seed), t, 2, od, ad, garbage);
            let mut stats = vec![];
            for _ in 0..2 {
                let s = agent.update(be, &batch).unwrap();
                stats.push((s.qf1_loss, s.qf1_values, s.actor_loss, s.alpha));
            }
            let w: Vec<Vec<f64>> = agent.params().iter().map(|(_, p)| down(be, &p.values)).collect();
            (stats, w)
        };
        let (a, wa) = run(0.0);
        let (b, wb) = run(1e3);
        assert_eq!(a, b, "{id}: padded values changed the update statistics");
        assert_eq!(wa, wb, "{id}: padded values changed the parameters");
    }
}

fn summarizer_values<B: Backend>(be: &B, agent: &Agent<B>, role: &str) -> Vec<f64> {
    agent.params().into_iter().find(|(r, _)| *r == role).map(|(_, p)| down(be, &p.values)).unwrap()
}

#[test]
fn rsac_share_trains_its_summarizer_with_the_critic_losses_only() {
    rsac_share_trains_its_summarizer_with_the_critic_losses_only_on(&Be::new());
    rsac_share_trains_its_summarizer_with_the_critic_losses_only_on(&test_gpu());
}

fn rsac_share_trains_its_summarizer_with_the_critic_losses_only_on<B: Backend>(be: &B) {
    let mut rng = Rng::fresh("routing");
    let (od, ad, t) = (2, 1, 4);
    let batch = episodes(&mut rng, t, 3, od, ad, 0.0);
    for (id, role, actor_reaches) in [("rsac-share", "summarizer", false), ("rsac", "actor_summarizer", true)] {
        let seed = rng.next_u64();
        // A head 8 units wide can start with every unit of its last hidden layer dead on these
        // few rows, and then no gradient reaches anything below it (rare, but CI drew such a
        // seed: ROCP_TEST_SEED=1798125202961957812). All 32 of a wider layer dead at once is
        // far less likely; that seed and 300 fresh ones pass.
        let mut config = small(id);
        config.mlp_hidden = vec![32, 32];
        let mut full = Agent::new(be, config.clone(), od, ad, t, 2, seed);
        let mut critic_only = Agent::new(be, config, od, ad, t, 2, seed);
        full.update_with(be, &batch, true).unwrap();
        critic_only.update_with(be, &batch, false).unwrap();
        let (f, c) = (summarizer_values(be, &full, role), summarizer_values(be, &critic_only, role));
        assert_eq!(f != c, actor_reaches, "{id}: does the actor loss reach the {role}? expected {actor_reaches}");
        // and the actor head itself did learn in the full update
        assert_ne!(summarizer_values(be, &full, "actor"), summarizer_values(be, &critic_only, "actor"));
    }
}

fn first_updates<B: Backend>(be: &B, id: &str, seed: u64, data_seed: u64) -> Vec<Vec<f64>> {
    let (od, ad, t) = (3, 1, 6);
    let mut agent = Agent::new(be, small(id), od, ad, t, 2, seed);
    let mut rng = Rng::seeded(data_seed);
    (0..3)
        .map(|_| {
            let s = agent.update(be, &episodes(&mut rng, t, 4, od, ad, 0.0)).unwrap();
            vec![
                s.qf1_loss,
                s.qf2_loss.unwrap_or(0.0),
                s.qf1_values,
                s.actor_loss.unwrap_or(0.0),
                s.alpha.unwrap_or(0.0),
            ]
        })
        .collect()
}

#[test]
fn wgpu_first_updates_match_cpu() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("agent parity");
    for id in ["rsac", "rtd3", "rsac-share", "sac"] {
        let (seed, ds) = (rng.next_u64(), rng.next_u64());
        let want = first_updates(&Be::new(), id, seed, ds);
        let got32 = first_updates(&CpuBackend::<f32>::new(), id, seed, ds);
        let got = first_updates(&gpu, id, seed, ds);
        for u in 0..3 {
            // f32 networks from the same weights: losses agree to ~1e-5 relative
            assert_close(&format!("{id} update {u} cpu f32"), &got32[u], &want[u], 1e-4);
            assert_close(&format!("{id} update {u} wgpu"), &got[u], &want[u], 1e-4);
        }
    }
}

#[test]
fn sac_actor_gradient_goes_through_the_smaller_critic() {
    sac_actor_gradient_goes_through_the_smaller_critic_on(&Be::new(), 1e-6);
    sac_actor_gradient_goes_through_the_smaller_critic_on(&test_gpu(), 1e-3);
}

fn sac_actor_gradient_goes_through_the_smaller_critic_on<B: Backend>(be: &B, tol: f64) {
    // With log σ pinned far below its clamp (σ = e^-20), a = tanh(μ), and the actor loss
    // Σ w (α log π(a) − min_k Q_k(s, a)) is a function of the actor's last layer alone that we
    // can evaluate here: its finite differences must equal the actor's gradient after one
    // update (the critic heads it uses are the updated ones; α = 1 before its first step).
    let mut rng = Rng::fresh("sac min critic");
    let (od, ad, b) = (3, 2, 24);
    let mut agent = Agent::new(be, small("sac"), od, ad, 1, b, rng.next_u64());
    let actor = agent.params().into_iter().find(|(r, _)| *r == "actor").unwrap().1;
    let (last_w, last_b) = ("4.weight", "4.bias");
    let (_, wv) = &actor.to_host(be)[last_w];
    let hidden = wv.len() / (2 * ad);
    let mut w_pinned = wv.clone();
    w_pinned[ad * hidden..].iter_mut().for_each(|x| *x = 0.0);
    actor.set_module(be, last_w, 0, &w_pinned).unwrap();
    let (_, bv) = &actor.to_host(be)[last_b];
    let b_pinned: Vec<f64> = (0..2 * ad).map(|j| if j < ad { bv[j] } else { -30.0 }).collect();
    actor.set_module(be, last_b, 0, &b_pinned).unwrap();
    let actor_w = weights(be, &agent, "actor");
    let batch = transitions(&mut rng, b, od, ad);
    // shift Q2 so that each critic is the smaller one on about half the rows
    let critic0 = weights(be, &agent, "critic");
    let mut gaps: Vec<f64> = (0..b)
        .map(|i| {
            let s = row(&batch.obs, i, od);
            let a: Vec<f64> = mlp(&actor_w, 0, &s, false)[..ad].iter().map(|u| u.tanh()).collect();
            let x = [s, a].concat();
            mlp(&critic0, 1, &x, false)[0] - mlp(&critic0, 0, &x, false)[0]
        })
        .collect();
    gaps.sort_by(f64::total_cmp);
    let critic_ps = agent.params().into_iter().find(|(r, _)| *r == "critic").unwrap().1;
    critic_ps.set_module(be, last_b, 1, &[critic0[last_b].1[1] - gaps[b / 2]]).unwrap();
    agent.update(be, &batch).unwrap();
    let critic = weights(be, &agent, "critic");
    let grads = agent.params().into_iter().find(|(r, _)| *r == "actor").unwrap().1.grads_to_host(be);

    let mut picks = [0usize; 2];
    let loss = |w: &Weights, picks: &mut [usize; 2]| -> f64 {
        (0..b)
            .map(|i| {
                let s = row(&batch.obs, i, od);
                let out = mlp(w, 0, &s, false);
                let a: Vec<f64> = out[..ad].iter().map(|u| u.tanh()).collect();
                // the u-dependent part of log π(a) (see `squash`): −2(log 2 − u − softplus(−2u))
                let logp: f64 = out[..ad]
                    .iter()
                    .map(|&u| {
                        -2.0 * (std::f64::consts::LN_2
                            - u
                            - ((-2.0 * u).max(0.0) + (1.0 + (-(2.0 * u).abs()).exp()).ln()))
                    })
                    .sum();
                let q: Vec<f64> = (0..2).map(|k| mlp(&critic, k, &[s.clone(), a.clone()].concat(), false)[0]).collect();
                picks[(q[1] < q[0]) as usize] += 1;
                (logp - q[0].min(q[1])) / b as f64
            })
            .sum()
    };
    loss(&actor_w, &mut picks);
    assert!(picks[0] > 0 && picks[1] > 0, "both critics should be the smaller one for some rows: {picks:?}");
    for name in [last_w, last_b] {
        let n = actor_w[name].1.len();
        let mut fd = vec![0.0; n];
        for (j, g) in fd.iter_mut().enumerate() {
            let at = |d: f64| {
                let mut w = actor_w.clone();
                w.get_mut(name).unwrap().1[j] += d;
                loss(&w, &mut [0; 2])
            };
            *g = (at(1e-6) - at(-1e-6)) / 2e-6;
        }
        // the log σ rows get no gradient (clamped); compare the μ rows
        let mu_rows = if name == last_w { ad * hidden } else { ad };
        assert_close(&format!("actor {name} gradient"), &grads[name][..mu_rows], &fd[..mu_rows], tol);
    }
}

#[test]
fn acting_on_the_cpu_matches_acting_on_the_gpu() {
    use rocp_gpu::algo::{Acting, ActingDevice};
    let gpu = test_gpu();
    let mut rng = Rng::fresh("acting device");
    let (od, ad, t) = (3, 1, 6);
    for id in ["rsac", "rsac-share", "td3"] {
        let mut cfg = small(id);
        cfg.prev_action = id == "rsac";
        let mut agent = Agent::new(&gpu, cfg, od, ad, t, 2, rng.next_u64());
        let mut on_gpu = Acting::new(&gpu, &agent, 0, ActingDevice::Train);
        let mut on_cpu = Acting::new(&gpu, &agent, 0, ActingDevice::Auto);
        assert!(matches!(on_gpu, Acting::Train(_)) && matches!(on_cpu, Acting::Host(..)), "auto acts on the CPU");
        let batch = episodes(&mut rng, t, 4, od, ad, 0.0);
        for round in 0..2 {
            for step in 0..8 {
                let obs = rng.vec(od);
                let a = on_gpu.act(&gpu, &mut agent, &obs, true);
                let b = on_cpu.act(&gpu, &mut agent, &obs, true);
                // f32 products in another order: compare on the scale of the actions (|a| <= 1), not
                // relative to an action that happens to be near 0 (a -0.0041 differed by 5e-8)
                for (x, y) in b.iter().zip(&a) {
                    assert!((x - y).abs() <= 1e-5, "{id} round {round} step {step} action: {x} vs {y}");
                }
            }
            assert_close(&format!("{id} memory"), &flat(on_cpu.memory(&gpu)), &flat(on_gpu.memory(&gpu)), 1e-5);
            // new weights reach both copies at the refresh (an episode end)
            agent.update(&gpu, &batch).unwrap();
            on_gpu.refresh(&gpu, &agent);
            on_cpu.refresh(&gpu, &agent);
        }
    }
    let cpu = CpuBackend::<f32>::new();
    let agent = Agent::new(&cpu, small("rsac"), od, ad, t, 2, 1);
    assert!(matches!(Acting::new(&cpu, &agent, 0, ActingDevice::Auto), Acting::Train(_)), "CPU training acts in place");
}

/// Every layer's (h, c) in one vector.
fn flat(mem: Vec<(Vec<f64>, Vec<f64>)>) -> Vec<f64> {
    mem.into_iter().flat_map(|(h, c)| h.into_iter().chain(c)).collect()
}

/// Several seeds in one agent (every network in the module dimension) against one agent per
/// seed, each seed with its own batch (different padding): the same parameters after a few
/// updates on the f64 CPU backend (to rounding of the padded rows) and on wgpu (to the parity
/// tolerance), and on wgpu the same number of dispatches per update for 3 seeds as for one.
#[test]
fn batched_seeds_match_one_agent_per_seed() {
    let gpu = test_gpu();
    let cpu = CpuBackend::<f64>::new();
    let mut rng = Rng::fresh("batched seeds");
    let (od, ad, t) = (3, 1, 6);
    let seeds = [11u64, 22, 33];
    // every agent, and two with gradient clipping tight enough to act (one norm per seed)
    let cases = ["rsac", "rsac-share", "rtd3", "rdpg", "td3", "sac", "ddpg", "rsac+clip", "sac+clip"];
    for case in cases {
        let (id, clip) = case.split_once('+').map(|(a, _)| (a, true)).unwrap_or((case, false));
        let mut cfg = small(id);
        if clip {
            cfg.grad_clip = Some(0.05);
        }
        let rec = cfg.recurrent();
        let (tm, bm) = if rec { (t, 2) } else { (1, 16) };
        // seed s's episodes are padded from step 2 + s on (different lengths per seed)
        let batches: Vec<Vec<Batch>> = (0..3)
            .map(|_| {
                (0..3)
                    .map(|s| {
                        if rec {
                            episodes(&mut rng, t, 2 + s, od, ad, 0.0)
                        } else {
                            transitions(&mut rng, bm, od, ad)
                        }
                    })
                    .collect()
            })
            .collect();
        fn check<B: Backend>(
            be: &B,
            cfg: &AgentConfig,
            dims: (usize, usize, usize, usize),
            seeds: &[u64],
            batches: &[Vec<Batch>],
            tol: f64,
            counts: Option<&dyn Fn() -> u64>,
        ) {
            let (od, ad, tm, bm) = dims;
            let mut batched = Agent::new_seeds(be, cfg.clone(), od, ad, tm, bm, seeds);
            let mut singles: Vec<Agent<B>> =
                seeds.iter().map(|&s| Agent::new(be, cfg.clone(), od, ad, tm, bm, s)).collect();
            let (mut per_batched, mut per_single) = (0, 0);
            for round in batches {
                let d0 = counts.map(|c| c()).unwrap_or(0);
                let refs: Vec<Option<&Batch>> = round.iter().map(Some).collect();
                batched.update_seeds(be, &refs, true);
                for r in batched.take_stats(be) {
                    assert!(matches!(r, rocp_gpu::algo::agent::SeedUpdate::Stats(_)), "{r:?}");
                }
                let d1 = counts.map(|c| c()).unwrap_or(0);
                for (a, bt) in singles.iter_mut().zip(round) {
                    a.update(be, bt).unwrap();
                }
                let d2 = counts.map(|c| c()).unwrap_or(0);
                (per_batched, per_single) = (d1 - d0, (d2 - d1) / seeds.len() as u64);
            }
            if counts.is_some() {
                assert_eq!(
                    per_batched, per_single,
                    "{:?}/{:?}: dispatches per update, 3 seeds vs 1",
                    cfg.rule, cfg.encoder
                );
            }
            for (s, one) in singles.iter().enumerate() {
                for ((role, ps), (_, ps1)) in batched.params().into_iter().zip(one.params()) {
                    let all: Vec<f64> = be.read(&ps.values).into_iter().map(|x| x.to_f64()).collect();
                    let mine = ps.group_slice(&all, s, seeds.len());
                    let want: Vec<f64> = be.read(&ps1.values).into_iter().map(|x| x.to_f64()).collect();
                    assert_close(&format!("{:?} seed {s} {role}", cfg.encoder), &mine, &want, tol);
                }
                let (la, la1) = (batched.log_alpha(be, s), one.log_alpha(be, 0));
                assert!((la - la1).abs() <= tol * la1.abs().max(1.0), "seed {s}: log alpha {la} vs {la1}");
            }
        }
        let dims = (od, ad, tm, bm);
        check(&cpu, &cfg, dims, &seeds, &batches, 1e-12, None);
        check(&gpu, &cfg, dims, &seeds, &batches, 1e-4, Some(&|| gpu.dispatch_count()));
    }
}

#[test]
fn an_update_on_wgpu_is_one_write_one_submission_and_no_readback() {
    // the whole update runs on the device: the batch goes up in one write, the work in one
    // submission, and nothing comes back until the statistics are read (once per window)
    let gpu = test_gpu();
    let mut rng = Rng::fresh("one submission");
    let (od, ad, t) = (3, 1, 5);
    for id in ["rsac", "rsac-share", "rtd3", "rdpg", "sac", "td3", "ddpg"] {
        let cfg = small(id);
        let (tm, bm) = if cfg.recurrent() { (t, 2) } else { (1, 16) };
        let mut agent = Agent::new_seeds(&gpu, cfg.clone(), od, ad, tm, bm, &[rng.next_u64(), rng.next_u64()]);
        let round: Vec<Batch> = (0..2)
            .map(|s| {
                if cfg.recurrent() {
                    episodes(&mut rng, t, 2 + s, od, ad, 0.0)
                } else {
                    transitions(&mut rng, bm, od, ad)
                }
            })
            .collect();
        let refs: Vec<Option<&Batch>> = round.iter().map(Some).collect();
        agent.update_seeds(&gpu, &refs, true); // pipelines and bind groups are made here
        let (x0, s0) = (gpu.transfers(), gpu.submit_count());
        let n = 4;
        for _ in 0..n {
            agent.update_seeds(&gpu, &refs, true);
        }
        let (x1, s1) = (gpu.transfers(), gpu.submit_count());
        assert_eq!(x1.reads - x0.reads, 0, "{id}: readbacks in {n} updates");
        assert_eq!(x1.writes - x0.writes, n, "{id}: writes in {n} updates");
        assert_eq!(s1 - s0, n, "{id}: submissions in {n} updates");
        // and the statistics of the window come back in one read
        let stats = agent.take_stats(&gpu);
        assert_eq!(gpu.transfers().reads - x1.reads, 1, "{id}: one read for the window");
        for st in stats {
            match st {
                rocp_gpu::algo::agent::SeedUpdate::Stats(s) => assert!(s.qf1_loss.is_finite(), "{id}: {s:?}"),
                other => panic!("{id}: {other:?}"),
            }
        }
    }
}

/// RSAC runs its actor's head once over all T+1 steps of the actor's summaries, for the TD
/// target's next actions (steps 1..=T) and the actor step (steps 0..T) together, its backward
/// over every step with the last one's gradient zero (`Agent::actor_head_once`). The reference
/// runs the head once for each. Both ways (f64), every update's losses, Q values and
/// temperature agree to rounding, and so does every weight after three updates (to Adam's
/// amplification of rounding: its steps are normalised gradients), and the actor did move.
/// RSAC-Share must not take the shortcut (its next actions read the target summarizer's
/// features): with it, the second update's critic loss was 5e-5 off.
#[test]
fn one_actor_head_pass_equals_two() {
    let be = Be::new();
    let (od, ad, t) = (3, 2, 6);
    let mut rng = Rng::fresh("actor head once");
    for id in ["rsac", "rsac-share"] {
        let seed = rng.next_u64();
        let mut agents =
            [Agent::new(&be, small(id), od, ad, t, 3, seed), Agent::new(&be, small(id), od, ad, t, 3, seed)];
        agents[1].actor_head_once = false;
        let before = weights(&be, &agents[0], "actor");
        for u in 0..3 {
            let batch = episodes(&mut rng, t, 4, od, ad, 0.0);
            let s: Vec<Vec<f64>> = agents
                .iter_mut()
                .map(|a| {
                    let s = a.update(&be, &batch).unwrap();
                    vec![s.qf1_loss, s.qf2_loss.unwrap(), s.qf1_values, s.actor_loss.unwrap(), s.alpha.unwrap()]
                })
                .collect();
            assert_close(&format!("{id} update {u}: losses, Q, alpha"), &s[0], &s[1], 1e-12);
        }
        let (once, twice) = (agents[0].params(), agents[1].params());
        assert_eq!(once.len(), twice.len());
        for ((role, p1), (_, p2)) in once.iter().zip(&twice) {
            let (w1, w2) = (p1.to_host(&be), p2.to_host(&be));
            for (name, (_, v1)) in &w1 {
                assert_close(&format!("{id} {role} {name}"), v1, &w2[name].1, 1e-6);
            }
        }
        let after = weights(&be, &agents[0], "actor");
        assert!(before.iter().any(|(k, (_, v))| v != &after[k].1), "{id}: the actor did not train");
    }
}
