//! The loss ops (`backend::losses`, `shaders/losses.wgsl`) on the f64 CPU backend, the f32 CPU
//! backend and the wgpu backend against the formulas written out here in f64, on fresh random
//! inputs: awkward row counts (1, 37, 300: more rows than a workgroup has threads), views at
//! odd offsets, outputs poisoned with NaN (so an element an op forgets fails), statistics that
//! accumulate onto earlier values, seeds without a batch, and NaN inputs that must stay visible
//! (in the outputs and in the divergence flag).

mod common;

use common::*;
use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::backend::losses::{key_words, stat, AlphaStep, LossShape, SacGrad, LOG_STD_MAX, LOG_STD_MIN};
use rocp_gpu::backend::{Backend, TensorView};

const W: usize = stat::WIDTH;

/// Run `$f(backend, $c)` on the f64 and f32 CPU backends and the GPU; compare every output
/// with the reference `$want` (norm-wise relative error `$tol`; NaN must match NaN). With
/// `unit` first, values below 1 count as 1 (`assert_close_unit`): for outputs of order one.
macro_rules! against {
    (unit $what:expr, $tol:expr, $want:expr, $gpu:expr, $f:ident, $c:expr) => {
        against!(@with assert_close_unit, $what, $tol, $want, $gpu, $f, $c)
    };
    ($what:expr, $tol:expr, $want:expr, $gpu:expr, $f:ident, $c:expr) => {
        against!(@with assert_close, $what, $tol, $want, $gpu, $f, $c)
    };
    (@with $check:ident, $what:expr, $tol:expr, $want:expr, $gpu:expr, $f:ident, $c:expr) => {{
        let want: &Vec<Vec<f64>> = &$want;
        let mut runs: Vec<(String, Vec<Vec<f64>>)> = vec![
            ("cpu f64".into(), $f(&CpuBackend::<f64>::new(), $c)),
            ("cpu f32".into(), $f(&CpuBackend::<f32>::new(), $c)),
        ];
        runs.push(($gpu.describe(), $f(&$gpu, $c)));
        for (name, got) in runs {
            assert_eq!(got.len(), want.len());
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                $check(&format!("{} [{name}, output {i}]", $what), g, w, $tol);
            }
        }
    }};
}

/// `data` uploaded at element offset 3 of a larger buffer (kernels must honour view offsets).
fn at3<B: Backend>(be: &B, data: &[f64]) -> B::Tensor {
    let mut v = vec![7.0; 3];
    v.extend_from_slice(data);
    v.push(7.0);
    let full = up(be, &v, &[v.len()]);
    full.sub(3, &[data.len()])
}

/// A poisoned output at offset 3 of a larger poisoned buffer.
fn out3<B: Backend>(be: &B, n: usize) -> B::Tensor {
    poisoned(be, &[n + 4]).sub(3, &[n])
}

/// Loss weights of `seeds` seeds of `n` rows: a random valid prefix per seed with `w` = 1/valid
/// there; seed 1 has no batch (all zero) when `skip`.
fn weights(rng: &mut Rng, seeds: usize, n: usize, skip: bool) -> Vec<f64> {
    let mut w = vec![0.0; seeds * n];
    for s in 0..seeds {
        if skip && s == 1 {
            continue;
        }
        let valid = 1 + rng.below(n);
        for i in 0..valid {
            w[s * n + i] = 1.0 / valid as f64;
        }
    }
    w
}

/// Random statistics rows with integer counts and no divergence (seed 0 already diverged at
/// update 5 when `flagged`, which a later non-finite loss must not overwrite).
fn prior_stats(rng: &mut Rng, seeds: usize, flagged: bool) -> Vec<f64> {
    let mut st = vec![0.0; seeds * W];
    for s in 0..seeds {
        for j in 0..stat::COUNT {
            st[s * W + 2 * j] = rng.uniform(-2.0, 2.0);
            st[s * W + 2 * j + 1] = rng.below(4) as f64;
        }
    }
    if flagged {
        st[stat::DIVERGED_AT] = 5.0;
        st[stat::DIVERGED_WHAT] = 2.0;
        st[stat::DIVERGED_VALUE] = f64::INFINITY;
    }
    st
}

