//! One agent = one update rule (DDPG, TD3, SAC) + an encoder choice. `Agent::update` reads top
//! to bottom like the paper's equations:
//!
//! 1. summaries `h = S(o)` of every network's encoder over the whole padded batch
//!    (for MLP agents `h = o`); "current" rows are steps 1..T, "next" rows 2..T+1;
//! 2. target `y = r + γ(1−d)·(min_k Q'_k(h'_next, a') − α log π(a'|h_next))`;
//! 3. critic loss `Σ_k masked-mean (Q_k(h, a) − y)²`, one step of each critic (and its encoder);
//! 4. actor loss `masked-mean(α log π(a|h) − min_k Q_k(h.detach(), a))` (DDPG/TD3:
//!    `−Q_1(h.detach(), μ(h))`, every `policy_delay` updates for TD3), one step of the actor;
//! 5. SAC: one step of log α on `masked-mean(−log π − H̄)`;
//! 6. polyak averaging of the targets.
//!
//! Networks, their backward passes and Adam run on the backend; the loss algebra (a few
//! thousand numbers) runs on the host in f64.

use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{AgentConfig, Encoder, Rule};
use crate::backend::{Act, Backend, Binary, Scalar, TensorView};
use crate::nn::{HostRng, Mlp, MlpWork, Params, ParamsBuilder, Rnn, RnnState, RnnWork};
use crate::replay::Batch;

const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;

/// A summarizer with its optional target.
struct Enc<B: Backend> {
    rnn: Rnn,
    ps: Params<B>,
    targ: Option<Params<B>>,
    work: RnnWork<B>,
    targ_work: RnnWork<B>,
    /// Gradient of its outputs `[M, T+1, B, H]` (max size).
    dfeat: B::Tensor,
}

/// An MLP head with its optional target.
struct Head<B: Backend> {
    mlp: Mlp,
    ps: Params<B>,
    targ: Option<Params<B>>,
    /// Activations of the forward pass that is differentiated.
    work: MlpWork<B>,
    /// Activations of forward-only passes (targets, next actions).
    aux: MlpWork<B>,
}

/// Statistics of one update (CleanRL/SB3-style names).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct UpdateStats {
    pub qf1_values: f64,
    pub qf2_values: Option<f64>,
    pub qf1_loss: f64,
    pub qf2_loss: Option<f64>,
    /// Pearson correlation of Q1 and Q2 over the batch's valid cells.
    pub qf_corr: Option<f64>,
    pub actor_loss: Option<f64>,
    pub alpha: Option<f64>,
    pub alpha_loss: Option<f64>,
    pub entropy: Option<f64>,
}

/// A frozen copy of the acting networks, with its own recurrent state (reset per episode).
pub struct Policy<B: Backend> {
    enc: Option<(Params<B>, RnnWork<B>, RnnState<B>)>,
    head: Params<B>,
    work: MlpWork<B>,
    x: B::Tensor,
    prev_action: Vec<f32>,
}

impl<B: Backend> Policy<B> {
    /// The summarizer's state per layer after the last action: (h, c), each `[H]` (c is empty
    /// for GRU and VRNN); empty for MLP agents.
    pub fn memory(&self, be: &B) -> Vec<(Vec<f64>, Vec<f64>)> {
        match &self.enc {
            None => Vec::new(),
            Some((_, _, st)) => st.h.iter().zip(&st.c).map(|(h, c)| (host(be, h), host(be, c))).collect(),
        }
    }
}

pub struct Agent<B: Backend> {
    pub cfg: AgentConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Encoder input: observation (and previous action when `prev_action`).
    in_dim: usize,
    t_max: usize,
    b_max: usize,
    actor_enc: Option<Enc<B>>,
    critic_enc: Option<Enc<B>>,
    shared: Option<Enc<B>>,
    actor: Head<B>,
    critic: Head<B>,
    pub log_alpha: f64,
    alpha_adam: (f64, f64, u32),
    rng: HostRng,
    pub updates: u64,
    // device scratch, sized for t_max x b_max
    obs: B::Tensor,
    act: B::Tensor,
    act_next: B::Tensor,
    xq: B::Tensor,
    dq: B::Tensor,
    dxq: B::Tensor,
    dout: B::Tensor,
    dfeat_head: B::Tensor,
    tmp: [B::Tensor; 2],
    scratch: B::Tensor,
}

fn host<B: Backend>(be: &B, t: &B::Tensor) -> Vec<f64> {
    be.read(t).into_iter().map(|x| x.to_f64()).collect()
}

fn upload<B: Backend>(be: &B, t: &B::Tensor, v: &[f64]) {
    be.write(t, &v.iter().map(|&x| B::Elem::from_f64(x)).collect::<Vec<_>>());
}

