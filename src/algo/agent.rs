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
//! Several seeds train in one agent: every network of every seed sits in the module dimension
//! of its role's parameter set (module `s·c + k` is copy `k` of seed `s`; c = 1 for the actor
//! and its summarizer, the critic count for the critics), so one GEMM, one recurrent step, one
//! Adam and one polyak call cover all seeds. Each seed has its own batch, RNG stream, log α and
//! statistics. The kernels treat modules independently, so seed `s` of a batched agent
//! computes exactly what a one-seed agent of seed `s` computes (tests/seeds.rs).
//!
//! Networks, their backward passes and Adam run on the backend; the loss algebra (a few
//! thousand numbers per seed) runs on the host in f64.

use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{AgentConfig, Encoder, Rule};
use crate::backend::{Act, Backend, Binary, Blocks, Scalar, TensorView};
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

/// One seed's SAC sample on the host: the head's output, the noise, the squashed actions and
/// their log-probabilities.
type Squashed = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

/// What one seed got from a batched update.
#[derive(Clone, Debug)]
pub enum SeedUpdate {
    /// The seed had no batch (stopped, or nothing to sample yet): its networks got no gradient.
    Skipped,
    Stats(UpdateStats),
    /// A loss became non-finite; the message names it and the update.
    Diverged(String),
}

/// A frozen copy of one seed's acting networks, with its own recurrent state (reset per episode).
/// A one-module summarizer of the acting copy: its layout, weights, workspace and state.
type ActingEnc<B> = (Rnn, Params<B>, RnnWork<B>, RnnState<B>);

pub struct Policy<B: Backend> {
    seed: usize,
    enc: Option<ActingEnc<B>>,
    mlp: Mlp,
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
            Some((_, _, _, st)) => st.h.iter().zip(&st.c).map(|(h, c)| (host(be, h), host(be, c))).collect(),
        }
    }
}

impl<B: Backend> Policy<B> {
    /// The acting copy's weights (f64), for checkpoints taken inside an episode.
    pub fn save_weights(&self, be: &B, path: &Path) -> Result<()> {
        let mut arrays = vec![("head", host(be, &self.head.values))];
        if let Some((_, ps, _, _)) = &self.enc {
            arrays.push(("summarizer", host(be, &ps.values)));
        }
        crate::store::write_arrays(path, &arrays, Default::default())
    }

    /// Restore what [`Policy::save_weights`] wrote (same architecture).
    pub fn load_weights(&self, be: &B, path: &Path) -> Result<()> {
        let (a, _) = crate::store::read_arrays(path)?;
        let mut sets = vec![("head", &self.head)];
        if let Some((_, ps, _, _)) = &self.enc {
            sets.push(("summarizer", ps));
        }
        for (name, ps) in sets {
            let v = a.get(name).ok_or_else(|| anyhow::anyhow!("{}: missing {name}", path.display()))?;
            if v.len() != ps.len() {
                bail!("{}: {name} has {} values, the network has {}", path.display(), v.len(), ps.len());
            }
            upload(be, &ps.values, v);
        }
        Ok(())
    }
}

pub struct Agent<B: Backend> {
    pub cfg: AgentConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Seeds batched in the module dimension.
    pub seeds: usize,
    /// Encoder input: observation (and previous action when `prev_action`).
    in_dim: usize,
    t_max: usize,
    b_max: usize,
    actor_enc: Option<Enc<B>>,
    critic_enc: Option<Enc<B>>,
    shared: Option<Enc<B>>,
    actor: Head<B>,
    critic: Head<B>,
    /// Per seed.
    pub log_alpha: Vec<f64>,
    alpha_adam: Vec<(f64, f64, u32)>,
    rng: Vec<HostRng>,
    /// Updates taken (the seeds update in lockstep).
    pub updates: u64,
    // device scratch, sized for t_max x b_max per seed
    obs: B::Tensor,
    /// The encoder input once per critic module (per-network critic summarizers).
    obs_q: B::Tensor,
    act: B::Tensor,
    act_next: B::Tensor,
    xq: B::Tensor,
    dq: B::Tensor,
    dxq: B::Tensor,
    dout: B::Tensor,
    dfeat_head: B::Tensor,
    /// Current / next rows of every seed's summaries, contiguous.
    cur: B::Tensor,
    next: B::Tensor,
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

/// One seed's batch on the host, padded to the update's `T` steps.
struct SeedBatch {
    rew: Vec<f64>,
    done: Vec<f64>,
    mask: Vec<f32>,
    /// Loss weights: mask / number of valid cells.
    w: Vec<f64>,
}

impl SeedBatch {
    fn new(batch: Option<&Batch>, n: usize) -> SeedBatch {
        let pad = |v: &[f32]| {
            let mut o: Vec<f64> = v.iter().map(|&x| x as f64).collect();
            o.resize(n, 0.0);
            o
        };
        match batch {
            None => SeedBatch { rew: vec![0.0; n], done: vec![0.0; n], mask: vec![0.0; n], w: vec![0.0; n] },
            Some(b) => {
                let mut mask = b.mask.clone();
                mask.resize(n, 0.0);
                let msum: f64 = mask.iter().map(|&m| m as f64).sum();
                let w = mask.iter().map(|&m| m as f64 / msum.max(1.0)).collect();
                SeedBatch { rew: pad(&b.rew), done: pad(&b.done), mask, w }
            }
        }
    }
}

impl<B: Backend> Agent<B> {
    /// One seed's networks for `obs_dim`/`act_dim`, batches of up to `b_max` sequences of
    /// `t_max` steps (MLP agents: `t_max = 1`, `b_max` transitions), initialised from `seed`.
    pub fn new(
        be: &B,
        cfg: AgentConfig,
        obs_dim: usize,
        act_dim: usize,
        t_max: usize,
        b_max: usize,
        seed: u64,
    ) -> Self {
        Self::new_seeds(be, cfg, obs_dim, act_dim, t_max, b_max, &[seed])
    }