fn add(row: &mut [f64], j: usize, v: f64) {
    if v.is_finite() {
        row[2 * j] += v;
        row[2 * j + 1] += 1.0;
    }
}

fn flag(row: &mut [f64], what: f64, v: f64, update: f64) {
    if !v.is_finite() && row[stat::DIVERGED_AT] == 0.0 {
        row[stat::DIVERGED_AT] = update;
        row[stat::DIVERGED_WHAT] = what;
        row[stat::DIVERGED_VALUE] = v;
    }
}

fn nmin(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

// ---- td_target ----

struct Td {
    sh: LossShape,
    q_next: Vec<f64>,
    logp: Option<Vec<f64>>,
    log_alpha: Vec<f64>,
    rew: Vec<f64>,
    done: Vec<f64>,
    gamma: f64,
}

fn td_reference(c: &Td) -> Vec<f64> {
    let (s_, k_, n) = (c.sh.seeds, c.sh.critics, c.sh.rows);
    let mut y = vec![0.0; s_ * n];
    for s in 0..s_ {
        for i in 0..n {
            let mut q = f64::INFINITY;
            for k in 0..k_ {
                q = nmin(q, c.q_next[(s * k_ + k) * n + i]);
            }
            let soft = c.logp.as_ref().map_or(0.0, |l| c.log_alpha[s].exp() * l[s * n + i]);
            y[s * n + i] = c.rew[s * n + i] + c.gamma * (1.0 - c.done[s * n + i]) * (q - soft);
        }
    }
    y
}

fn td_case<B: Backend>(be: &B, c: &Td) -> Vec<Vec<f64>> {
    let y = out3(be, c.sh.seeds * c.sh.rows);
    let logp = c.logp.as_ref().map(|l| at3(be, l));
    let (qn, la, r, d) = (at3(be, &c.q_next), at3(be, &c.log_alpha), at3(be, &c.rew), at3(be, &c.done));
    be.td_target(&c.sh, &qn, logp.as_ref(), &la, &r, &d, c.gamma, &y);
    vec![down(be, &y)]
}

fn td_random(rng: &mut Rng, seeds: usize, critics: usize, rows: usize, soft: bool) -> Td {
    let sh = LossShape { seeds, critics, rows, act: 1 };
    let n = seeds * rows;
    Td {
        sh,
        q_next: rng.scaled(seeds * critics * rows, 10.0),
        logp: soft.then(|| rng.scaled(n, 3.0)),
        log_alpha: rng.vec(seeds),
        rew: rng.vec(n),
        done: (0..n).map(|_| (rng.below(4) == 0) as u8 as f64).collect(),
        gamma: 0.99,
    }
}

#[test]
fn td_target_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("td_target");
    for (seeds, critics, rows, soft) in [(3, 2, 37, true), (2, 1, 300, false), (1, 2, 1, false), (4, 2, 300, true)] {
        let c = td_random(&mut rng, seeds, critics, rows, soft);
        let what = format!("td_target {seeds}x{critics}x{rows} soft {soft}");
        against!(unit what, 2e-6, vec![td_reference(&c)], gpu, td_case, &c);
    }
}

// ---- squash, smooth_action ----

struct Sq {
    sh: LossShape,
    head: Vec<f64>,
    eps: Vec<f64>,
}

