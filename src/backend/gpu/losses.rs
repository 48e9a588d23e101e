//! `shaders/losses.wgsl`: the loss algebra of an update (see `backend::losses`).

use super::{no_alias, GpuBackend, GpuTensor};
use crate::backend::losses::{AlphaStep, LossShape, SacGrad};
use crate::backend::TensorView;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    seeds: u32,
    critics: u32,
    rows: u32,
    act: u32,
    flags: u32,
    update: u32,
    pad0: u32,
    pad1: u32,
    /// Element offsets of the entry's tensors, in its documented order.
    o: [u32; 8],
    f: [f32; 4],
}

fn params(sh: &LossShape, tensors: &[&GpuTensor]) -> Params {
    let mut o = [0u32; 8];
    for (slot, t) in o.iter_mut().zip(tensors) {
        *slot = t.off();
    }
    Params {
        seeds: sh.seeds as u32,
        critics: sh.critics as u32,
        rows: sh.rows as u32,
        act: sh.act as u32,
        o,
        ..Default::default()
    }
}

/// The update number a statistic records (exact in f32 up to 2^24).
fn update_no(update: u64) -> u32 {
    assert!(update < 1 << 24, "update {update}: the divergence flag stores update numbers below 2^24");
    update as u32
}

/// One dispatch of `entry` with the fixed layout (six reads, three outputs; None binds a dummy).
fn launch(
    be: &GpuBackend,
    entry: &'static str,
    reads: [Option<&GpuTensor>; 6],
    writes: [Option<&GpuTensor>; 3],
    p: &Params,
    groups: [u32; 3],
) {
    let outs: Vec<&GpuTensor> = writes.iter().flatten().copied().collect();
    for (i, w) in outs.iter().enumerate() {
        let ins: Vec<&GpuTensor> = reads.iter().flatten().copied().chain(outs[i + 1..].iter().copied()).collect();
        no_alias(entry, w, &ins);
    }
    let dummies = [&be.dummy, &be.dummy2, &be.dummy3];
    let mut bufs: Vec<&GpuTensor> = reads.iter().map(|r| r.unwrap_or(&be.dummy)).collect();
    bufs.extend(writes.iter().enumerate().map(|(i, w)| w.unwrap_or(dummies[i])));
    be.dispatch(GpuBackend::kernel_key("losses.wgsl", entry, 6, 3), &bufs, p, groups);
}

fn per_seed(sh: &LossShape) -> [u32; 3] {
    [sh.seeds as u32, 1, 1]
}

#[allow(clippy::too_many_arguments)]
pub(super) fn td_target(
    be: &GpuBackend,
    sh: &LossShape,
    q_next: &GpuTensor,
    logp: Option<&GpuTensor>,
    log_alpha: &GpuTensor,
    rew: &GpuTensor,
    done: &GpuTensor,
    gamma: f64,
    y: &GpuTensor,
) {
    let op = "td_target";
    sh.check_td_target(q_next, logp, log_alpha, [rew, done, y]);
    let lp = logp.unwrap_or(&be.dummy);
    let mut p = params(sh, &[q_next, lp, log_alpha, rew, done, y]);
    p.flags = logp.is_some() as u32;
    p.f[0] = gamma as f32;
    let reads = [Some(q_next), logp, Some(log_alpha), Some(rew), Some(done), None];
    launch(be, op, reads, [Some(y), None, None], &p, be.grid_1d(sh.seeds * sh.rows, 256));
}

pub(super) fn squash(
    be: &GpuBackend,
    sh: &LossShape,
    head: &GpuTensor,
    eps: &GpuTensor,
    a: &GpuTensor,
    logp: &GpuTensor,
) {
    let op = "squash";
    sh.check_squash(head, eps, a, logp);
    let p = params(sh, &[head, eps, a, logp]);
    let reads = [Some(head), Some(eps), None, None, None, None];
    launch(be, op, reads, [Some(a), Some(logp), None], &p, be.grid_1d(sh.seeds * sh.rows, 256));
}