    /// The networks of several seeds in one agent; seed `s` is initialised from `seeds[s]`
    /// exactly as a one-seed agent of that seed.
    pub fn new_seeds(
        be: &B,
        cfg: AgentConfig,
        obs_dim: usize,
        act_dim: usize,
        t_max: usize,
        b_max: usize,
        seeds: &[u64],
    ) -> Self {
        assert!(!seeds.is_empty(), "an agent needs at least one seed");
        let ns = seeds.len();
        assert!(ns == 1 || cfg.grad_clip.is_none(), "grad_clip clips one norm per parameter set: one seed only");
        let nq = cfg.critics();
        let in_dim = if cfg.prev_action && cfg.recurrent() { obs_dim + act_dim } else { obs_dim };
        let h = cfg.rnn_hidden;
        let cell = cfg.cell.into();
        let feat = if cfg.recurrent() { h } else { obs_dim };
        let sizes = |i: usize, o: usize| {
            let mut s = vec![i];
            s.extend(&cfg.mlp_hidden);
            s.push(o);
            s
        };
        let (actor_out, actor_act) =
            if cfg.rule == Rule::Sac { (2 * act_dim, Act::Identity) } else { (act_dim, Act::Tanh) };
        // Every seed declares its networks in the one-seed order with its own generator:
        // [actor summarizer, critic summarizers] or [shared summarizer], actor, critics.
        let enc_modules: Vec<usize> = match cfg.encoder {
            Encoder::None => vec![],
            Encoder::PerNetwork => vec![1, nq],
            Encoder::Shared => vec![1],
        };
        let mut rngs = Vec::with_capacity(ns);
        let mut enc_parts: Vec<Vec<ParamsBuilder>> = enc_modules.iter().map(|_| Vec::new()).collect();
        let (mut actor_parts, mut critic_parts) = (Vec::new(), Vec::new());
        let (mut rnns, mut actor_mlp, mut critic_mlp) = (Vec::new(), None, None);
        for &seed in seeds {
            let mut rng = HostRng::new(seed);
            rnns.clear();
            for (i, &m) in enc_modules.iter().enumerate() {
                let mut pb = ParamsBuilder::new();
                rnns.push(Rnn::declare(&mut pb, "", cell, cfg.rnn_layers, in_dim, h, m, &mut rng));
                enc_parts[i].push(pb);
            }
            let mut pb = ParamsBuilder::new();
            actor_mlp = Some(Mlp::declare(&mut pb, "", 1, &sizes(feat, actor_out), actor_act, &mut rng));
            actor_parts.push(pb);
            let mut pb = ParamsBuilder::new();
            critic_mlp = Some(Mlp::declare(&mut pb, "", nq, &sizes(feat + act_dim, 1), Act::Identity, &mut rng));
            critic_parts.push(pb);
            rngs.push(rng.fork(0xac7));
        }
        let widen_mlp = |mut m: Mlp| {
            m.layers.iter_mut().for_each(|l| l.modules *= ns);
            m
        };
        let mut encs: Vec<Enc<B>> = Vec::new();
        for (i, parts) in enc_parts.into_iter().enumerate() {
            let mut rnn = rnns[i].clone();
            rnn.modules *= ns;
            // SAC has no actor target; DDPG/TD3 target their actor's summarizer too.
            let actor_side = cfg.encoder == Encoder::PerNetwork && i == 0;
            let target = !(actor_side && cfg.rule == Rule::Sac);
            encs.push(Enc::new(be, rnn, ParamsBuilder::stack(parts).build(be), target, t_max, b_max));
        }
        let mut encs = encs.into_iter();
        let (actor_enc, critic_enc, shared) = match cfg.encoder {
            Encoder::None => (None, None, None),
            Encoder::PerNetwork => (encs.next(), encs.next(), None),
            Encoder::Shared => (None, None, encs.next()),
        };
        let rows = t_max * b_max;
        let actor = Head::new(
            be,
            widen_mlp(actor_mlp.unwrap()),
            ParamsBuilder::stack(actor_parts).build(be),
            cfg.rule != Rule::Sac,
            rows,
        );
        let critic =
            Head::new(be, widen_mlp(critic_mlp.unwrap()), ParamsBuilder::stack(critic_parts).build(be), true, rows);
        let z = |n: usize| be.zeros(&[n.max(1)]);
        let fa = feat + act_dim;
        let per_net_q = cfg.encoder == Encoder::PerNetwork;
        Agent {
            log_alpha: vec![cfg.alpha_init.ln(); ns],
            alpha_adam: vec![(0.0, 0.0, 0); ns],
            obs: z(ns * (t_max + 1) * b_max * in_dim),
            obs_q: z(if per_net_q { ns * nq * (t_max + 1) * b_max * in_dim } else { 1 }),
            act: z(ns * rows * act_dim),
            act_next: z(ns * rows * act_dim),
            xq: z(ns * nq * rows * fa),
            dq: z(ns * nq * rows),
            dxq: z(ns * nq * rows * fa),
            dout: z(ns * rows * actor_out),
            dfeat_head: z(ns * rows * feat),
            cur: z(ns * rows * feat),
            next: z(ns * rows * feat),
            tmp: [z(2 * ns * rows * feat), z(ns * rows * feat)],
            scratch: z(1),
            cfg,
            obs_dim,
            act_dim,
            seeds: ns,
            in_dim,
            t_max,
            b_max,
            actor_enc,
            critic_enc,
            shared,
            actor,
            critic,
            rng: rngs,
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

    /// Seed `s`'s temperature.
    pub fn alpha(&self, s: usize) -> f64 {
        self.log_alpha[s].exp()
    }

    /// The encoder input of a batch: observations, with the previous action appended when
    /// configured (zero before the first action), zero-padded to `t + 1` steps.
    fn encoder_input(&self, batch: &Batch, t: usize) -> Vec<f32> {
        let mut x = if self.in_dim == self.obs_dim {
            batch.obs.clone()
        } else {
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
        };
        x.resize((t + 1) * batch.b * self.in_dim, 0.0);
        x
    }

    /// Rows of steps `first .. first + T` of every seed's module of `h` (`[S, T+1, B, f]`) as
    /// one `[S, T·B, f]` tensor, copied into `dst` (one dispatch, whatever the seed count).
    fn seq_rows(&self, be: &B, h: &B::Tensor, first: usize, t: usize, b: usize, dst: &B::Tensor) -> B::Tensor {
        let (ns, f, n) = (self.seeds, self.feat_dim(), t * b);
        let src = h.sub(first * b * f, &[h.len() - first * b * f]);
        let dst = dst.sub(0, &[ns, n, f]);
        be.copy_blocks(Some(&src), &dst, &Blocks::rows(ns, n * f, (t + 1) * b * f, n * f));
        dst
    }

    /// `xq[s·nq + k] = [h rows, a[s]]` for every critic module (h has one module per seed or
    /// one per critic module).
    fn critic_input(&self, be: &B, h: &B::Tensor, first: usize, a: &B::Tensor, t: usize, b: usize) -> B::Tensor {
        let (ns, nq, f, ad, n) = (self.seeds, self.cfg.critics(), self.feat_dim(), self.act_dim, t * b);
        let xq = self.xq.sub(0, &[ns * nq, n, f + ad]);
        let per_module = h.len() / ((t + 1) * b * f) == ns * nq;
        let seq = (t + 1) * b * f;
        // [seed, critic, row, col]: the summaries (one per seed, or one per critic module) ...
        let (seed_stride, critic_stride) = if per_module { (nq * seq, seq) } else { (seq, 0) };
        let hs = h.sub(first * b * f, &[h.len() - first * b * f]);
        let out_strides = [nq * n * (f + ad), n * (f + ad), f + ad];
        let blocks = Blocks {
            dims: [ns, nq, n, f],
            src_strides: [seed_stride, critic_stride, f],
            dst_strides: out_strides,
            value: 0.0,
        };
        be.copy_blocks(Some(&hs), &xq, &blocks);
        // ... then the seed's actions
        let blocks =
            Blocks { dims: [ns, nq, n, ad], src_strides: [n * ad, 0, ad], dst_strides: out_strides, value: 0.0 };
        be.copy_blocks(Some(&a.sub(0, &[ns * n * ad])), &xq.sub(f, &[xq.len() - f]), &blocks);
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

    /// `n` standard normals from seed `s`'s generator.
    fn normals(&mut self, s: usize, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng[s].normal()).collect()
    }

    fn adam(be: &B, ps: &mut Params<B>, lr: f64, clip: Option<f64>, scratch: &B::Tensor) {
        ps.adam(be, lr as f32, clip.map(|c| c as f32), scratch);
    }

    /// One gradient update of a one-seed agent on `batch`.
    pub fn update(&mut self, be: &B, batch: &Batch) -> Result<UpdateStats> {
        self.update_with(be, batch, true)
    }

    /// One update of a one-seed agent; with `train_actor = false` only the critics (and their
    /// summarizers) and the targets step (tests use it to check which networks each loss
    /// reaches).
    pub fn update_with(&mut self, be: &B, batch: &Batch, train_actor: bool) -> Result<UpdateStats> {
        assert_eq!(self.seeds, 1, "update of a batched agent: use update_seeds");
        match self.update_seeds(be, &[Some(batch)], train_actor).remove(0) {
            SeedUpdate::Stats(s) => Ok(s),
            SeedUpdate::Diverged(msg) => bail!(msg),
            SeedUpdate::Skipped => unreachable!("a batch was given"),
        }
    }

    /// One update of every seed on its own batch (`None`: the seed gets no gradient and no
    /// statistics). Batches must have the same `b`; shorter ones are padded to the longest.
    pub fn update_seeds(&mut self, be: &B, batches: &[Option<&Batch>], train_actor: bool) -> Vec<SeedUpdate> {
        let ns = self.seeds;
        assert_eq!(batches.len(), ns, "one batch (or None) per seed");
        let Some(b) = batches.iter().flatten().map(|x| x.b).next() else {
            return vec![SeedUpdate::Skipped; ns];
        };
        let t = batches.iter().flatten().map(|x| x.t).max().unwrap();
        assert!(batches.iter().flatten().all(|x| x.b == b), "batches of different sizes");
        assert!(t <= self.t_max && b <= self.b_max, "batch {t}x{b} exceeds the agent's {}x{}", self.t_max, self.b_max);
        let (n, ad, f, nq) = (t * b, self.act_dim, self.feat_dim(), self.cfg.critics());
        let (rule, enc_kind) = (self.cfg.rule, self.cfg.encoder);
        let cfg = self.cfg.clone();
        let enc_lr = cfg.encoder_lr.unwrap_or(cfg.lr);
        let alpha: Vec<f64> = (0..ns).map(|s| self.alpha(s)).collect();
        let sb: Vec<SeedBatch> = batches.iter().map(|x| SeedBatch::new(*x, n)).collect();
        let mut out: Vec<SeedUpdate> = batches
            .iter()
            .map(|x| if x.is_some() { SeedUpdate::Stats(Default::default()) } else { SeedUpdate::Skipped })
            .collect();
        let live = |out: &[SeedUpdate], s: usize| matches!(out[s], SeedUpdate::Stats(_));

        // the batches: one write per tensor
        let mut x_host = Vec::with_capacity(ns * (t + 1) * b * self.in_dim);
        let mut a_host = Vec::with_capacity(ns * n * ad);
        for x in batches {
            match x {
                Some(bt) => {
                    x_host.extend(self.encoder_input(bt, t));
                    a_host.extend_from_slice(&bt.act);
                    a_host.resize(a_host.len() + (n * ad - bt.act.len()), 0.0);
                }
                None => {
                    x_host.resize(x_host.len() + (t + 1) * b * self.in_dim, 0.0);
                    a_host.resize(a_host.len() + n * ad, 0.0);
                }
            }
        }
        let obs = self.obs.sub(0, &[ns, t + 1, b, self.in_dim]);
        upload32(be, &obs, &x_host);
        let obs_q = if enc_kind == Encoder::PerNetwork {
            let per = (t + 1) * b * self.in_dim;
            let rep: Vec<f32> = (0..ns * nq).flat_map(|md| x_host[(md / nq) * per..][..per].iter().copied()).collect();
            let o = self.obs_q.sub(0, &[ns * nq, t + 1, b, self.in_dim]);
            upload32(be, &o, &rep);
            o
        } else {
            obs.clone()
        };
        let act = self.act.sub(0, &[ns, n, ad]);
        upload32(be, &act, &a_host);

        // 1. summaries (online passes keep activations for BPTT)
        let h_q = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), false, &obs_q, t, b, true),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), false, &obs, t, b, true),
        };
        let h_pi = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.actor_enc.as_ref().unwrap(), false, &obs, t, b, true),
            Encoder::Shared => h_q.clone(), // detached: the actor never trains the shared summarizer
        };
        let h_q_targ = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), true, &obs_q, t, b, false),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), true, &obs, t, b, false),
        };
        let h_pi_targ = match (enc_kind, rule) {
            (Encoder::None, _) => obs.clone(),
            (Encoder::PerNetwork, Rule::Sac) => h_pi.clone(),
            (Encoder::PerNetwork, _) => Self::summaries(be, self.actor_enc.as_ref().unwrap(), true, &obs, t, b, false),
            (Encoder::Shared, _) => h_q_targ.clone(),
        };

        // 2. target y
        let next_in = self.seq_rows(be, &h_pi_targ, 1, t, b, &self.next);
        let mut a_next = vec![0.0; ns * n * ad];
        let mut logp_next = vec![0.0; ns * n];
        match rule {
            Rule::Ddpg | Rule::Td3 => {
                let targ = self.actor.targ.as_ref().unwrap();
                let mu = host(be, &self.actor.mlp.forward(be, targ, &next_in, n, &self.actor.aux));
                a_next.copy_from_slice(&mu);
                if rule == Rule::Td3 {
                    let c = cfg.target_noise_clip;
                    for s in 0..ns {
                        if !live(&out, s) {
                            continue;
                        }
                        let eps = self.normals(s, n * ad);
                        for (a, e) in a_next[s * n * ad..][..n * ad].iter_mut().zip(&eps) {
                            *a = (*a + (cfg.target_noise * e).clamp(-c, c)).clamp(-1.0, 1.0);
                        }
                    }
                }
            }
            Rule::Sac => {
                let o = host(be, &self.actor.mlp.forward(be, &self.actor.ps, &next_in, n, &self.actor.aux));
                for s in 0..ns {
                    if !live(&out, s) {
                        continue;
                    }
                    let eps = self.normals(s, n * ad);
                    let (a, lp) = self.squash(&o[s * n * 2 * ad..][..n * 2 * ad], &eps, n);
                    a_next[s * n * ad..][..n * ad].copy_from_slice(&a);
                    logp_next[s * n..][..n].copy_from_slice(&lp);
                }
            }
        }
        let a_next_t = self.act_next.sub(0, &[ns, n, ad]);
        upload(be, &a_next_t, &a_next);
        let xq_next = self.critic_input(be, &h_q_targ, 1, &a_next_t, t, b);
        let q_next =
            host(be, &self.critic.mlp.forward(be, self.critic.targ.as_ref().unwrap(), &xq_next, n, &self.critic.aux));
        let mut y = vec![0.0; ns * n];
        for s in 0..ns {
            let bs = &sb[s];
            for i in 0..n {
                let qmin = (0..nq).map(|k| q_next[(s * nq + k) * n + i]).fold(f64::INFINITY, f64::min);
                let soft = if rule == Rule::Sac { alpha[s] * logp_next[s * n + i] } else { 0.0 };
                y[s * n + i] = bs.rew[i] + cfg.gamma * (1.0 - bs.done[i]) * (qmin - soft);
            }
        }

        // 3. critics
        let xq = self.critic_input(be, &h_q, 0, &act, t, b);
        let q = host(be, &self.critic.mlp.forward(be, &self.critic.ps, &xq, n, &self.critic.work));
        let mut dq = vec![0.0; ns * nq * n];
        for s in 0..ns {
            if !live(&out, s) {
                continue;
            }
            let w = &sb[s].w;
            let mut losses = vec![0.0; nq];
            for (k, loss) in losses.iter_mut().enumerate() {
                let md = s * nq + k;
                for i in 0..n {
                    let e = q[md * n + i] - y[s * n + i];
                    *loss += w[i] * e * e;
                    dq[md * n + i] = 2.0 * w[i] * e;
                }
            }
            if let Some(k) = losses.iter().position(|l| !l.is_finite()) {
                let msg =
                    format!("critic {} loss is {} at update {}: training diverged", k + 1, losses[k], self.updates + 1);
                dq[s * nq * n..][..nq * n].iter_mut().for_each(|d| *d = 0.0);
                out[s] = SeedUpdate::Diverged(msg);
                continue;
            }
            let qs = &q[s * nq * n..][..nq * n];
            let mut st =
                UpdateStats { qf1_values: masked_mean(&qs[..n], w), qf1_loss: losses[0], ..Default::default() };
            if nq == 2 {
                st.qf2_values = Some(masked_mean(&qs[n..], w));
                st.qf2_loss = Some(losses[1]);
                st.qf_corr = pearson(&qs[..n], &qs[n..], &sb[s].mask);
            }
            out[s] = SeedUpdate::Stats(st);
        }
        let dq_t = self.dq.sub(0, &[ns * nq, n, 1]);
        upload(be, &dq_t, &dq);
        self.critic.ps.zero_grads(be);
        let dxq = self.dxq.sub(0, &[ns * nq, n, f + ad]);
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
            let (seq, bf) = ((t + 1) * b * f, b * f);
            be.copy_blocks(None, &dfeat.sub(t * bf, &[m * seq - t * bf]), &Blocks::rows(m, bf, 0, seq));
            // rows 0..T of every module: the critic input's summary columns
            let rows = Blocks {
                dims: [1, m, n, f],
                src_strides: [0, n * (f + ad), f + ad],
                dst_strides: [0, seq, f],
                value: 0.0,
            };
            if m == ns * nq {
                be.copy_blocks(Some(&dxq), &dfeat, &rows);
            } else {
                // shared summarizer: the sum of each seed's critics' gradients (nq = 2), gathered
                // critic-major [k, seed, row, col] so both halves are contiguous
                assert_eq!(nq, 2, "a shared summarizer serves twin critics");
                let both = self.tmp[0].sub(0, &[2 * ns * n * f]);
                let gather = Blocks {
                    dims: [ns, 2, n, f],
                    src_strides: [2 * n * (f + ad), n * (f + ad), f + ad],
                    dst_strides: [n * f, ns * n * f, f],
                    value: 0.0,
                };
                be.copy_blocks(Some(&dxq), &both, &gather);
                let sum = self.tmp[1].sub(0, &[ns * n * f]);
                be.binary(Binary::Add, &both.sub(0, &[ns * n * f]), &both.sub(ns * n * f, &[ns * n * f]), &sum);
                be.copy_blocks(Some(&sum), &dfeat, &Blocks::rows(ns, n * f, n * f, seq));
            }
            enc.ps.zero_grads(be);
            let x = if enc_kind == Encoder::PerNetwork { &obs_q } else { &obs };
            enc.rnn.backward(be, &enc.ps, x, t + 1, b, &enc.work, None, &dfeat, None);
            Self::adam(be, &mut enc.ps, enc_lr, cfg.grad_clip, &self.scratch);
        }
        Self::adam(be, &mut self.critic.ps, cfg.lr, cfg.grad_clip, &self.scratch);
        self.updates += 1;

        // 4. actor (TD3: every policy_delay updates)
        let actor_step = train_actor && (rule != Rule::Td3 || self.updates.is_multiple_of(cfg.policy_delay.max(1)));
        if actor_step {
            self.actor_step(be, &h_q, &h_pi, &obs, t, b, &sb, &alpha, &mut out);
        }
        for (s, o) in out.iter_mut().enumerate() {
            if let (SeedUpdate::Stats(st), Rule::Sac) = (o, rule) {
                st.alpha = Some(self.alpha(s));
            }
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
        out
    }

    /// Steps 4 and 5: the actor (and its summarizer) on `masked-mean(α log π − min_k Q_k)` (or
    /// `−Q_1`), SAC's temperature on `masked-mean(−log π − H̄)`.
    #[allow(clippy::too_many_arguments)]
    fn actor_step(
        &mut self,
        be: &B,
        h_q: &B::Tensor,
        h_pi: &B::Tensor,
        obs: &B::Tensor,
        t: usize,
        b: usize,
        sb: &[SeedBatch],
        alpha: &[f64],
        out: &mut [SeedUpdate],
    ) {
        let (ns, n, ad, f, nq) = (self.seeds, t * b, self.act_dim, self.feat_dim(), self.cfg.critics());
        let (rule, enc_kind) = (self.cfg.rule, self.cfg.encoder);
        let cfg = self.cfg.clone();
        let enc_lr = cfg.encoder_lr.unwrap_or(cfg.lr);
        let live = |out: &[SeedUpdate], s: usize| matches!(out[s], SeedUpdate::Stats(_));
        let cur_in = self.seq_rows(be, h_pi, 0, t, b, &self.cur);
        let out_t = self.actor.mlp.forward(be, &self.actor.ps, &cur_in, n, &self.actor.work);
        let a_next_t = self.act_next.sub(0, &[ns, n, ad]);
        // SAC: the head's output, the noise, the squashed actions and their log-probabilities
        let mut sac: Vec<Squashed> = Vec::new();
        let a_dev = if rule == Rule::Sac {
            let o = host(be, &out_t);
            let mut a_all = vec![0.0; ns * n * ad];
            for s in 0..ns {
                let os = o[s * n * 2 * ad..][..n * 2 * ad].to_vec();
                let eps = if live(out, s) { self.normals(s, n * ad) } else { vec![0.0; n * ad] };
                let (a, logp) = self.squash(&os, &eps, n);
                a_all[s * n * ad..][..n * ad].copy_from_slice(&a);
                sac.push((os, eps, a, logp));
            }
            upload(be, &a_next_t, &a_all);
            a_next_t.clone()
        } else {
            out_t.clone()
        };
        // Q of the new actions, through the updated critic heads and the detached summaries
        let xa = self.critic_input(be, h_q, 0, &a_dev, t, b);
        let qa = host(be, &self.critic.mlp.forward(be, &self.critic.ps, &xa, n, &self.critic.work));
        let mut dqa = vec![0.0; ns * nq * n];
        let mut qpi = vec![0.0; ns * n];
        for s in 0..ns {
            if !live(out, s) {
                continue;
            }
            let w = &sb[s].w;
            for i in 0..n {
                let (q1, q2) = (qa[s * nq * n + i], if nq == 2 { qa[(s * nq + 1) * n + i] } else { 0.0 });
                let k = if rule == Rule::Sac && nq == 2 && q2 < q1 { 1 } else { 0 };
                dqa[(s * nq + k) * n + i] = -w[i];
                qpi[s * n + i] = qa[(s * nq + k) * n + i];
            }
        }
        let dq_t = self.dq.sub(0, &[ns * nq, n, 1]);
        upload(be, &dq_t, &dqa);
        // dL/da: the critics' input gradient in the action columns (the critics already
        // stepped, so their parameter gradients are not needed)
        let dxa_t = self.dxq.sub(0, &[ns * nq, n, ad]);
        self.critic.mlp.input_grad(be, &self.critic.ps, n, &self.critic.work, &dq_t, f..f + ad, &dxa_t);
        let dxa = host(be, &dxa_t);
        let width = if rule == Rule::Sac { 2 * ad } else { ad };
        let mut dout = vec![0.0; ns * n * width];
        for s in 0..ns {
            if !live(out, s) {
                continue;
            }
            let w = &sb[s].w;
            let mut da = vec![0.0; n * ad];
            for k in 0..nq {
                for (i, d) in da.iter_mut().enumerate() {
                    *d += dxa[(s * nq + k) * n * ad + i];
                }
            }
            let mut actor_loss: f64 = -(0..n).map(|i| w[i] * qpi[s * n + i]).sum::<f64>();
            let g = &mut dout[s * n * width..][..n * width];
            match sac.get(s) {
                None => g.copy_from_slice(&da),
                Some((o, eps, a, logp)) => {
                    let al = alpha[s];
                    actor_loss += al * (0..n).map(|i| w[i] * logp[i]).sum::<f64>();
                    // through a = tanh(u), u = μ + σ ε and log π(a) (see `squash`):
                    // ∂logπ/∂u = 2a, ∂logπ/∂logσ (at fixed u) = −1, ∂u/∂logσ = σ ε
                    for i in 0..n {
                        for dd in 0..ad {
                            let ai = a[i * ad + dd];
                            let raw_ls = o[i * 2 * ad + ad + dd];
                            let ls = raw_ls.clamp(LOG_STD_MIN, LOG_STD_MAX);
                            let du = da[i * ad + dd] * (1.0 - ai * ai) + al * w[i] * 2.0 * ai;
                            g[i * 2 * ad + dd] = du;
                            let inside = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw_ls);
                            g[i * 2 * ad + ad + dd] =
                                if inside { du * ls.exp() * eps[i * ad + dd] - al * w[i] } else { 0.0 };
                        }
                    }
                }
            }
            if !actor_loss.is_finite() {
                g.iter_mut().for_each(|x| *x = 0.0);
                out[s] = SeedUpdate::Diverged(format!(
                    "actor loss is {actor_loss} at update {}: training diverged",
                    self.updates
                ));
                continue;
            }
            if let SeedUpdate::Stats(st) = &mut out[s] {
                st.actor_loss = Some(actor_loss);
            }
        }
        let dout_t = self.dout.sub(0, &[ns, n, width]);
        upload(be, &dout_t, &dout);
        self.actor.ps.zero_grads(be);
        let dfeat = self.dfeat_head.sub(0, &[ns, n, f]);
        let actor_has_enc = enc_kind == Encoder::PerNetwork;
        self.actor.mlp.backward(
            be,
            &self.actor.ps,
            &cur_in,
            n,
            &self.actor.work,
            &dout_t,
            actor_has_enc.then_some(&dfeat),
        );
        if let Some(enc) = self.actor_enc.as_mut() {
            let full = enc.dfeat.sub(0, &[ns, t + 1, b, f]);
            let seq = (t + 1) * b * f;
            be.copy_blocks(Some(&dfeat), &full, &Blocks::rows(ns, n * f, n * f, seq));
            be.copy_blocks(None, &full.sub(n * f, &[ns * seq - n * f]), &Blocks::rows(ns, b * f, 0, seq));
            enc.ps.zero_grads(be);
            enc.rnn.backward(be, &enc.ps, obs, t + 1, b, &enc.work, None, &full, None);
            Self::adam(be, &mut enc.ps, enc_lr, cfg.grad_clip, &self.scratch);
        }
        Self::adam(be, &mut self.actor.ps, cfg.lr, cfg.grad_clip, &self.scratch);

        // 5. temperature
        for (s, (_, _, _, logp)) in sac.iter().enumerate() {
            let SeedUpdate::Stats(st) = &mut out[s] else { continue };
            let w = &sb[s].w;
            let target_entropy = -(ad as f64);
            let grad = if cfg.masked_alpha_loss {
                (0..n).map(|i| w[i] * (-logp[i] - target_entropy)).sum::<f64>()
            } else {
                // the reference averages over every cell of the padded batch; this seed's own
                // padding (its longest episode), not the other seeds'
                let valid = sb[s].mask.iter().rposition(|&m| m > 0.0).map(|i| i / b + 1).unwrap_or(0) * b;
                logp[..valid].iter().map(|&l| -l - target_entropy).sum::<f64>() / valid.max(1) as f64
            };
            st.alpha_loss = Some(self.log_alpha[s] * grad);
            st.entropy = Some(-masked_mean(logp, w));
            if cfg.autotune_alpha {
                let (m, v, k) = &mut self.alpha_adam[s];
                *k += 1;
                *m = 0.9 * *m + 0.1 * grad;
                *v = 0.999 * *v + 0.001 * grad * grad;
                let mh = *m / (1.0 - 0.9f64.powi(*k as i32));
                let vh = *v / (1.0 - 0.999f64.powi(*k as i32));
                self.log_alpha[s] -= cfg.lr * mh / (vh.sqrt() + 1e-8);
            }
        }
    }

    /// A frozen copy of seed 0's acting networks (one-seed agents).
    pub fn policy(&self, be: &B) -> Policy<B> {
        self.policy_of(be, 0)
    }

    /// A frozen copy of seed `s`'s acting networks (actor and its summarizer).
    pub fn policy_of(&self, be: &B, s: usize) -> Policy<B> {
        let mut p = self.empty_policy(be, s);
        self.refresh(be, &mut p);
        p
    }

    /// Seed `s`'s acting networks on another backend `pb` (acting on the CPU while training on
    /// a GPU: one action is a few small products, cheaper on the host than a GPU round trip).
    pub fn policy_on<P: Backend>(&self, be: &B, pb: &P, s: usize) -> Policy<P> {
        let mut p = self.empty_policy(pb, s);
        self.refresh_on(be, pb, &mut p);
        p
    }

    fn acting_enc(&self) -> Option<&Enc<B>> {
        self.actor_enc.as_ref().or(self.shared.as_ref())
    }

    /// Zeroed acting networks of seed `s` (one module each) on `pb`.
    fn empty_policy<P: Backend>(&self, pb: &P, s: usize) -> Policy<P> {
        let ns = self.seeds;
        let shell = |ps: &Params<B>| {
            let (layout, len) = ps.group_layout(ns);
            Params::<P>::zeros_like(pb, &layout, len)
        };
        let enc = self.acting_enc().map(|e| {
            let mut rnn = e.rnn.clone();
            rnn.modules = 1;
            let (work, st) = (rnn.work(pb, 1, 1), rnn.zero_state(pb, 1));
            (rnn, shell(&e.ps), work, st)
        });
        let mut mlp = self.actor.mlp.clone();
        mlp.layers.iter_mut().for_each(|l| l.modules = 1);
        Policy {
            seed: s,
            enc,
            work: mlp.work(pb, 1),
            mlp,
            head: shell(&self.actor.ps),
            x: pb.zeros(&[1, 1, 1, self.in_dim]),
            prev_action: vec![0.0; self.act_dim],
        }
    }

    /// Copy the seed's current weights into `p` (the reference refreshes the acting copy at
    /// episode ends) and reset its recurrent state.
    pub fn refresh(&self, be: &B, p: &mut Policy<B>) {
        if let (Some((_, ps, _, _)), Some(e)) = (&p.enc, self.acting_enc()) {
            e.ps.copy_group_into(be, p.seed, ps);
        }
        self.actor.ps.copy_group_into(be, p.seed, &p.head);
        self.reset(be, p);
    }

    /// [`Agent::refresh`] for a policy on another backend: the weights go through the host.
    pub fn refresh_on<P: Backend>(&self, be: &B, pb: &P, p: &mut Policy<P>) {
        let (s, ns) = (p.seed, self.seeds);
        let move_to = |src: &Params<B>, dst: &Params<P>| {
            let all: Vec<f64> = be.read(&src.values).into_iter().map(|x| x.to_f64()).collect();
            let v: Vec<P::Elem> = src.group_slice(&all, s, ns).into_iter().map(P::Elem::from_f64).collect();
            pb.write(&dst.values, &v);
        };
        if let (Some((_, ps, _, _)), Some(e)) = (&p.enc, self.acting_enc()) {
            move_to(&e.ps, ps);
        }
        move_to(&self.actor.ps, &p.head);
        self.reset(pb, p);
    }

    /// Zero the policy's recurrent state and previous action (episode start).
    pub fn reset<P: Backend>(&self, pb: &P, p: &mut Policy<P>) {
        if let Some((_, _, _, st)) = &p.enc {
            for t in st.h.iter().chain(&st.c) {
                pb.fill(t, 0.0);
            }
        }
        p.prev_action.iter_mut().for_each(|a| *a = 0.0);
    }

    /// The summarizer's features after reading `obs` (and the previous action), carrying the
    /// policy's state.
    fn acting_features<P: Backend>(&self, pb: &P, p: &mut Policy<P>, obs: &[f64]) -> P::Tensor {
        let mut x: Vec<f64> = obs.to_vec();
        if self.in_dim > self.obs_dim {
            x.extend(p.prev_action.iter().map(|&a| a as f64));
        }
        upload(pb, &p.x, &x);
        match &p.enc {
            Some((rnn, ps, work, st)) => {
                rnn.forward(pb, ps, &p.x, 1, 1, work, false, Some(st)).reshape(&[1, 1, rnn.hidden])
            }
            None => p.x.reshape(&[1, 1, self.in_dim]),
        }
    }

    /// One action of the policy's seed for observation `obs`, carrying the policy's state:
    /// deterministic (`μ`, `tanh(mean)`) or exploring (Gaussian noise for DDPG/TD3, a sample for
    /// SAC, from the seed's generator). The policy may live on another backend than the agent's
    /// (see [`Agent::policy_on`]).
    pub fn act<P: Backend>(&mut self, pb: &P, p: &mut Policy<P>, obs: &[f64], deterministic: bool) -> Vec<f64> {
        let (ad, s) = (self.act_dim, p.seed);
        let feat = self.acting_features(pb, p, obs);
        let out = host(pb, &p.mlp.forward(pb, &p.head, &feat, 1, &p.work));
        let a: Vec<f64> = match self.cfg.rule {
            Rule::Sac if deterministic => out[..ad].iter().map(|m| m.tanh()).collect(),
            Rule::Sac => {
                let eps = self.normals(s, ad);
                self.squash(&out, &eps, 1).0
            }
            _ if deterministic => out,
            _ => {
                let noise = self.cfg.exploration_noise;
                out.iter().map(|&m| (m + noise * self.rng[s].normal()).clamp(-1.0, 1.0)).collect()
            }
        };
        p.prev_action = a.iter().map(|&v| v as f32).collect();
        a
    }

    /// Advance the policy's state as [`Agent::act`] would have on `obs`, with `action` the
    /// action that was taken (restores a checkpointed episode's acting state without
    /// drawing noise).
    pub fn observe<P: Backend>(&self, pb: &P, p: &mut Policy<P>, obs: &[f64], action: &[f64]) {
        if p.enc.is_some() {
            self.acting_features(pb, p, obs);
        }
        p.prev_action = action.iter().map(|&v| v as f32).collect();
    }

    /// Make seed `s`'s first critic non-finite (fault injection for tests: `ROCP_FAULT`).
    pub fn poison_seed(&self, be: &B, s: usize) {
        let l = &self.critic.mlp.layers[0];
        let n = l.outputs * l.inputs;
        let _ = self.critic.ps.set_module(be, &l.weight, s * self.cfg.critics(), &vec![f64::NAN; n]);
    }

    /// The parameter sets by name, for the divergence check.
    fn named_sets(&self) -> Vec<(&'static str, &Params<B>)> {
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
        sets
    }

    /// Per seed: `None` when every parameter and log α are finite, else what is not.
    pub fn parameter_check_seeds(&self, be: &B) -> Vec<Option<String>> {
        let ns = self.seeds;
        let mut bad: Vec<Option<String>> = vec![None; ns];
        for (name, ps) in self.named_sets() {
            let all = if ns == 1 {
                be.sum_squares(&ps.values, &self.scratch);
                host(be, &self.scratch)
            } else {
                host(be, &ps.values)
            };
            for (s, slot) in bad.iter_mut().enumerate() {
                let finite = if ns == 1 {
                    all[0].is_finite()
                } else {
                    ps.group_slice(&all, s, ns).iter().all(|x| x.is_finite())
                };
                if slot.is_none() && !finite {
                    *slot = Some(format!(
                        "{name} parameters are not finite after update {}: training diverged",
                        self.updates
                    ));
                }
            }
        }
        for (s, slot) in bad.iter_mut().enumerate() {
            if slot.is_none() && !self.log_alpha[s].is_finite() {
                *slot = Some(format!(
                    "log alpha is {} after update {}: training diverged",
                    self.log_alpha[s], self.updates
                ));
            }
        }
        bad
    }

    /// Every parameter and log α finite (a one-seed agent; the first bad seed otherwise).
    pub fn parameter_check(&self, be: &B) -> Result<()> {
        match self.parameter_check_seeds(be).into_iter().flatten().next() {
            Some(msg) => bail!(msg),
            None => Ok(()),
        }
    }

    /// Everything of seed `s` but the networks' tensors, for checkpoints.
    fn scalars(&self, s: usize) -> serde_json::Value {
        let (m, v, k) = self.alpha_adam[s];
        serde_json::json!({
            "log_alpha": self.log_alpha[s],
            "alpha_adam": [m, v, k],
            "updates": self.updates,
            "rng": self.rng[s].position(),
        })
    }

    /// Write a one-seed agent's checkpoint files into `dir` ([`Agent::save_seed`] of seed 0).
    pub fn save(&self, be: &B, dir: &Path) -> Result<()> {
        self.save_seed(be, 0, dir)
    }

    /// Write seed `s`'s parameter sets with their optimizer state, its actor in `torch.nn`
    /// layout, and its scalars and RNG position into `dir`: the files a one-seed agent of that
    /// seed writes.
    pub fn save_seed(&self, be: &B, s: usize, dir: &Path) -> Result<()> {
        let ns = self.seeds;
        for (role, ps) in self.params() {
            crate::store::save_params_group(be, ps, s, ns, &dir.join(format!("state_{role}.safetensors")))?;
        }
        self.actor.ps.save_module(be, s, "", &dir.join("actor.safetensors"))?;
        if let Some(e) = &self.actor_enc {
            e.ps.save_module(be, s, "", &dir.join("actor_summarizer.safetensors"))?;
        }
        if let Some(e) = &self.shared {
            e.ps.save_module(be, s, "", &dir.join("summarizer.safetensors"))?;
        }
        let json = dir.join("agent.json");
        std::fs::write(&json, self.scalars(s).to_string()).with_context(|| format!("writing {}", json.display()))?;
        Ok(())
    }

    /// Restore what [`Agent::save`] wrote into a one-seed agent.
    pub fn load(&mut self, be: &B, dir: &Path) -> Result<()> {
        self.load_seed(be, 0, dir)
    }

    /// Restore seed `s` from what [`Agent::save_seed`] (of any seed, same architecture) wrote.
    pub fn load_seed(&mut self, be: &B, s: usize, dir: &Path) -> Result<()> {
        let ns = self.seeds;
        let roles: Vec<&'static str> = self.params().into_iter().map(|(r, _)| r).collect();
        for role in roles {
            let ps = self.params_mut(role);
            crate::store::load_params_group(be, ps, s, ns, &dir.join(format!("state_{role}.safetensors")))?;
        }
        let path = dir.join("agent.json");
        let text = std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        let bad = || anyhow::anyhow!("{}: malformed agent.json", dir.display());
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|_| bad())?;
        self.log_alpha[s] = v["log_alpha"].as_f64().ok_or_else(bad)?;
        let a = &v["alpha_adam"];
        self.alpha_adam[s] =
            (a[0].as_f64().ok_or_else(bad)?, a[1].as_f64().ok_or_else(bad)?, a[2].as_u64().ok_or_else(bad)? as u32);
        self.updates = v["updates"].as_u64().ok_or_else(bad)?;
        let r = &v["rng"];
        self.rng[s] = HostRng::restore(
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