fn squash_reference(c: &Sq) -> Vec<Vec<f64>> {
    let (rows, ad) = (c.sh.seeds * c.sh.rows, c.sh.act);
    let (mut a, mut logp) = (vec![0.0; rows * ad], vec![0.0; rows]);
    for r in 0..rows {
        for d in 0..ad {
            let mu = c.head[r * 2 * ad + d];
            let ls = c.head[r * 2 * ad + ad + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
            let e = c.eps[r * ad + d];
            let u = mu + ls.exp() * e;
            a[r * ad + d] = u.tanh();
            // Gaussian log-density of u minus log(1 − tanh²u), written directly
            let sigma = ls.exp();
            let log_n = -0.5 * ((u - mu) / sigma).powi(2) - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
            let log_jac = (1.0 - u.tanh().powi(2)).max(1e-300).ln();
            logp[r] += log_n - if u.abs() < 15.0 { log_jac } else { (4.0f64).ln() - 2.0 * u.abs() };
        }
    }
    vec![a, logp]
}

fn squash_case<B: Backend>(be: &B, c: &Sq) -> Vec<Vec<f64>> {
    let rows = c.sh.seeds * c.sh.rows;
    let (a, logp) = (out3(be, rows * c.sh.act), out3(be, rows));
    be.squash(&c.sh, &at3(be, &c.head), &at3(be, &c.eps), &a, &logp);
    vec![down(be, &a), down(be, &logp)]
}

#[test]
fn squash_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("squash");
    for (seeds, rows, act) in [(2, 29, 3), (1, 1, 1), (3, 300, 2)] {
        let sh = LossShape { seeds, critics: 2, rows, act };
        let n = seeds * rows;
        // log σ from −25 to 5: both clamps are exercised
        let head: Vec<f64> = (0..n * 2 * act)
            .map(|i| if (i / act) % 2 == 1 { rng.uniform(-25.0, 5.0) as f32 as f64 } else { 2.0 * rng.vec(1)[0] })
            .collect();
        let c = Sq { sh, head, eps: rng.scaled(n * act, 2.0) };
        against!(unit format!("squash {seeds}x{rows}x{act}"), 2e-5, squash_reference(&c), gpu, squash_case, &c);
    }
}

fn smooth_case<B: Backend>(be: &B, c: &(Vec<f64>, Vec<f64>)) -> Vec<Vec<f64>> {
    let out = out3(be, c.0.len());
    be.smooth_action(&at3(be, &c.0), &at3(be, &c.1), 0.7, 0.5, &out);
    vec![down(be, &out)]
}

#[test]
fn smooth_action_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("smooth_action");
    for n in [1usize, 101, 3000] {
        let mu: Vec<f64> = rng.scaled(n, 1.2);
        let eps: Vec<f64> = rng.scaled(n, 3.0);
        let want: Vec<f64> =
            mu.iter().zip(&eps).map(|(m, e)| (m + (0.7 * e).clamp(-0.5, 0.5)).clamp(-1.0, 1.0)).collect();
        let c = (mu, eps);
        against!(unit format!("smooth_action n={n}"), 1e-6, vec![want], gpu, smooth_case, &c);
    }
}

// ---- critic_loss, actor_loss ----

struct Loss {
    sh: LossShape,
    q: Vec<f64>,
    y: Vec<f64>,
    logp: Option<Vec<f64>>,
    log_alpha: Vec<f64>,
    w: Vec<f64>,
    stats: Vec<f64>,
    twin_min: bool,
    update: u64,
}

fn loss_random(rng: &mut Rng, seeds: usize, critics: usize, rows: usize, soft: bool) -> Loss {
    let sh = LossShape { seeds, critics, rows, act: 1 };
    Loss {
        sh,
        q: rng.vec(seeds * critics * rows).iter().map(|x| 5.0 * x - 20.0).collect(),
        y: rng.vec(seeds * rows).iter().map(|x| 5.0 * x - 20.0).collect(),
        logp: soft.then(|| rng.scaled(seeds * rows, 2.0)),
        log_alpha: rng.vec(seeds),
        w: weights(rng, seeds, rows, seeds > 1),
        stats: prior_stats(rng, seeds, false),
        twin_min: soft,
        update: 1 + rng.below(1000) as u64,
    }
}

fn pearson(a: &[f64], b: &[f64], w: &[f64]) -> Option<f64> {
    let idx: Vec<usize> = (0..a.len()).filter(|&i| w[i] > 0.0).collect();
    if idx.len() < 2 {
        return None;
    }
    let n = idx.len() as f64;
    let (ma, mb) = (idx.iter().map(|&i| a[i]).sum::<f64>() / n, idx.iter().map(|&i| b[i]).sum::<f64>() / n);
    let cov: f64 = idx.iter().map(|&i| (a[i] - ma) * (b[i] - mb)).sum();
    let (va, vb): (f64, f64) =
        (idx.iter().map(|&i| (a[i] - ma).powi(2)).sum(), idx.iter().map(|&i| (b[i] - mb).powi(2)).sum());
    (va > 0.0 && vb > 0.0).then(|| cov / (va * vb).sqrt())
}

