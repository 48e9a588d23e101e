//! CPU twins of `shaders/losses.wgsl` (see `backend::losses`): plain loops in f64 over the
//! inputs, results rounded to the backend's element type. Per seed, sums run over the rows
//! in order, so a seed's values do not depend on the other seeds of a batch.

use super::{no_alias, CpuTensor};
use crate::backend::losses::{squash_row, stat, AlphaStep, LossShape, SacGrad, LOG_STD_MAX, LOG_STD_MIN};
use crate::backend::{Scalar, TensorView};

fn get<T: Scalar>(t: &CpuTensor<T>) -> Vec<f64> {
    t.r()[t.range()].iter().map(|x| x.to_f64()).collect()
}

fn put<T: Scalar>(t: &CpuTensor<T>, v: &[f64]) {
    let r = t.range();
    t.w()[r].iter_mut().zip(v).for_each(|(o, &x)| *o = T::from_f64(x));
}

/// NaN-propagating minimum (f64::min would hide a NaN critic).
fn nan_min(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

/// Add `v` to statistic `j` of one seed's row when it is finite.
fn add_stat(row: &mut [f64], j: usize, v: f64) {
    if v.is_finite() {
        row[2 * j] += v;
        row[2 * j + 1] += 1.0;
    }
}

/// Record the first non-finite loss of a seed.
fn flag(row: &mut [f64], what: usize, v: f64, update: u64) {
    if !v.is_finite() && row[stat::DIVERGED_AT] == 0.0 {
        row[stat::DIVERGED_AT] = update as f64;
        row[stat::DIVERGED_WHAT] = what as f64;
        row[stat::DIVERGED_VALUE] = v;
    }
}

pub(super) fn randn_streams<T: Scalar>(out: &CpuTensor<T>, keys: &CpuTensor<T>, counter: u64) {
    let k = get(keys);
    let seeds = k.len() / 4;
    assert!(seeds > 0 && k.len() == 4 * seeds, "randn_streams: keys {:?} must be [S, 4]", keys.shape());
    assert_eq!(out.len() % seeds, 0, "randn_streams: out {:?} is not [{seeds}, L]", out.shape());
    let len = out.len() / seeds;
    for s in 0..seeds {
        let key = crate::backend::losses::key_from_words(&k[4 * s..]);
        super::randn_into::<T>(&mut out.w()[out.offset + s * len..][..len], key, counter);
    }
}

#[allow(clippy::too_many_arguments)]
pub(super) fn td_target<T: Scalar>(
    sh: &LossShape,
    q_next: &CpuTensor<T>,
    logp: Option<&CpuTensor<T>>,
    log_alpha: &CpuTensor<T>,
    rew: &CpuTensor<T>,
    done: &CpuTensor<T>,
    gamma: f64,
    y: &CpuTensor<T>,
) {
    let op = "td_target";
    sh.check_td_target(q_next, logp, log_alpha, [rew, done, y]);
    no_alias(op, y, &[q_next, log_alpha, rew, done]);
    if let Some(l) = logp {
        no_alias(op, y, &[l]);
    }
    let (qn, la, r, d) = (get(q_next), get(log_alpha), get(rew), get(done));
    let lp = logp.map(get);
    let (k, n, g) = (sh.critics, sh.rows, gamma);
    let mut out = vec![0.0; sh.seeds * n];
    for s in 0..sh.seeds {
        let alpha = la[s].exp();
        for i in 0..n {
            let qmin = (0..k).map(|c| qn[(s * k + c) * n + i]).fold(f64::INFINITY, nan_min);
            let soft = lp.as_ref().map_or(0.0, |l| alpha * l[s * n + i]);
            out[s * n + i] = r[s * n + i] + g * (1.0 - d[s * n + i]) * (qmin - soft);
        }
    }
    put(y, &out);
}

pub(super) fn squash<T: Scalar>(
    sh: &LossShape,
    head: &CpuTensor<T>,
    eps: &CpuTensor<T>,
    a: &CpuTensor<T>,
    logp: &CpuTensor<T>,
) {
    let op = "squash";
    sh.check_squash(head, eps, a, logp);
    no_alias(op, a, &[head, eps, logp]);
    no_alias(op, logp, &[head, eps]);
    let (h, e, ad) = (get(head), get(eps), sh.act);
    let rows = sh.seeds * sh.rows;
    let (mut av, mut lp) = (vec![0.0; rows * ad], vec![0.0; rows]);
    for i in 0..rows {
        lp[i] = squash_row(&h[i * 2 * ad..][..2 * ad], &e[i * ad..][..ad], &mut av[i * ad..][..ad]);
    }
    put(a, &av);
    put(logp, &lp);
}

pub(super) fn smooth_action<T: Scalar>(
    mu: &CpuTensor<T>,
    eps: &CpuTensor<T>,
    noise: f64,
    clip: f64,
    out: &CpuTensor<T>,
) {
    assert!(mu.len() == eps.len() && mu.len() == out.len(), "smooth_action: lengths differ");
    no_alias("smooth_action", out, &[mu, eps]);
    let (m, e) = (get(mu), get(eps));
    let (s, c) = (noise, clip);
    let v: Vec<f64> = m.iter().zip(&e).map(|(&m, &e)| (m + (s * e).clamp(-c, c)).clamp(-1.0, 1.0)).collect();
    put(out, &v);
}

/// Pearson correlation over the cells with `w > 0`; None without variance.
fn pearson(a: &[f64], b: &[f64], w: &[f64]) -> Option<f64> {
    let idx: Vec<usize> = (0..a.len()).filter(|&i| w[i] > 0.0).collect();
    let n = idx.len() as f64;
    if n < 2.0 {
        return None;
    }
    let ma = idx.iter().map(|&i| a[i]).sum::<f64>() / n;
    let mb = idx.iter().map(|&i| b[i]).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for &i in &idx {
        sab += (a[i] - ma) * (b[i] - mb);
        saa += (a[i] - ma).powi(2);
        sbb += (b[i] - mb).powi(2);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

#[allow(clippy::too_many_arguments)]
pub(super) fn critic_loss<T: Scalar>(
    sh: &LossShape,
    q: &CpuTensor<T>,
    y: &CpuTensor<T>,
    w: &CpuTensor<T>,
    dq: &CpuTensor<T>,
    stats: &CpuTensor<T>,
    update: u64,
) {
    let op = "critic_loss";
    sh.check_critic_loss(q, y, w, dq, stats);
    no_alias(op, dq, &[q, y, w, stats]);
    no_alias(op, stats, &[q, y, w]);
    let (qv, yv, wv, mut st) = (get(q), get(y), get(w), get(stats));
    let (k, n) = (sh.critics, sh.rows);
    let mut d = vec![0.0; qv.len()];
    for s in 0..sh.seeds {
        let ws = &wv[s * n..][..n];
        let mut losses = vec![0.0; k];
        for (c, loss) in losses.iter_mut().enumerate() {
            let m = s * k + c;
            for i in 0..n {
                let e = qv[m * n + i] - yv[s * n + i];
                *loss += ws[i] * e * e;
                d[m * n + i] = 2.0 * ws[i] * e;
            }
        }
        if ws.iter().sum::<f64>() <= 0.0 {
            continue; // no batch for this seed
        }
        let row = &mut st[s * stat::WIDTH..][..stat::WIDTH];
        let mean = |c: usize| (0..n).map(|i| ws[i] * qv[(s * k + c) * n + i]).sum::<f64>();
        add_stat(row, stat::Q1, mean(0));
        add_stat(row, stat::LOSS1, losses[0]);
        if k == 2 {
            add_stat(row, stat::Q2, mean(1));
            add_stat(row, stat::LOSS2, losses[1]);
            if let Some(r) = pearson(&qv[s * k * n..][..n], &qv[(s * k + 1) * n..][..n], ws) {
                add_stat(row, stat::CORR, r);
            }
        }
        for (c, &l) in losses.iter().enumerate() {
            flag(row, c + 1, l, update);
        }
    }
    put(dq, &d);
    put(stats, &st);
}

#[allow(clippy::too_many_arguments)]
pub(super) fn actor_loss<T: Scalar>(
    sh: &LossShape,
    qa: &CpuTensor<T>,
    logp: Option<&CpuTensor<T>>,
    log_alpha: &CpuTensor<T>,
    w: &CpuTensor<T>,
    twin_min: bool,
    dqa: &CpuTensor<T>,
    stats: &CpuTensor<T>,
    update: u64,
) {
    let op = "actor_loss";
    sh.check_actor_loss(qa, logp, log_alpha, w, dqa, stats);
    if let Some(l) = logp {
        no_alias(op, dqa, &[l]);
        no_alias(op, stats, &[l]);
    }
    no_alias(op, dqa, &[qa, log_alpha, w, stats]);
    no_alias(op, stats, &[qa, log_alpha, w]);
    let (qv, la, wv, mut st) = (get(qa), get(log_alpha), get(w), get(stats));
    let lp = logp.map(get);
    let (k, n) = (sh.critics, sh.rows);
    let mut d = vec![0.0; qv.len()];
    for s in 0..sh.seeds {
        let ws = &wv[s * n..][..n];
        let mut q_sum = 0.0;
        for i in 0..n {
            let (q1, q2) = (qv[s * k * n + i], if k == 2 { qv[(s * k + 1) * n + i] } else { 0.0 });
            let c = if twin_min && k == 2 && q2 < q1 { 1 } else { 0 };
            d[(s * k + c) * n + i] = -ws[i];
            q_sum += ws[i] * qv[(s * k + c) * n + i];
        }
        if ws.iter().sum::<f64>() <= 0.0 {
            continue;
        }
        let row = &mut st[s * stat::WIDTH..][..stat::WIDTH];
        let mut loss = -q_sum;
        if let Some(l) = &lp {
            let lw: f64 = (0..n).map(|i| ws[i] * l[s * n + i]).sum();
            loss += la[s].exp() * lw;
            add_stat(row, stat::ENTROPY, -lw);
        }
        add_stat(row, stat::ACTOR, loss);
        flag(row, 3, loss, update);
    }
    put(dqa, &d);
    put(stats, &st);
}

pub(super) fn actor_grad<T: Scalar>(
    sh: &LossShape,
    dxa: &CpuTensor<T>,
    sac: Option<SacGrad<'_, CpuTensor<T>>>,
    dout: &CpuTensor<T>,
) {
    let op = "actor_grad";
    let (k, n, ad) = (sh.critics, sh.rows, sh.act);
    sh.check_actor_grad(dxa, sac.as_ref(), dout);
    no_alias(op, dout, &[dxa]);
    let dx = get(dxa);
    // da: the sum over the seed's critics
    let mut da = vec![0.0; sh.seeds * n * ad];
    for s in 0..sh.seeds {
        for c in 0..k {
            let src = &dx[(s * k + c) * n * ad..][..n * ad];
            da[s * n * ad..][..n * ad].iter_mut().zip(src).for_each(|(d, x)| *d += x);
        }
    }
    let Some(g) = sac else {
        put(dout, &da);
        return;
    };
    no_alias(op, dout, &[g.head, g.eps, g.a, g.log_alpha, g.w]);
    let (head, eps, a, la, w) = (get(g.head), get(g.eps), get(g.a), get(g.log_alpha), get(g.w));
    let mut out = vec![0.0; sh.seeds * n * 2 * ad];
    // through a = tanh(u), u = μ + σ ε and log π(a): ∂logπ/∂u = 2a, ∂logπ/∂logσ (fixed u) = −1,
    // ∂u/∂logσ = σ ε
    for (s, la) in la.iter().enumerate() {
        let al = la.exp();
        for i in s * n..(s + 1) * n {
            for d in 0..ad {
                let ai = a[i * ad + d];
                let raw = head[i * 2 * ad + ad + d];
                let du = da[i * ad + d] * (1.0 - ai * ai) + al * w[i] * 2.0 * ai;
                out[i * 2 * ad + d] = du;
                let inside = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                out[i * 2 * ad + ad + d] = if inside { du * raw.exp() * eps[i * ad + d] - al * w[i] } else { 0.0 };
            }
        }
    }
    put(dout, &out);
}

#[allow(clippy::too_many_arguments)]
pub(super) fn alpha_step<T: Scalar>(
    sh: &LossShape,
    logp: &CpuTensor<T>,
    w_alpha: &CpuTensor<T>,
    log_alpha: &CpuTensor<T>,
    alpha_opt: &CpuTensor<T>,
    stats: &CpuTensor<T>,
    step: AlphaStep,
) {
    let op = "alpha_step";
    sh.check_alpha_step(logp, w_alpha, log_alpha, alpha_opt, stats);
    for out in [log_alpha, alpha_opt, stats] {
        no_alias(op, out, &[logp, w_alpha]);
    }
    let (lp, wa, mut la, mut opt, mut st) = (get(logp), get(w_alpha), get(log_alpha), get(alpha_opt), get(stats));
    let n = sh.rows;
    let h = step.target_entropy;
    for s in 0..sh.seeds {
        let ws = &wa[s * n..][..n];
        if ws.iter().sum::<f64>() <= 0.0 {
            continue;
        }
        let g: f64 = (0..n).map(|i| ws[i] * (-lp[s * n + i] - h)).sum();
        let row = &mut st[s * stat::WIDTH..][..stat::WIDTH];
        add_stat(row, stat::ALPHA_LOSS, la[s] * g);
        if step.autotune {
            let o = &mut opt[3 * s..][..3];
            o[2] += 1.0;
            o[0] = 0.9 * o[0] + 0.1 * g;
            o[1] = 0.999 * o[1] + 0.001 * g * g;
            let k = o[2] as i32;
            let mh = o[0] / (1.0 - 0.9f64.powi(k));
            let vh = o[1] / (1.0 - 0.999f64.powi(k));
            la[s] -= step.lr * mh / (vh.sqrt() + 1e-8);
        }
        add_stat(row, stat::ALPHA, la[s].exp());
    }
    put(log_alpha, &la);
    put(alpha_opt, &opt);
    put(stats, &st);
}
