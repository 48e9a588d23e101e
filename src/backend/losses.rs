//! The loss algebra of an update as backend ops (`shaders/losses.wgsl`, CPU twins in
//! `cpu/losses.rs`): TD targets, the squashed Gaussian, TD3's smoothed target actions, the
//! critic and actor losses with their gradients, the temperature step and the statistics of
//! an evaluation window. With these, an update never waits for the host.
//!
//! Every op works on all seeds at once. Shapes, with `S` seeds, `K` critics per seed, `n` rows
//! per seed (`T·B` cells) and `A` action dimensions:
//!
//! | tensor | shape | content |
//! |---|---|---|
//! | `q`, `q_next`, `dq` | `[S·K, n]` | critic outputs (module `s·K + k`) and their gradients |
//! | `y`, `rew`, `done`, `logp`, `w` | `[S, n]` | per-cell values; `w` = mask / valid cells, so `Σ w = 1` for a seed with a batch and 0 for one without |
//! | `head` | `[S, n, 2A]` | a Gaussian actor's output (mean, log σ) |
//! | `eps`, `a` | `[S, n, A]` | noise, actions |
//! | `log_alpha` | `[S]` | log of the temperature |
//! | `alpha_opt` | `[S, 3]` | Adam's (m, v, step count) of log α |
//! | `stats` | `[S, stat::WIDTH]` | the window's statistics (see [`stat`]) |
//!
//! A seed whose weights sum to 0 (no batch this update) adds nothing to its statistics and its
//! temperature does not step.

use super::TensorView;

/// Log σ of the Gaussian actor is clamped to this range (the reference's LOG_STD_MIN/MAX).
pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;

/// Columns of the statistics tensor. Statistic `j` keeps its sum over the window's updates in
/// column `2j` and the number of updates that gave a finite value in `2j + 1` (so a window
/// mean skips non-finite updates, and a statistic an update did not compute, like TD3's
/// delayed actor loss, is averaged over the updates that did).
pub mod stat {
    /// Masked mean of Q1 over the batch.
    pub const Q1: usize = 0;
    pub const Q2: usize = 1;
    /// Pearson correlation of Q1 and Q2 over valid cells (not counted without variance).
    pub const CORR: usize = 2;
    pub const LOSS1: usize = 3;
    pub const LOSS2: usize = 4;
    pub const ACTOR: usize = 5;
    /// Temperature after the update.
    pub const ALPHA: usize = 6;
    pub const ALPHA_LOSS: usize = 7;
    /// `−masked-mean(log π)` of the actor's fresh sample.
    pub const ENTROPY: usize = 8;
    pub const COUNT: usize = 9;
    /// The update (1-based) at which a loss first became non-finite; 0 while none did.
    pub const DIVERGED_AT: usize = 18;
    /// Which: 1 = critic 1, 2 = critic 2, 3 = actor.
    pub const DIVERGED_WHAT: usize = 19;
    /// The non-finite value.
    pub const DIVERGED_VALUE: usize = 20;
    /// Columns per seed (the last ones are padding).
    pub const WIDTH: usize = 24;
}

/// Geometry of the loss ops (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LossShape {
    pub seeds: usize,
    /// Critics per seed (`K`).
    pub critics: usize,
    /// Rows per seed (`n`).
    pub rows: usize,
    /// Action dimensions (`A`).
    pub act: usize,
}

/// The tensors of SAC's actor gradient ([`super::Backend::actor_grad`]).
pub struct SacGrad<'a, T> {
    /// The actor's output `[S, n, 2A]` and the noise `[S, n, A]` it was sampled with.
    pub head: &'a T,
    pub eps: &'a T,
    /// The squashed sample `tanh(μ + σ ε)` `[S, n, A]`.
    pub a: &'a T,
    pub log_alpha: &'a T,
    pub w: &'a T,
}

/// Hyper-parameters of the temperature step ([`super::Backend::alpha_step`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlphaStep {
    pub lr: f64,
    /// `H̄` (the reference: `−|A|`).
    pub target_entropy: f64,
    /// Take the Adam step (false: only the statistics).
    pub autotune: bool,
}

impl LossShape {
    fn want<T: TensorView>(&self, op: &str, name: &str, x: &T, n: usize) {
        assert_eq!(x.len(), n, "{op}: {name} has shape {:?}, {self:?} needs {n} elements", x.shape());
    }
    /// `[S·K, n]`
    pub fn check_q<T: TensorView>(&self, op: &str, name: &str, x: &T) {
        self.want(op, name, x, self.seeds * self.critics * self.rows);
    }
    /// `[S, n]`
    pub fn check_cells<T: TensorView>(&self, op: &str, name: &str, x: &T) {
        self.want(op, name, x, self.seeds * self.rows);
    }
    /// `[S, n, A]` (or `[S, n, 2A]` with `width = 2`)
    pub fn check_actions<T: TensorView>(&self, op: &str, name: &str, x: &T, width: usize) {
        self.want(op, name, x, self.seeds * self.rows * self.act * width);
    }
    /// `[S]`
    pub fn check_seeds<T: TensorView>(&self, op: &str, name: &str, x: &T, width: usize) {
        self.want(op, name, x, self.seeds * width);
    }
    pub fn check_stats<T: TensorView>(&self, op: &str, x: &T) {
        self.want(op, "stats", x, self.seeds * stat::WIDTH);
    }