fn critic_reference(c: &Loss) -> Vec<Vec<f64>> {
    let (ss, kk, n) = (c.sh.seeds, c.sh.critics, c.sh.rows);
    let mut dq = vec![0.0; ss * kk * n];
    let mut st = c.stats.clone();
    for s in 0..ss {
        let w = &c.w[s * n..][..n];
        let q = |k: usize| &c.q[(s * kk + k) * n..][..n];
        let mut loss = vec![0.0; kk];
        for k in 0..kk {
            for i in 0..n {
                let e = q(k)[i] - c.y[s * n + i];
                dq[(s * kk + k) * n + i] = 2.0 * w[i] * e;
                loss[k] += w[i] * e * e;
            }
        }
        if w.iter().sum::<f64>() == 0.0 {
            continue;
        }
        let row = &mut st[s * W..][..W];
        let mean = |k: usize| (0..n).map(|i| w[i] * q(k)[i]).sum::<f64>();
        add(row, stat::Q1, mean(0));
        add(row, stat::LOSS1, loss[0]);
        if kk == 2 {
            add(row, stat::Q2, mean(1));
            add(row, stat::LOSS2, loss[1]);
            if let Some(r) = pearson(q(0), q(1), w) {
                add(row, stat::CORR, r);
            }
        }
        for (k, &l) in loss.iter().enumerate() {
            flag(row, (k + 1) as f64, l, c.update as f64);
        }
    }
    vec![dq, st]
}

fn critic_case<B: Backend>(be: &B, c: &Loss) -> Vec<Vec<f64>> {
    let dq = out3(be, c.q.len());
    let stats = at3(be, &c.stats);
    be.critic_loss(&c.sh, &at3(be, &c.q), &at3(be, &c.y), &at3(be, &c.w), &dq, &stats, c.update);
    vec![down(be, &dq), down(be, &stats)]
}

#[test]
fn critic_loss_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("critic_loss");
    for (seeds, critics, rows) in [(3, 2, 37), (2, 1, 300), (1, 2, 1), (3, 2, 700)] {
        let c = loss_random(&mut rng, seeds, critics, rows, false);
        against!(format!("critic_loss {seeds}x{critics}x{rows}"), 2e-5, critic_reference(&c), gpu, critic_case, &c);
    }
}

fn actor_reference(c: &Loss) -> Vec<Vec<f64>> {
    let (ss, kk, n) = (c.sh.seeds, c.sh.critics, c.sh.rows);
    let mut dq = vec![0.0; ss * kk * n];
    let mut st = c.stats.clone();
    for s in 0..ss {
        let w = &c.w[s * n..][..n];
        let mut loss = 0.0;
        let mut wlogp = 0.0;
        for i in 0..n {
            let q1 = c.q[s * kk * n + i];
            let pick = if c.twin_min && kk == 2 && c.q[(s * kk + 1) * n + i] < q1 { 1 } else { 0 };
            dq[(s * kk + pick) * n + i] = -w[i];
            loss -= w[i] * c.q[(s * kk + pick) * n + i];
            if let Some(l) = &c.logp {
                wlogp += w[i] * l[s * n + i];
            }
        }
        if w.iter().sum::<f64>() == 0.0 {
            continue;
        }
        let row = &mut st[s * W..][..W];
        if c.logp.is_some() {
            loss += c.log_alpha[s].exp() * wlogp;
            add(row, stat::ENTROPY, -wlogp);
        }
        add(row, stat::ACTOR, loss);
        flag(row, 3.0, loss, c.update as f64);
    }
    vec![dq, st]
}

fn actor_case<B: Backend>(be: &B, c: &Loss) -> Vec<Vec<f64>> {
    let dq = out3(be, c.q.len());
    let stats = at3(be, &c.stats);
    let logp = c.logp.as_ref().map(|l| at3(be, l));
    let (q, la, w) = (at3(be, &c.q), at3(be, &c.log_alpha), at3(be, &c.w));
    be.actor_loss(&c.sh, &q, logp.as_ref(), &la, &w, c.twin_min, &dq, &stats, c.update);
    vec![down(be, &dq), down(be, &stats)]
}