fn upload32<B: Backend>(be: &B, t: &B::Tensor, v: &[f32]) {
    be.write(t, &v.iter().map(|&x| B::Elem::from_f64(x as f64)).collect::<Vec<_>>());
}

impl<B: Backend> Enc<B> {
    fn new(be: &B, rnn: Rnn, ps: Params<B>, target: bool, t_max: usize, b_max: usize) -> Self {
        let targ = target.then(|| ps.clone_values(be));
        let work = rnn.work(be, t_max + 1, b_max);
        let targ_work = rnn.work(be, t_max + 1, b_max);
        let dfeat = be.zeros(&[rnn.modules * (t_max + 1) * b_max * rnn.hidden]);
        Enc { rnn, ps, targ, work, targ_work, dfeat }
    }
}

impl<B: Backend> Head<B> {
    fn new(be: &B, mlp: Mlp, ps: Params<B>, target: bool, rows: usize) -> Self {
        let targ = target.then(|| ps.clone_values(be));
        let work = mlp.work(be, rows);
        let aux = mlp.work(be, rows);
        Head { mlp, ps, targ, work, aux }
    }
}

impl<B: Backend> Agent<B> {
    /// Networks for `obs_dim`/`act_dim`, batches of up to `b_max` sequences of `t_max` steps
    /// (MLP agents: `t_max = 1`, `b_max` transitions), initialised from `seed`.
    pub fn new(
        be: &B,
        cfg: AgentConfig,
        obs_dim: usize,
        act_dim: usize,
        t_max: usize,
        b_max: usize,
        seed: u64,
    ) -> Self {
        let mut rng = HostRng::new(seed);
        let nq = cfg.critics();
        let in_dim = if cfg.prev_action && cfg.recurrent() { obs_dim + act_dim } else { obs_dim };
        let h = cfg.rnn_hidden;
        let cell = cfg.cell.into();
        let mk_enc = |rng: &mut HostRng, modules: usize, target: bool| {
            let mut pb = ParamsBuilder::new();
            let rnn = Rnn::declare(&mut pb, "", cell, cfg.rnn_layers, in_dim, h, modules, rng);
            Enc::new(be, rnn, pb.build(be), target, t_max, b_max)
        };
        let (actor_enc, critic_enc, shared) = match cfg.encoder {
            Encoder::None => (None, None, None),
            // SAC has no actor target; DDPG/TD3 target their actor's summarizer too.
            Encoder::PerNetwork => {
                (Some(mk_enc(&mut rng, 1, cfg.rule != Rule::Sac)), Some(mk_enc(&mut rng, nq, true)), None)
            }
            Encoder::Shared => (None, None, Some(mk_enc(&mut rng, 1, true))),
        };
        let feat = if cfg.recurrent() { h } else { obs_dim };
        let sizes = |i: usize, o: usize| {
            let mut s = vec![i];
            s.extend(&cfg.mlp_hidden);
            s.push(o);
            s
        };
        let rows = t_max * b_max;
        let (actor_out, actor_act) =
            if cfg.rule == Rule::Sac { (2 * act_dim, Act::Identity) } else { (act_dim, Act::Tanh) };
        let mut pb = ParamsBuilder::new();
        let mlp = Mlp::declare(&mut pb, "", 1, &sizes(feat, actor_out), actor_act, &mut rng);
        let actor = Head::new(be, mlp, pb.build(be), cfg.rule != Rule::Sac, rows);
        let mut pb = ParamsBuilder::new();
        let mlp = Mlp::declare(&mut pb, "", nq, &sizes(feat + act_dim, 1), Act::Identity, &mut rng);
        let critic = Head::new(be, mlp, pb.build(be), true, rows);
        let z = |n: usize| be.zeros(&[n.max(1)]);
        let fa = feat + act_dim;
        Agent {
            log_alpha: cfg.alpha_init.ln(),
            alpha_adam: (0.0, 0.0, 0),
            obs: z((t_max + 1) * b_max * in_dim),
            act: z(rows * act_dim),
            act_next: z(rows * act_dim),
            xq: z(nq * rows * fa),
            dq: z(nq * rows),
            dxq: z(nq * rows * fa),
            dout: z(rows * actor_out),
            dfeat_head: z(rows * feat),
            tmp: [z(rows * feat), z(rows * feat)],
            scratch: z(1),
            cfg,
            obs_dim,
            act_dim,
            in_dim,
            t_max,
            b_max,
            actor_enc,
            critic_enc,
            shared,
            actor,
            critic,
            rng: rng.fork(0xac7),
            updates: 0,
        }
    }