    // Each op's argument checks, shared by both backends (so a shape error reads the same).

    pub fn check_td_target<T: TensorView>(&self, q_next: &T, logp: Option<&T>, log_alpha: &T, cells: [&T; 3]) {
        let op = "td_target";
        self.check_q(op, "q_next", q_next);
        self.check_seeds(op, "log_alpha", log_alpha, 1);
        for (name, t) in ["rew", "done", "y"].into_iter().zip(cells).chain(logp.map(|l| ("logp", l))) {
            self.check_cells(op, name, t);
        }
    }

    pub fn check_squash<T: TensorView>(&self, head: &T, eps: &T, a: &T, logp: &T) {
        let op = "squash";
        self.check_actions(op, "head", head, 2);
        self.check_actions(op, "eps", eps, 1);
        self.check_actions(op, "a", a, 1);
        self.check_cells(op, "logp", logp);
    }

    pub fn check_critic_loss<T: TensorView>(&self, q: &T, y: &T, w: &T, dq: &T, stats: &T) {
        let op = "critic_loss";
        assert!(self.critics <= 2, "{op}: one or two critics per seed, not {}", self.critics);
        self.check_q(op, "q", q);
        self.check_q(op, "dq", dq);
        self.check_cells(op, "y", y);
        self.check_cells(op, "w", w);
        self.check_stats(op, stats);
    }

    pub fn check_actor_loss<T: TensorView>(&self, qa: &T, logp: Option<&T>, log_alpha: &T, w: &T, dqa: &T, stats: &T) {
        let op = "actor_loss";
        assert!(self.critics <= 2, "{op}: one or two critics per seed, not {}", self.critics);
        self.check_q(op, "qa", qa);
        self.check_q(op, "dqa", dqa);
        self.check_cells(op, "w", w);
        self.check_seeds(op, "log_alpha", log_alpha, 1);
        self.check_stats(op, stats);
        if let Some(l) = logp {
            self.check_cells(op, "logp", l);
        }
    }

    pub fn check_actor_grad<T: TensorView>(&self, dxa: &T, sac: Option<&SacGrad<'_, T>>, dout: &T) {
        let op = "actor_grad";
        self.check_actions(op, "dxa", dxa, self.critics);
        self.check_actions(op, "dout", dout, if sac.is_some() { 2 } else { 1 });
        if let Some(g) = sac {
            self.check_actions(op, "head", g.head, 2);
            self.check_actions(op, "eps", g.eps, 1);
            self.check_actions(op, "a", g.a, 1);
            self.check_seeds(op, "log_alpha", g.log_alpha, 1);
            self.check_cells(op, "w", g.w);
        }
    }

    pub fn check_alpha_step<T: TensorView>(&self, logp: &T, w_alpha: &T, log_alpha: &T, alpha_opt: &T, stats: &T) {
        let op = "alpha_step";
        self.check_cells(op, "logp", logp);
        self.check_cells(op, "w_alpha", w_alpha);
        self.check_seeds(op, "log_alpha", log_alpha, 1);
        self.check_seeds(op, "alpha_opt", alpha_opt, 3);
        self.check_stats(op, stats);
    }
}

/// The 64-bit stream key of a seed as four 16-bit halves, each exact in any float type (the
/// form [`super::Backend::randn_streams`] reads keys in).
pub fn key_words(key: u64) -> [f64; 4] {
    [0, 16, 32, 48].map(|s| ((key >> s) & 0xffff) as f64)
}

/// The key back from [`key_words`].
pub fn key_from_words(w: &[f64]) -> u64 {
    w.iter().take(4).enumerate().fold(0u64, |k, (i, &x)| k | ((x as u64 & 0xffff) << (16 * i)))
}

/// `a = tanh(μ + σ ε)` and its log-probability for one row of `A` dimensions, in f64 (the CPU
/// twin of `squash` and the acting path's sample).
pub fn squash_row(head: &[f64], eps: &[f64], a: &mut [f64]) -> f64 {
    let ad = a.len();
    let mut logp = 0.0;
    for d in 0..ad {
        let mu = head[d];
        let ls = head[ad + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
        let e = eps[d];
        let u = mu + ls.exp() * e;
        a[d] = u.tanh();
        // log N(u; μ, σ) − log(1 − tanh²u), the latter as 2(log 2 − u − softplus(−2u))
        let softplus = (-2.0 * u).max(0.0) + (1.0 + (-(2.0 * u).abs()).exp()).ln();
        logp += -0.5 * e * e - ls - 0.5 * std::f64::consts::TAU.ln() - 2.0 * (std::f64::consts::LN_2 - u - softplus);
    }
    logp
}