#[test]
fn actor_loss_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("actor_loss");
    for (seeds, critics, rows, soft) in [(3, 2, 37, true), (2, 2, 300, false), (2, 1, 300, false), (1, 2, 1, true)] {
        let c = loss_random(&mut rng, seeds, critics, rows, soft);
        let what = format!("actor_loss {seeds}x{critics}x{rows} sac {soft}");
        against!(what, 2e-5, actor_reference(&c), gpu, actor_case, &c);
    }
}

// ---- actor_grad ----

struct Grad {
    sh: LossShape,
    dxa: Vec<f64>,
    sac: Option<(Vec<f64>, Vec<f64>, Vec<f64>)>,
    log_alpha: Vec<f64>,
    w: Vec<f64>,
}

fn grad_reference(c: &Grad) -> Vec<f64> {
    let (ss, kk, n, ad) = (c.sh.seeds, c.sh.critics, c.sh.rows, c.sh.act);
    let da = |s: usize, i: usize, d: usize| (0..kk).map(|k| c.dxa[((s * kk + k) * n + i) * ad + d]).sum::<f64>();
    let Some((head, eps, a)) = &c.sac else {
        return (0..ss * n * ad).map(|e| da(e / (n * ad), (e / ad) % n, e % ad)).collect();
    };
    // L = Σ_i w_i (α logπ_i) + (terms whose gradient in a is da); by the chain rule through
    // a = tanh(u), u = μ + σε, logπ = Σ log N(u; μ, σ) − log(1 − a²) with σ = exp(log σ):
    let mut out = vec![0.0; ss * n * 2 * ad];
    for s in 0..ss {
        let al = c.log_alpha[s].exp();
        for i in 0..n {
            let r = s * n + i;
            for d in 0..ad {
                let ai = a[r * ad + d];
                let raw = head[r * 2 * ad + ad + d];
                // ∂logπ/∂u = 2a (log N depends on u − μ = σε only through ε, which is fixed)
                let du = da(s, i, d) * (1.0 - ai * ai) + al * c.w[r] * 2.0 * ai;
                out[r * 2 * ad + d] = du;
                let clamped = !(LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                // ∂u/∂logσ = σε; ∂logπ/∂logσ at fixed u-dependence = −1
                out[r * 2 * ad + ad + d] = if clamped { 0.0 } else { du * raw.exp() * eps[r * ad + d] - al * c.w[r] };
            }
        }
    }
    out
}

fn grad_case<B: Backend>(be: &B, c: &Grad) -> Vec<Vec<f64>> {
    let width = if c.sac.is_some() { 2 } else { 1 };
    let dout = out3(be, c.sh.seeds * c.sh.rows * c.sh.act * width);
    let dxa = at3(be, &c.dxa);
    match &c.sac {
        None => be.actor_grad(&c.sh, &dxa, None, &dout),
        Some((head, eps, a)) => {
            let (h, e, at, la, w) = (at3(be, head), at3(be, eps), at3(be, a), at3(be, &c.log_alpha), at3(be, &c.w));
            be.actor_grad(&c.sh, &dxa, Some(SacGrad { head: &h, eps: &e, a: &at, log_alpha: &la, w: &w }), &dout);
        }
    }
    vec![down(be, &dout)]
}

#[test]
fn actor_grad_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("actor_grad");
    for (seeds, critics, rows, act, sac) in
        [(3, 2, 37, 2, true), (2, 1, 300, 1, false), (2, 2, 41, 3, false), (1, 2, 1, 1, true)]
    {
        let sh = LossShape { seeds, critics, rows, act };
        let n = seeds * rows;
        let sac = sac.then(|| {
            let head: Vec<f64> = (0..n * 2 * act)
                .map(|i| if (i / act) % 2 == 1 { rng.uniform(-24.0, 4.0) as f32 as f64 } else { rng.vec(1)[0] })
                .collect();
            (head, rng.vec(n * act), rng.scaled(n * act, 0.99))
        });
        let c = Grad {
            sh,
            dxa: rng.vec(seeds * critics * rows * act),
            sac,
            log_alpha: rng.vec(seeds),
            w: weights(&mut rng, seeds, rows, false),
        };
        let what = format!("actor_grad {seeds}x{critics}x{rows}x{act}");
        against!(what, 2e-5, vec![grad_reference(&c)], gpu, grad_case, &c);
    }
}