pub(super) fn smooth_action(be: &GpuBackend, mu: &GpuTensor, eps: &GpuTensor, noise: f64, clip: f64, out: &GpuTensor) {
    assert!(mu.len() == eps.len() && mu.len() == out.len(), "smooth_action: lengths differ");
    let sh = LossShape { seeds: 1, critics: 1, rows: mu.len(), act: 1 };
    let mut p = params(&sh, &[mu, eps, out]);
    p.f[0] = noise as f32;
    p.f[1] = clip as f32;
    let reads = [Some(mu), Some(eps), None, None, None, None];
    launch(be, "smooth_action", reads, [Some(out), None, None], &p, be.grid_1d(mu.len(), 256));
}

#[allow(clippy::too_many_arguments)]
pub(super) fn critic_loss(
    be: &GpuBackend,
    sh: &LossShape,
    q: &GpuTensor,
    y: &GpuTensor,
    w: &GpuTensor,
    dq: &GpuTensor,
    stats: &GpuTensor,
    update: u64,
) {
    let op = "critic_loss";
    sh.check_critic_loss(q, y, w, dq, stats);
    let mut p = params(sh, &[q, y, w, dq, stats]);
    p.update = update_no(update);
    let reads = [Some(q), Some(y), Some(w), None, None, None];
    launch(be, op, reads, [Some(dq), Some(stats), None], &p, per_seed(sh));
}

#[allow(clippy::too_many_arguments)]
pub(super) fn actor_loss(
    be: &GpuBackend,
    sh: &LossShape,
    qa: &GpuTensor,
    logp: Option<&GpuTensor>,
    log_alpha: &GpuTensor,
    w: &GpuTensor,
    twin_min: bool,
    dqa: &GpuTensor,
    stats: &GpuTensor,
    update: u64,
) {
    let op = "actor_loss";
    sh.check_actor_loss(qa, logp, log_alpha, w, dqa, stats);
    let mut p = params(sh, &[qa, logp.unwrap_or(&be.dummy), log_alpha, w, dqa, stats]);
    p.flags = logp.is_some() as u32 | (twin_min as u32) << 1;
    p.update = update_no(update);
    let reads = [Some(qa), logp, Some(log_alpha), Some(w), None, None];
    launch(be, op, reads, [Some(dqa), Some(stats), None], &p, per_seed(sh));
}

pub(super) fn actor_grad(
    be: &GpuBackend,
    sh: &LossShape,
    dxa: &GpuTensor,
    sac: Option<SacGrad<'_, GpuTensor>>,
    dout: &GpuTensor,
) {
    let op = "actor_grad";
    sh.check_actor_grad(dxa, sac.as_ref(), dout);
    let d = &be.dummy;
    let (mut p, reads) = match &sac {
        None => (params(sh, &[dxa, d, d, d, d, d, dout]), [Some(dxa), None, None, None, None, None]),
        Some(g) => (
            params(sh, &[dxa, g.head, g.eps, g.a, g.log_alpha, g.w, dout]),
            [Some(dxa), Some(g.head), Some(g.eps), Some(g.a), Some(g.log_alpha), Some(g.w)],
        ),
    };
    p.flags = sac.is_some() as u32;
    launch(be, op, reads, [Some(dout), None, None], &p, be.grid_1d(sh.seeds * sh.rows * sh.act, 256));
}

#[allow(clippy::too_many_arguments)]
pub(super) fn alpha_step(
    be: &GpuBackend,
    sh: &LossShape,
    logp: &GpuTensor,
    w_alpha: &GpuTensor,
    log_alpha: &GpuTensor,
    alpha_opt: &GpuTensor,
    stats: &GpuTensor,
    step: AlphaStep,
) {
    let op = "alpha_step";
    sh.check_alpha_step(logp, w_alpha, log_alpha, alpha_opt, stats);
    let mut p = params(sh, &[logp, w_alpha, log_alpha, alpha_opt, stats]);
    p.flags = step.autotune as u32;
    p.f[0] = step.lr as f32;
    p.f[1] = step.target_entropy as f32;
    let reads = [Some(logp), Some(w_alpha), None, None, None, None];
    launch(be, op, reads, [Some(log_alpha), Some(stats), Some(alpha_opt)], &p, per_seed(sh));
}