    fn feat_dim(&self) -> usize {
        if self.cfg.recurrent() {
            self.cfg.rnn_hidden
        } else {
            self.obs_dim
        }
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// The encoder input of a batch: observations, with the previous action appended when
    /// configured (zero before the first action).
    fn encoder_input(&self, batch: &Batch) -> Vec<f32> {
        if self.in_dim == self.obs_dim {
            return batch.obs.clone();
        }
        let (od, ad, b) = (self.obs_dim, self.act_dim, batch.b);
        let mut x = vec![0.0; (batch.t + 1) * b * self.in_dim];
        for s in 0..=batch.t {
            for j in 0..b {
                let row = &mut x[(s * b + j) * self.in_dim..][..self.in_dim];
                row[..od].copy_from_slice(&batch.obs[(s * b + j) * od..][..od]);
                if s > 0 {
                    row[od..].copy_from_slice(&batch.act[((s - 1) * b + j) * ad..][..ad]);
                }
            }
        }
        x
    }

    /// Rows of steps `first .. first + T` of module `md` of a feature tensor `[M, T+1, B, f]`.
    fn rows(f: &B::Tensor, md: usize, first: usize, t: usize, b: usize, width: usize) -> B::Tensor {
        f.sub((md * (t + 1) + first) * b * width, &[t * b, width])
    }

    /// `xq[k] = [h_k rows, a]` for every critic module `k` (h has 1 or nq modules).
    fn critic_input(&self, be: &B, h: &B::Tensor, first: usize, a: &B::Tensor, t: usize, b: usize) -> B::Tensor {
        let (nq, f, ad, n) = (self.cfg.critics(), self.feat_dim(), self.act_dim, t * b);
        let xq = self.xq.sub(0, &[nq, n, f + ad]);
        let hm = h.len() / ((t + 1) * b * f);
        for k in 0..nq {
            let xk = xq.sub(k * n * (f + ad), &[n, f + ad]);
            be.copy_cols(&Self::rows(h, if hm == 1 { 0 } else { k }, first, t, b, f), 0, &xk, 0, f);
            be.copy_cols(&a.reshape(&[n, ad]), 0, &xk, f, ad);
        }
        xq
    }

    /// Summaries of an encoder (online or target) over the batch: `[M, T+1, B, H]`.
    fn summaries(be: &B, enc: &Enc<B>, target: bool, obs: &B::Tensor, t: usize, b: usize, keep: bool) -> B::Tensor {
        if target {
            enc.rnn.forward(be, enc.targ.as_ref().unwrap(), obs, t + 1, b, &enc.targ_work, false, None)
        } else {
            enc.rnn.forward(be, &enc.ps, obs, t + 1, b, &enc.work, keep, None)
        }
    }

    /// Squash a Gaussian head's output `[n, 2A]` (mean, log σ) with noise `eps`:
    /// `a = tanh(μ + σ ε)` and `log π(a)` with the tanh correction.
    fn squash(&self, out: &[f64], eps: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
        let ad = self.act_dim;
        let mut a = vec![0.0; n * ad];
        let mut logp = vec![0.0; n];
        for i in 0..n {
            for d in 0..ad {
                let mu = out[i * 2 * ad + d];
                let ls = out[i * 2 * ad + ad + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
                let e = eps[i * ad + d];
                let u = mu + ls.exp() * e;
                a[i * ad + d] = u.tanh();
                // log N(u; μ, σ) − 2(log 2 − u − softplus(−2u))
                let softplus = (-2.0 * u).max(0.0) + (1.0 + (-(2.0 * u).abs()).exp()).ln();
                logp[i] += -0.5 * e * e
                    - ls
                    - 0.5 * std::f64::consts::TAU.ln()
                    - 2.0 * (std::f64::consts::LN_2 - u - softplus);
            }
        }
        (a, logp)
    }

    fn normals(&mut self, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng.normal()).collect()
    }

    fn adam(be: &B, ps: &mut Params<B>, lr: f64, clip: Option<f64>, scratch: &B::Tensor) {
        ps.adam(be, lr as f32, clip.map(|c| c as f32), scratch);
    }

    /// One gradient update on `batch`.
    pub fn update(&mut self, be: &B, batch: &Batch) -> Result<UpdateStats> {
        self.update_with(be, batch, true)
    }

    /// One update; with `train_actor = false` only the critics (and their summarizers) and the
    /// targets step (tests use it to check which networks each loss reaches).
    pub fn update_with(&mut self, be: &B, batch: &Batch, train_actor: bool) -> Result<UpdateStats> {
        let (t, b) = (batch.t, batch.b);
        assert!(t <= self.t_max && b <= self.b_max, "batch {t}x{b} exceeds the agent's {}x{}", self.t_max, self.b_max);
        let (n, ad, f, nq) = (t * b, self.act_dim, self.feat_dim(), self.cfg.critics());
        let (rule, enc_kind) = (self.cfg.rule, self.cfg.encoder);
        let cfg = self.cfg.clone();
        let enc_lr = cfg.encoder_lr.unwrap_or(cfg.lr);
        let alpha = self.alpha();
        let msum: f64 = batch.mask.iter().map(|&m| m as f64).sum();
        let w: Vec<f64> = batch.mask.iter().map(|&m| m as f64 / msum.max(1.0)).collect();

        let obs = self.obs.sub(0, &[1, t + 1, b, self.in_dim]);
        upload32(be, &obs, &self.encoder_input(batch));
        let act = self.act.sub(0, &[1, n, ad]);
        upload32(be, &act, &batch.act);

        // 1. summaries (online passes keep activations for BPTT)
        let h_q = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), false, &obs, t, b, true),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), false, &obs, t, b, true),
        };
        let h_pi = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.actor_enc.as_ref().unwrap(), false, &obs, t, b, true),
            Encoder::Shared => h_q.clone(), // detached: the actor never trains the shared summarizer
        };
        let h_q_targ = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), true, &obs, t, b, false),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), true, &obs, t, b, false),
        };
        let h_pi_targ = match (enc_kind, rule) {
            (Encoder::None, _) => obs.clone(),
            (Encoder::PerNetwork, Rule::Sac) => h_pi.clone(),
            (Encoder::PerNetwork, _) => Self::summaries(be, self.actor_enc.as_ref().unwrap(), true, &obs, t, b, false),
            (Encoder::Shared, _) => h_q_targ.clone(),
        };

        // 2. target y
        let next_in = Self::rows(&h_pi_targ, 0, 1, t, b, f).reshape(&[1, n, f]);
        let (a_next, logp_next) = match rule {
            Rule::Ddpg | Rule::Td3 => {
                let targ = self.actor.targ.as_ref().unwrap();
                let mu = host(be, &self.actor.mlp.forward(be, targ, &next_in, n, &self.actor.aux));
                let a: Vec<f64> = if rule == Rule::Td3 {
                    let eps = self.normals(n * ad);
                    let c = cfg.target_noise_clip;
                    mu.iter()
                        .zip(&eps)
                        .map(|(&m, &e)| (m + (cfg.target_noise * e).clamp(-c, c)).clamp(-1.0, 1.0))
                        .collect()
                } else {
                    mu
                };
                (a, vec![0.0; n])
            }
            Rule::Sac => {
                let out = host(be, &self.actor.mlp.forward(be, &self.actor.ps, &next_in, n, &self.actor.aux));
                let eps = self.normals(n * ad);
                self.squash(&out, &eps, n)
            }
        };
        let a_next_t = self.act_next.sub(0, &[1, n, ad]);
        upload(be, &a_next_t, &a_next);
        let xq_next = self.critic_input(be, &h_q_targ, 1, &a_next_t, t, b);
        let q_next =
            host(be, &self.critic.mlp.forward(be, self.critic.targ.as_ref().unwrap(), &xq_next, n, &self.critic.aux));
        let y: Vec<f64> = (0..n)
            .map(|i| {
                let qmin = (0..nq).map(|k| q_next[k * n + i]).fold(f64::INFINITY, f64::min);
                let soft = if rule == Rule::Sac { alpha * logp_next[i] } else { 0.0 };
                batch.rew[i] as f64 + cfg.gamma * (1.0 - batch.done[i] as f64) * (qmin - soft)
            })
            .collect();

        // 3. critics
        let xq = self.critic_input(be, &h_q, 0, &act, t, b);
        let q = host(be, &self.critic.mlp.forward(be, &self.critic.ps, &xq, n, &self.critic.work));
        let mut losses = vec![0.0; nq];
        let mut dq = vec![0.0; nq * n];
        for k in 0..nq {
            for i in 0..n {
                let e = q[k * n + i] - y[i];
                losses[k] += w[i] * e * e;
                dq[k * n + i] = 2.0 * w[i] * e;
            }
        }
        if let Some(k) = losses.iter().position(|l| !l.is_finite()) {
            bail!("critic {} loss is {} at update {}: training diverged", k + 1, losses[k], self.updates + 1);
        }
        let dq_t = self.dq.sub(0, &[nq, n, 1]);
        upload(be, &dq_t, &dq);
        self.critic.ps.zero_grads(be);
        let dxq = self.dxq.sub(0, &[nq, n, f + ad]);
        let with_enc = enc_kind != Encoder::None;
        self.critic.mlp.backward(be, &self.critic.ps, &xq, n, &self.critic.work, &dq_t, with_enc.then_some(&dxq));
        if with_enc {
            let enc = if enc_kind == Encoder::PerNetwork {
                self.critic_enc.as_mut().unwrap()
            } else {
                self.shared.as_mut().unwrap()
            };
            let m = enc.rnn.modules;
            let dfeat = enc.dfeat.sub(0, &[m, t + 1, b, f]);
            // the heads see steps 0..T: the last step's summaries get no gradient
            for md in 0..m {
                be.fill(&dfeat.sub((md * (t + 1) + t) * b * f, &[b * f]), 0.0);
            }
            if m == nq {
                for k in 0..nq {
                    be.copy_cols(&dxq.sub(k * n * (f + ad), &[n, f + ad]), 0, &Self::rows(&dfeat, k, 0, t, b, f), 0, f);
                }
            } else {
                // shared summarizer: the sum of both critics' gradients
                let (t0, t1) = (self.tmp[0].sub(0, &[n, f]), self.tmp[1].sub(0, &[n, f]));
                be.copy_cols(&dxq.sub(0, &[n, f + ad]), 0, &t0, 0, f);
                for k in 1..nq {
                    be.copy_cols(&dxq.sub(k * n * (f + ad), &[n, f + ad]), 0, &t1, 0, f);
                    let acc = Self::rows(&dfeat, 0, 0, t, b, f);
                    be.binary(Binary::Add, &t0, &t1, &acc);
                    if k + 1 < nq {
                        be.copy(&acc, &t0);
                    }
                }
            }
            enc.ps.zero_grads(be);
            enc.rnn.backward(be, &enc.ps, &obs, t + 1, b, &enc.work, None, &dfeat, None);
            Self::adam(be, &mut enc.ps, enc_lr, cfg.grad_clip, &self.scratch);
        }
        Self::adam(be, &mut self.critic.ps, cfg.lr, cfg.grad_clip, &self.scratch);
        self.updates += 1;

        let mut stats = UpdateStats { qf1_values: masked_mean(&q[..n], &w), qf1_loss: losses[0], ..Default::default() };
        if nq == 2 {
            stats.qf2_values = Some(masked_mean(&q[n..], &w));
            stats.qf2_loss = Some(losses[1]);
            stats.qf_corr = pearson(&q[..n], &q[n..], &batch.mask);
        }

        // 4. actor (TD3: every policy_delay updates)
        let actor_step = train_actor && (rule != Rule::Td3 || self.updates.is_multiple_of(cfg.policy_delay.max(1)));
        if actor_step {
            let cur_in = Self::rows(&h_pi, 0, 0, t, b, f).reshape(&[1, n, f]);
            let out_t = self.actor.mlp.forward(be, &self.actor.ps, &cur_in, n, &self.actor.work);
            let (a_dev, sac) = match rule {
                Rule::Sac => {
                    let out = host(be, &out_t);
                    let eps = self.normals(n * ad);
                    let (a, logp) = self.squash(&out, &eps, n);
                    upload(be, &a_next_t, &a);
                    (a_next_t.clone(), Some((out, eps, a, logp)))
                }
                _ => (out_t.clone(), None),
            };
            // Q of the new actions, through the updated critic heads and the detached summaries
            let xa = self.critic_input(be, &h_q, 0, &a_dev, t, b);
            let qa = host(be, &self.critic.mlp.forward(be, &self.critic.ps, &xa, n, &self.critic.work));
            let mut dqa = vec![0.0; nq * n];
            let mut qpi = vec![0.0; n];
            for i in 0..n {
                let k = if rule == Rule::Sac && nq == 2 && qa[n + i] < qa[i] { 1 } else { 0 };
                dqa[k * n + i] = -w[i];
                qpi[i] = qa[k * n + i];
            }
            upload(be, &dq_t, &dqa);
            // dL/da: the critics' input gradient in the action columns (the critics already
            // stepped, so their parameter gradients are not needed)
            let dxa_t = self.dxq.sub(0, &[nq, n, ad]);
            self.critic.mlp.input_grad(be, &self.critic.ps, n, &self.critic.work, &dq_t, f..f + ad, &dxa_t);
            let dxa = host(be, &dxa_t);
            let mut da = vec![0.0; n * ad];
            for k in 0..nq {
                for i in 0..n {
                    for d in 0..ad {
                        da[i * ad + d] += dxa[(k * n + i) * ad + d];
                    }
                }
            }
            let mut actor_loss: f64 = -(0..n).map(|i| w[i] * qpi[i]).sum::<f64>();
            let dout = match &sac {
                None => {
                    let d = self.dout.sub(0, &[1, n, ad]);
                    upload(be, &d, &da);
                    d
                }
                Some((out, eps, a, logp)) => {
                    actor_loss += alpha * (0..n).map(|i| w[i] * logp[i]).sum::<f64>();
                    // through a = tanh(u), u = μ + σ ε and log π(a) (see `squash`):
                    // ∂logπ/∂u = 2a, ∂logπ/∂logσ (at fixed u) = −1, ∂u/∂logσ = σ ε
                    let mut g = vec![0.0; n * 2 * ad];
                    for i in 0..n {
                        for dd in 0..ad {
                            let ai = a[i * ad + dd];
                            let raw_ls = out[i * 2 * ad + ad + dd];
                            let ls = raw_ls.clamp(LOG_STD_MIN, LOG_STD_MAX);
                            let du = da[i * ad + dd] * (1.0 - ai * ai) + alpha * w[i] * 2.0 * ai;
                            g[i * 2 * ad + dd] = du;
                            let inside = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw_ls);
                            g[i * 2 * ad + ad + dd] =
                                if inside { du * ls.exp() * eps[i * ad + dd] - alpha * w[i] } else { 0.0 };
                        }
                    }
                    let d = self.dout.sub(0, &[1, n, 2 * ad]);
                    upload(be, &d, &g);
                    d
                }
            };
            if !actor_loss.is_finite() {
                bail!("actor loss is {actor_loss} at update {}: training diverged", self.updates);
            }
            self.actor.ps.zero_grads(be);
            let dfeat = self.dfeat_head.sub(0, &[1, n, f]);
            let actor_has_enc = enc_kind == Encoder::PerNetwork;
            self.actor.mlp.backward(
                be,
                &self.actor.ps,
                &cur_in,
                n,
                &self.actor.work,
                &dout,
                actor_has_enc.then_some(&dfeat),
            );
            if let Some(enc) = self.actor_enc.as_mut() {
                let full = enc.dfeat.sub(0, &[1, t + 1, b, f]);
                be.copy(&dfeat.reshape(&[n * f]), &full.sub(0, &[n * f]));
                be.fill(&full.sub(n * f, &[b * f]), 0.0);
                enc.ps.zero_grads(be);
                enc.rnn.backward(be, &enc.ps, &obs, t + 1, b, &enc.work, None, &full, None);
                Self::adam(be, &mut enc.ps, enc_lr, cfg.grad_clip, &self.scratch);
            }
            Self::adam(be, &mut self.actor.ps, cfg.lr, cfg.grad_clip, &self.scratch);
            stats.actor_loss = Some(actor_loss);

            // 5. temperature
            if let Some((_, _, _, logp)) = &sac {
                let target_entropy = -(ad as f64);
                let grad = if cfg.masked_alpha_loss {
                    (0..n).map(|i| w[i] * (-logp[i] - target_entropy)).sum::<f64>()
                } else {
                    logp.iter().map(|&l| -l - target_entropy).sum::<f64>() / n as f64
                };
                stats.alpha_loss = Some(self.log_alpha * grad);
                stats.entropy = Some(-masked_mean(logp, &w));
                if cfg.autotune_alpha {
                    let (m, v, s) = &mut self.alpha_adam;
                    *s += 1;
                    *m = 0.9 * *m + 0.1 * grad;
                    *v = 0.999 * *v + 0.001 * grad * grad;
                    let mh = *m / (1.0 - 0.9f64.powi(*s as i32));
                    let vh = *v / (1.0 - 0.999f64.powi(*s as i32));
                    self.log_alpha -= cfg.lr * mh / (vh.sqrt() + 1e-8);
                }
            }
        }
        if rule == Rule::Sac {
            stats.alpha = Some(self.alpha());
        }

        // 6. targets: every update (DDPG, SAC) or with the actor (TD3)
        if rule != Rule::Td3 || self.updates.is_multiple_of(cfg.policy_delay.max(1)) {
            let rho = cfg.polyak as f32;
            for head in [&self.actor, &self.critic] {
                if let Some(tg) = &head.targ {
                    tg.polyak_from(be, &head.ps, rho);
                }
            }
            for enc in [&self.actor_enc, &self.critic_enc, &self.shared].into_iter().flatten() {
                if let Some(tg) = &enc.targ {
                    tg.polyak_from(be, &enc.ps, rho);
                }
            }
        }
        Ok(stats)
    }

    /// A frozen copy of the current acting networks (actor and its summarizer).
    pub fn policy(&self, be: &B) -> Policy<B> {
        let mut p = self.empty_policy(be);
        self.refresh(be, &mut p);
        p
    }

    /// The same acting networks on another backend `pb` (acting on the CPU while training on a
    /// GPU: one action is a few small products, cheaper on the host than a GPU round trip).
    pub fn policy_on<P: Backend>(&self, be: &B, pb: &P) -> Policy<P> {
        let mut p = self.empty_policy(pb);
        self.refresh_on(be, pb, &mut p);
        p
    }

    fn acting_enc(&self) -> Option<&Enc<B>> {
        self.actor_enc.as_ref().or(self.shared.as_ref())
    }

    /// Zeroed acting networks of the right layout on `pb`.
    fn empty_policy<P: Backend>(&self, pb: &P) -> Policy<P> {
        let shell = |ps: &Params<B>| Params::<P>::zeros_like(pb, &ps.entries, ps.len());
        let enc = self.acting_enc().map(|e| (shell(&e.ps), e.rnn.work(pb, 1, 1), e.rnn.zero_state(pb, 1)));
        Policy {
            enc,
            head: shell(&self.actor.ps),
            work: self.actor.mlp.work(pb, 1),
            x: pb.zeros(&[1, 1, 1, self.in_dim]),
            prev_action: vec![0.0; self.act_dim],
        }
    }

    /// Copy the current weights into `p` (the reference refreshes the acting copy at episode
    /// ends) and reset its recurrent state.
    pub fn refresh(&self, be: &B, p: &mut Policy<B>) {
        if let (Some((ps, _, _)), Some(e)) = (&mut p.enc, self.acting_enc()) {
            be.copy(&e.ps.values, &ps.values);
        }
        be.copy(&self.actor.ps.values, &p.head.values);
        self.reset(be, p);
    }

    /// [`Agent::refresh`] for a policy on another backend: the weights go through the host.
    pub fn refresh_on<P: Backend>(&self, be: &B, pb: &P, p: &mut Policy<P>) {
        let move_to = |src: &Params<B>, dst: &Params<P>| {
            let v: Vec<P::Elem> = be.read(&src.values).into_iter().map(|x| P::Elem::from_f64(x.to_f64())).collect();
            pb.write(&dst.values, &v);
        };
        if let (Some((ps, _, _)), Some(e)) = (&p.enc, self.acting_enc()) {
            move_to(&e.ps, ps);
        }
        move_to(&self.actor.ps, &p.head);
        self.reset(pb, p);
    }

    /// Zero the policy's recurrent state and previous action (episode start).
    pub fn reset<P: Backend>(&self, pb: &P, p: &mut Policy<P>) {
        if let Some((_, _, st)) = &p.enc {
            for t in st.h.iter().chain(&st.c) {
                pb.fill(t, 0.0);
            }
        }
        p.prev_action.iter_mut().for_each(|a| *a = 0.0);
    }

    /// One action for observation `obs`, carrying the policy's state: deterministic
    /// (`μ`, `tanh(mean)`) or exploring (Gaussian noise for DDPG/TD3, a sample for SAC).
    /// The policy may live on another backend than the agent's (see [`Agent::policy_on`]).
    pub fn act<P: Backend>(&mut self, pb: &P, p: &mut Policy<P>, obs: &[f64], deterministic: bool) -> Vec<f64> {
        let ad = self.act_dim;
        let mut x: Vec<f64> = obs.to_vec();
        if self.in_dim > self.obs_dim {
            x.extend(p.prev_action.iter().map(|&a| a as f64));
        }
        upload(pb, &p.x, &x);
        let feat = match (&p.enc, self.acting_enc()) {
            (Some((ps, work, st)), Some(e)) => {
                e.rnn.forward(pb, ps, &p.x, 1, 1, work, false, Some(st)).reshape(&[1, 1, e.rnn.hidden])
            }
            _ => p.x.reshape(&[1, 1, self.in_dim]),
        };
        let out = host(pb, &self.actor.mlp.forward(pb, &p.head, &feat, 1, &p.work));
        let a: Vec<f64> = match self.cfg.rule {
            Rule::Sac if deterministic => out[..ad].iter().map(|m| m.tanh()).collect(),
            Rule::Sac => {
                let eps = self.normals(ad);
                self.squash(&out, &eps, 1).0
            }
            _ if deterministic => out,
            _ => out.iter().map(|&m| (m + self.cfg.exploration_noise * self.rng.normal()).clamp(-1.0, 1.0)).collect(),
        };
        p.prev_action = a.iter().map(|&v| v as f32).collect();
        a
    }

    /// Sum of squares of every parameter (a NaN/Inf anywhere makes it non-finite).
    pub fn parameter_check(&self, be: &B) -> Result<()> {
        let mut sets: Vec<(&str, &Params<B>)> = vec![("actor", &self.actor.ps), ("critic", &self.critic.ps)];
        if let Some(e) = &self.actor_enc {
            sets.push(("actor summarizer", &e.ps));
        }
        if let Some(e) = &self.critic_enc {
            sets.push(("critic summarizers", &e.ps));
        }
        if let Some(e) = &self.shared {
            sets.push(("shared summarizer", &e.ps));
        }
        for (name, ps) in sets {
            be.sum_squares(&ps.values, &self.scratch);
            let s = host(be, &self.scratch)[0];
            if !s.is_finite() {
                bail!("{name} parameters are not finite after update {}: training diverged", self.updates);
            }
        }
        if !self.log_alpha.is_finite() {
            bail!("log alpha is {} after update {}: training diverged", self.log_alpha, self.updates);
        }
        Ok(())
    }

    /// Everything but the networks' tensors, for checkpoints.
    fn scalars(&self) -> serde_json::Value {
        serde_json::json!({
            "log_alpha": self.log_alpha,
            "alpha_adam": [self.alpha_adam.0, self.alpha_adam.1, self.alpha_adam.2],
            "updates": self.updates,
            "rng": self.rng.position(),
        })
    }

    /// Write every parameter set with its optimizer state, the actor in `torch.nn` layout, and
    /// the agent's scalars and RNG position into `dir`.
    pub fn save(&self, be: &B, dir: &Path) -> Result<()> {
        for (role, ps) in self.params() {
            crate::store::save_params(be, ps, &dir.join(format!("state_{role}.safetensors")))?;
        }
        self.actor.ps.save_module(be, 0, "", &dir.join("actor.safetensors"))?;
        if let Some(e) = &self.actor_enc {
            e.ps.save_module(be, 0, "", &dir.join("actor_summarizer.safetensors"))?;
        }
        if let Some(e) = &self.shared {
            e.ps.save_module(be, 0, "", &dir.join("summarizer.safetensors"))?;
        }
        let json = dir.join("agent.json");
        std::fs::write(&json, self.scalars().to_string()).with_context(|| format!("writing {}", json.display()))?;
        Ok(())
    }

    /// Restore what [`Agent::save`] wrote (same architecture required).
    pub fn load(&mut self, be: &B, dir: &Path) -> Result<()> {
        let roles: Vec<&'static str> = self.params().into_iter().map(|(r, _)| r).collect();
        for role in roles {
            let ps = self.params_mut(role);
            crate::store::load_params(be, ps, &dir.join(format!("state_{role}.safetensors")))?;
        }
        let text = std::fs::read_to_string(dir.join("agent.json"))?;
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let bad = || anyhow::anyhow!("{}: malformed agent.json", dir.display());
        self.log_alpha = v["log_alpha"].as_f64().ok_or_else(bad)?;
        let a = &v["alpha_adam"];
        self.alpha_adam =
            (a[0].as_f64().ok_or_else(bad)?, a[1].as_f64().ok_or_else(bad)?, a[2].as_u64().ok_or_else(bad)? as u32);
        self.updates = v["updates"].as_u64().ok_or_else(bad)?;
        let r = &v["rng"];
        self.rng = HostRng::restore(
            r[0].as_u64().ok_or_else(bad)?,
            r[1].as_u64().ok_or_else(bad)?,
            r[2].as_u64().ok_or_else(bad)? as usize,
        );
        Ok(())
    }

    fn params_mut(&mut self, role: &str) -> &mut Params<B> {
        match role {
            "actor" => &mut self.actor.ps,
            "critic" => &mut self.critic.ps,
            "actor_target" => self.actor.targ.as_mut().unwrap(),
            "critic_target" => self.critic.targ.as_mut().unwrap(),
            "actor_summarizer" => &mut self.actor_enc.as_mut().unwrap().ps,
            "actor_summarizer_target" => self.actor_enc.as_mut().unwrap().targ.as_mut().unwrap(),
            "critic_summarizer" => &mut self.critic_enc.as_mut().unwrap().ps,
            "critic_summarizer_target" => self.critic_enc.as_mut().unwrap().targ.as_mut().unwrap(),
            "summarizer" => &mut self.shared.as_mut().unwrap().ps,
            "summarizer_target" => self.shared.as_mut().unwrap().targ.as_mut().unwrap(),
            o => panic!("unknown parameter role {o}"),
        }
    }

    /// The parameter sets, by role (for checkpoints and tests).
    pub fn params(&self) -> Vec<(&'static str, &Params<B>)> {
        let mut v: Vec<(&'static str, &Params<B>)> = vec![("actor", &self.actor.ps), ("critic", &self.critic.ps)];
        if let Some(t) = &self.actor.targ {
            v.push(("actor_target", t));
        }
        if let Some(t) = &self.critic.targ {
            v.push(("critic_target", t));
        }
        for (name, e) in [
            ("actor_summarizer", &self.actor_enc),
            ("critic_summarizer", &self.critic_enc),
            ("summarizer", &self.shared),
        ] {
            if let Some(e) = e {
                v.push((name, &e.ps));
                if let Some(t) = &e.targ {
                    v.push((
                        match name {
                            "actor_summarizer" => "actor_summarizer_target",
                            "critic_summarizer" => "critic_summarizer_target",
                            _ => "summarizer_target",
                        },
                        t,
                    ));
                }
            }
        }
        v
    }
}

fn masked_mean(x: &[f64], w: &[f64]) -> f64 {
    x.iter().zip(w).map(|(a, b)| a * b).sum()
}

/// Pearson correlation over valid cells; None when either side has no variance.
fn pearson(a: &[f64], b: &[f64], mask: &[f32]) -> Option<f64> {
    let idx: Vec<usize> = (0..a.len()).filter(|&i| mask[i] > 0.0).collect();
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