// ---- alpha_step ----

struct Alpha {
    sh: LossShape,
    logp: Vec<f64>,
    w: Vec<f64>,
    log_alpha: Vec<f64>,
    opt: Vec<f64>,
    stats: Vec<f64>,
    step: AlphaStep,
}

fn alpha_reference(c: &Alpha) -> Vec<Vec<f64>> {
    let n = c.sh.rows;
    let (mut la, mut opt, mut st) = (c.log_alpha.clone(), c.opt.clone(), c.stats.clone());
    for s in 0..c.sh.seeds {
        let w = &c.w[s * n..][..n];
        if w.iter().sum::<f64>() == 0.0 {
            continue;
        }
        let g: f64 = (0..n).map(|i| w[i] * (-c.logp[s * n + i] - c.step.target_entropy)).sum();
        let row = &mut st[s * W..][..W];
        add(row, stat::ALPHA_LOSS, la[s] * g);
        if c.step.autotune {
            // torch.optim.Adam on one scalar: (m, v, step count)
            let o = &mut opt[3 * s..][..3];
            o[0] = 0.9 * o[0] + 0.1 * g;
            o[1] = 0.999 * o[1] + 0.001 * g * g;
            o[2] += 1.0;
            let t = o[2] as i32;
            let (mh, vh) = (o[0] / (1.0 - 0.9f64.powi(t)), o[1] / (1.0 - 0.999f64.powi(t)));
            la[s] -= c.step.lr * mh / (vh.sqrt() + 1e-8);
        }
        add(row, stat::ALPHA, la[s].exp());
    }
    vec![la, opt, st]
}

fn alpha_case<B: Backend>(be: &B, c: &Alpha) -> Vec<Vec<f64>> {
    let (la, opt, st) = (at3(be, &c.log_alpha), at3(be, &c.opt), at3(be, &c.stats));
    be.alpha_step(&c.sh, &at3(be, &c.logp), &at3(be, &c.w), &la, &opt, &st, c.step);
    vec![down(be, &la), down(be, &opt), down(be, &st)]
}

#[test]
fn alpha_step_matches_reference() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("alpha_step");
    for (seeds, rows, autotune) in [(3, 37, true), (2, 300, false), (1, 1, true), (3, 700, true)] {
        let opt: Vec<f64> = (0..seeds).flat_map(|_| [0.1 * rng.vec(1)[0], 0.01, rng.below(6) as f64]).collect();
        let c = Alpha {
            sh: LossShape { seeds, critics: 2, rows, act: 2 },
            logp: rng.scaled(seeds * rows, 3.0),
            w: weights(&mut rng, seeds, rows, seeds > 1),
            log_alpha: rng.vec(seeds),
            opt,
            stats: prior_stats(&mut rng, seeds, false),
            step: AlphaStep { lr: 3e-4, target_entropy: -2.0, autotune },
        };
        let what = format!("alpha_step {seeds}x{rows} autotune {autotune}");
        against!(what, 2e-5, alpha_reference(&c), gpu, alpha_case, &c);
    }
}

// ---- randn_streams ----

fn streams_case<B: Backend>(be: &B, c: &(Vec<u64>, usize, u64)) -> Vec<Vec<f64>> {
    let (keys, len, ctr) = c;
    let kw: Vec<f64> = keys.iter().flat_map(|&k| key_words(k)).collect();
    let out = out3(be, keys.len() * len);
    be.randn_streams(&out, &at3(be, &kw), *ctr);
    // each row is the seed's own stream, as `randn` draws it
    let mut rows = vec![down(be, &out)];
    for &k in keys {
        let one = poisoned(be, &[*len]);
        be.randn(&one, k, *ctr);
        rows.push(down(be, &one));
    }
    rows
}

#[test]
fn randn_streams_give_each_seed_its_own_stream() {
    let gpu = test_gpu();
    let mut rng = Rng::fresh("randn_streams");
    for (seeds, len) in [(3usize, 37usize), (1, 1), (5, 1000)] {
        let keys: Vec<u64> = (0..seeds).map(|_| rng.next_u64()).collect();
        let ctr = (rng.next_u64() >> 20) | (1 << 32);
        let c = (keys, len, ctr);
        let want = streams_case(&CpuBackend::<f64>::new(), &c);
        let flat: Vec<f64> = want[1..].concat();
        assert_eq!(want[0], flat, "rows are the seeds' streams");
        against!(unit format!("randn_streams {seeds}x{len}"), 2e-5, want, gpu, streams_case, &c);
    }
}

// ---- NaN inputs stay visible ----

fn nan_case<B: Backend>(be: &B, _: &()) -> Vec<Vec<f64>> {
    let (seeds, n) = (2, 5);
    let sh = LossShape { seeds, critics: 2, rows: n, act: 1 };
    let nan_at = |len: usize, at: usize| -> Vec<f64> {
        (0..len).map(|i| if i == at { f64::NAN } else { 0.25 + 0.01 * i as f64 }).collect()
    };
    let w: Vec<f64> = vec![1.0 / n as f64; seeds * n];
    let mut outs = Vec::new();
    // td_target: a NaN critic wins the minimum
    let y = poisoned(be, &[seeds * n]);
    let zeros = up(be, &vec![0.0; seeds * n], &[seeds * n]);
    let la = up(be, &[0.0, 0.0], &[2]);
    be.td_target(&sh, &up(be, &nan_at(2 * seeds * n, n + 2), &[20]), None, &la, &zeros, &zeros, 0.9, &y);
    outs.push(down(be, &y));
    // squash: NaN log σ (no clamp may hide it)
    let (a, logp) = (poisoned(be, &[seeds * n]), poisoned(be, &[seeds * n]));
    be.squash(&sh, &up(be, &nan_at(2 * seeds * n, 3), &[20]), &up(be, &w, &[10]), &a, &logp);
    outs.push(down(be, &a));
    outs.push(down(be, &logp));
    let o = poisoned(be, &[seeds * n]);
    be.smooth_action(&up(be, &nan_at(seeds * n, 4), &[10]), &up(be, &w, &[10]), 0.2, 0.5, &o);
    outs.push(down(be, &o));
    // critic_loss: a NaN Q reaches its gradient and flags seed 1 at update 9 (seed 0's earlier
    // flag at update 5 stays)
    let dq = poisoned(be, &[2 * seeds * n]);
    let stats = up(be, &prior_stats(&mut Rng::seeded(1), seeds, true), &[seeds * W]);
    let yv = up(be, &vec![0.1; seeds * n], &[10]);
    let wt = up(be, &w, &[10]);
    be.critic_loss(&sh, &up(be, &nan_at(2 * seeds * n, 2 * n + 1), &[20]), &yv, &wt, &dq, &stats, 9);
    outs.push(down(be, &dq));
    // the flag columns of both seeds' rows, from seed 0's DIVERGED_AT on
    outs.push(down(be, &stats)[stat::DIVERGED_AT..2 * W].to_vec());
    // actor_loss: a NaN Q of the chosen critic makes the loss non-finite
    let dqa = poisoned(be, &[2 * seeds * n]);
    let st2 = be.zeros(&[seeds * W]);
    be.actor_loss(&sh, &up(be, &nan_at(2 * seeds * n, 1), &[20]), None, &la, &wt, false, &dqa, &st2, 4);
    outs.push(down(be, &st2)[stat::DIVERGED_AT..stat::DIVERGED_AT + 3].to_vec());
    outs
}

#[test]
fn nan_inputs_stay_visible() {
    let gpu = test_gpu();
    let want = nan_case(&CpuBackend::<f64>::new(), &());
    for (i, o) in want.iter().enumerate() {
        assert!(o.iter().any(|v| v.is_nan()), "output {i} lost the NaN: {o:?}");
    }
    // seed 0 keeps its first divergence (update 5, critic 2); seed 1 records update 9, critic 1
    let flags = &want[5];
    assert_eq!((flags[0], flags[1]), (5.0, 2.0), "{flags:?}");
    assert_eq!((flags[W], flags[W + 1]), (9.0, 1.0), "{flags:?}");
    assert_eq!((want[6][0], want[6][1]), (4.0, 3.0), "actor loss flag: {:?}", want[6]);
    against!("NaN propagation", 1e-5, want, gpu, nan_case, &());
}
