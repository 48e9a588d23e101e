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
//! Everything runs on the backend: networks, their backward passes, Adam, and the loss algebra
//! (`backend::losses`: targets, losses and their gradients, the temperature, statistics). An
//! update uploads the batches in one write and reads nothing back; the statistics and
//! divergence flags of an evaluation window are read once, by [`Agent::take_stats`].

use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{AgentConfig, Encoder, Rule};
use crate::backend::losses::{self, stat, AlphaStep, LossShape, SacGrad};
use crate::backend::{Act, Backend, Binary, Blocks, Scalar, TensorView};
use crate::nn::{Clip, HostRng, Mlp, MlpWork, Params, ParamsBuilder, Rnn, RnnState, RnnWork};
use crate::replay::Batch;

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

/// What one seed's updates since the last [`Agent::take_stats`] left.
#[derive(Clone, Debug)]
pub enum SeedUpdate {
    /// The seed had no batch (stopped, or nothing to sample yet): its networks got no gradient.
    Skipped,
    /// The means of its statistics over those updates.
    Stats(UpdateStats),
    /// A loss became non-finite; the message names it and the update.
    Diverged(String),
}

/// Which noise an update draws (each has its own counter range per update).
#[derive(Clone, Copy)]
enum Noise {
    /// TD3's target smoothing or SAC's next-action sample.
    Target = 0,
    /// SAC's sample of the current actions.
    Actor = 1,
}

/// The Philox counter of update `u`'s noise `which`: every update and purpose owns 2^30
/// numbers of the seed's stream, so no draw depends on batch sizes.
fn noise_counter(u: u64, which: Noise) -> u64 {
    (u << 32) | ((which as u64) << 30)
}

/// The noise stream of a seed (from its agent seed).
fn noise_key(seed: u64) -> u64 {
    let mut z = seed ^ 0x6e6f_6973_655f_6b65;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The message of a seed's recorded divergence, if any (a row of the statistics).
fn divergence(row: &[f64]) -> Option<String> {
    let at = row[stat::DIVERGED_AT];
    if at == 0.0 {
        return None;
    }
    let (what, value) = (row[stat::DIVERGED_WHAT] as usize, row[stat::DIVERGED_VALUE]);
    let name = match what {
        3 => "actor loss".to_string(),
        k => format!("critic {k} loss"),
    };
    Some(format!("{name} is {value} at update {at}: training diverged"))
}

/// One update's batches on the device: views of the upload buffer (`obs_q`: the observations
/// once per critic module, for per-network critic summarizers; else `obs`).
struct BatchViews<B: Backend> {
    obs: B::Tensor,
    obs_q: B::Tensor,
    act: B::Tensor,
    rew: B::Tensor,
    done: B::Tensor,
    w: B::Tensor,
    w_alpha: B::Tensor,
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
    /// RSAC runs its actor's head once over all T+1 steps, for the TD target's next actions and
    /// the actor step together (default); false: once for each, as the reference does
    /// (`one_actor_head_pass_equals_two` compares the two).
    pub actor_head_once: bool,
    /// Encoder input: observation (and previous action when `prev_action`).
    in_dim: usize,
    t_max: usize,
    b_max: usize,
    actor_enc: Option<Enc<B>>,
    critic_enc: Option<Enc<B>>,
    shared: Option<Enc<B>>,
    actor: Head<B>,
    critic: Head<B>,
    /// Per seed `[S]`: log of the temperature, on the device.
    log_alpha: B::Tensor,
    /// Per seed `[S, 3]`: Adam's m, v and step count of log α.
    alpha_opt: B::Tensor,
    /// Per seed `[S, stat::WIDTH]`: the window's statistics and divergence flag.
    stats: B::Tensor,
    /// Per seed `[S, 4]`: the key of its update-noise stream (`losses::key_words`).
    noise_keys: B::Tensor,
    /// Per seed: exploration noise while acting.
    rng: Vec<HostRng>,
    /// Updates taken (the seeds update in lockstep).
    pub updates: u64,
    // device scratch, sized for t_max x b_max per seed
    /// The per-update upload: obs, actions, rewards, done flags, loss weights (`upload_batches`).
    batch: B::Tensor,
    /// The encoder input once per critic module (per-network critic summarizers).
    obs_q: B::Tensor,
    act_next: B::Tensor,
    eps: B::Tensor,
    y: B::Tensor,
    logp: B::Tensor,
    logp_next: B::Tensor,
    xq: B::Tensor,
    dq: B::Tensor,
    dxq: B::Tensor,
    dout: B::Tensor,
    dfeat_head: B::Tensor,
    /// RSAC's actor head over all T+1 steps: the rows the TD target or the actor step
    /// reads, contiguous `[S, T·B, 2·act]`, and the loss gradient of every step `[S, (T+1)·B, 2·act]`.
    head_rows: B::Tensor,
    dout_all: B::Tensor,
    /// Current / next rows of every seed's summaries, contiguous.
    cur: B::Tensor,
    next: B::Tensor,
    tmp: [B::Tensor; 2],
    scratch: B::Tensor,
    /// Gradient-norm clipping (`grad_clip`), one norm per seed and network.
    clip: Option<Clip<B>>,
}

fn host<B: Backend>(be: &B, t: &B::Tensor) -> Vec<f64> {
    be.read(t).into_iter().map(|x| x.to_f64()).collect()
}

fn upload<B: Backend>(be: &B, t: &B::Tensor, v: &[f64]) {
    be.write(t, &v.iter().map(|&x| B::Elem::from_f64(x)).collect::<Vec<_>>());
}

fn from_f64<B: Backend>(be: &B, v: &[f64], shape: &[usize]) -> B::Tensor {
    be.from_host(&v.iter().map(|&x| B::Elem::from_f64(x)).collect::<Vec<_>>(), shape)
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

/// One seed's per-cell values on the host, padded to the update's `T` steps (zeros for a seed
/// without a batch, which makes every loss op skip it).
struct SeedBatch {
    rew: Vec<f64>,
    done: Vec<f64>,
    /// Loss weights: mask / number of valid cells.
    w: Vec<f64>,
    /// The temperature loss's weights: `w` (masked), or, as the reference, uniform over every
    /// cell of the seed's padded batch (up to its longest episode).
    w_alpha: Vec<f64>,
}

impl SeedBatch {
    fn new(batch: Option<&Batch>, n: usize, b: usize, masked_alpha: bool) -> SeedBatch {
        let pad = |v: &[f32]| {
            let mut o: Vec<f64> = v.iter().map(|&x| x as f64).collect();
            o.resize(n, 0.0);
            o
        };
        let Some(bt) = batch else {
            return SeedBatch { rew: vec![0.0; n], done: vec![0.0; n], w: vec![0.0; n], w_alpha: vec![0.0; n] };
        };
        let mask = pad(&bt.mask);
        let msum: f64 = mask.iter().sum();
        let w: Vec<f64> = mask.iter().map(|&m| m / msum.max(1.0)).collect();
        let w_alpha = if masked_alpha {
            w.clone()
        } else {
            let valid = mask.iter().rposition(|&m| m > 0.0).map(|i| i / b + 1).unwrap_or(0) * b;
            (0..n).map(|i| if i < valid { 1.0 / valid as f64 } else { 0.0 }).collect()
        };
        SeedBatch { rew: pad(&bt.rew), done: pad(&bt.done), w, w_alpha }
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
        // (RSAC runs its actor's head over all T+1 steps: `whole_head` in `update_seeds`)
        let actor = Head::new(
            be,
            widen_mlp(actor_mlp.unwrap()),
            ParamsBuilder::stack(actor_parts).build(be),
            cfg.rule != Rule::Sac,
            (t_max + 1) * b_max,
        );
        let critic =
            Head::new(be, widen_mlp(critic_mlp.unwrap()), ParamsBuilder::stack(critic_parts).build(be), true, rows);
        let z = |n: usize| be.zeros(&[n.max(1)]);
        let fa = feat + act_dim;
        let per_net_q = cfg.encoder == Encoder::PerNetwork;
        let keys: Vec<f64> = seeds.iter().flat_map(|&s| losses::key_words(noise_key(s))).collect();
        let entries = [Some(&actor.ps), Some(&critic.ps)]
            .into_iter()
            .chain([&actor_enc, &critic_enc, &shared].map(|e| e.as_ref().map(|e| &e.ps)))
            .flatten()
            .map(|ps| ps.entries.len())
            .max()
            .unwrap_or(1);
        let clip = cfg.grad_clip.map(|c| Clip::new(be, c as f32, ns, entries));
        Agent {
            log_alpha: from_f64(be, &vec![cfg.alpha_init.ln(); ns], &[ns]),
            alpha_opt: z(3 * ns),
            stats: z(ns * stat::WIDTH),
            noise_keys: from_f64(be, &keys, &[ns, 4]),
            batch: z(ns * (t_max + 1) * b_max * in_dim + ns * rows * (act_dim + 4)),
            obs_q: z(if per_net_q { ns * nq * (t_max + 1) * b_max * in_dim } else { 1 }),
            act_next: z(ns * rows * act_dim),
            eps: z(ns * rows * act_dim),
            y: z(ns * rows),
            logp: z(ns * rows),
            logp_next: z(ns * rows),
            xq: z(ns * nq * rows * fa),
            dq: z(ns * nq * rows),
            dxq: z(ns * nq * rows * fa),
            dout: z(ns * rows * actor_out),
            head_rows: z(ns * rows * actor_out),
            dout_all: z(ns * (t_max + 1) * b_max * actor_out),
            dfeat_head: z(ns * rows * feat),
            cur: z(ns * rows * feat),
            next: z(ns * rows * feat),
            tmp: [z(2 * ns * rows * feat), z(ns * rows * feat)],
            scratch: z(1),
            clip,
            cfg,
            obs_dim,
            act_dim,
            seeds: ns,
            actor_head_once: true,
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

    /// Seed `s`'s log temperature (a read from the device).
    pub fn log_alpha(&self, be: &B, s: usize) -> f64 {
        host(be, &self.log_alpha.sub(s, &[1]))[0]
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
        Self::rows_of(be, self.seeds, self.feat_dim(), h, first, t, b, dst)
    }

    /// `seq_rows` of any width `f`: `h` is `[S, T+1, B, f]`.
    #[allow(clippy::too_many_arguments)]
    fn rows_of(
        be: &B,
        ns: usize,
        f: usize,
        h: &B::Tensor,
        first: usize,
        t: usize,
        b: usize,
        dst: &B::Tensor,
    ) -> B::Tensor {
        let n = t * b;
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

    /// `n` standard normals from seed `s`'s acting generator.
    fn normals(&mut self, s: usize, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng[s].normal()).collect()
    }

    fn adam(be: &B, ps: &mut Params<B>, lr: f64, clip: &Option<Clip<B>>) {
        ps.adam(be, lr as f32, clip.as_ref());
    }

    /// One gradient update of a one-seed agent on `batch`, and its statistics.
    pub fn update(&mut self, be: &B, batch: &Batch) -> Result<UpdateStats> {
        self.update_with(be, batch, true)
    }

    /// One update of a one-seed agent and its statistics (those of every update since the
    /// last [`Agent::take_stats`]); with `train_actor = false` only the critics (and their
    /// summarizers) and the targets step (tests use it to check which networks each loss
    /// reaches).
    pub fn update_with(&mut self, be: &B, batch: &Batch, train_actor: bool) -> Result<UpdateStats> {
        assert_eq!(self.seeds, 1, "update of a batched agent: use update_seeds");
        self.update_seeds(be, &[Some(batch)], train_actor);
        match self.take_stats(be).remove(0) {
            SeedUpdate::Stats(s) => Ok(s),
            SeedUpdate::Diverged(msg) => bail!(msg),
            SeedUpdate::Skipped => unreachable!("a batch was given"),
        }
    }

    /// The replay batches of every seed in one write (obs, actions, rewards, done flags and
    /// loss weights, padded to `t` steps), as views of the upload buffer.
    fn upload_batches(&self, be: &B, batches: &[Option<&Batch>], t: usize, b: usize) -> BatchViews<B> {
        let (ns, n, ad, nq) = (self.seeds, t * b, self.act_dim, self.cfg.critics());
        let obs_len = ns * (t + 1) * b * self.in_dim;
        let mut x: Vec<f64> = Vec::with_capacity(obs_len + ns * n * (ad + 4));
        for bt in batches {
            match bt {
                Some(bt) => x.extend(self.encoder_input(bt, t).iter().map(|&v| v as f64)),
                None => x.resize(x.len() + (t + 1) * b * self.in_dim, 0.0),
            }
        }
        for bt in batches {
            let start = x.len();
            if let Some(bt) = bt {
                x.extend(bt.act.iter().map(|&v| v as f64));
            }
            x.resize(start + n * ad, 0.0);
        }
        let sb: Vec<SeedBatch> =
            batches.iter().map(|bt| SeedBatch::new(*bt, n, b, self.cfg.masked_alpha_loss)).collect();
        let fields: [fn(&SeedBatch) -> &Vec<f64>; 4] = [|s| &s.rew, |s| &s.done, |s| &s.w, |s| &s.w_alpha];
        for field in fields {
            sb.iter().for_each(|s| x.extend_from_slice(field(s)));
        }
        upload(be, &self.batch.sub(0, &[x.len()]), &x);
        let mut at = 0;
        let mut view = |shape: &[usize]| {
            let v = self.batch.sub(at, shape);
            at += v.len();
            v
        };
        let obs = view(&[ns, t + 1, b, self.in_dim]);
        let act = view(&[ns, n, ad]);
        let (rew, done, w, w_alpha) = (view(&[ns, n]), view(&[ns, n]), view(&[ns, n]), view(&[ns, n]));
        // per-network critic summarizers read the seed's observations once per critic
        let obs_q = if self.cfg.encoder == Encoder::PerNetwork {
            let per = (t + 1) * b * self.in_dim;
            let o = self.obs_q.sub(0, &[ns * nq, t + 1, b, self.in_dim]);
            let rep = Blocks {
                dims: [ns, nq, 1, per],
                src_strides: [per, 0, 0],
                dst_strides: [nq * per, per, 0],
                value: 0.0,
            };
            be.copy_blocks(Some(&obs), &o, &rep);
            o
        } else {
            obs.clone()
        };
        BatchViews { obs, obs_q, act, rew, done, w, w_alpha }
    }

    /// One update of every seed on its own batch (`None`: the seed gets no gradient and adds
    /// nothing to its statistics). Batches must have the same `b`; shorter ones are padded to
    /// the longest. The batch goes up in one write and nothing comes back: statistics and
    /// divergence flags stay on the device until [`Agent::take_stats`], and the recorded work
    /// is submitted once at the end.
    pub fn update_seeds(&mut self, be: &B, batches: &[Option<&Batch>], train_actor: bool) {
        let ns = self.seeds;
        assert_eq!(batches.len(), ns, "one batch (or None) per seed");
        let Some(b) = batches.iter().flatten().map(|x| x.b).next() else {
            return;
        };
        let t = batches.iter().flatten().map(|x| x.t).max().unwrap();
        assert!(batches.iter().flatten().all(|x| x.b == b), "batches of different sizes");
        assert!(t <= self.t_max && b <= self.b_max, "batch {t}x{b} exceeds the agent's {}x{}", self.t_max, self.b_max);
        let (n, ad, f, nq) = (t * b, self.act_dim, self.feat_dim(), self.cfg.critics());
        let (rule, enc_kind) = (self.cfg.rule, self.cfg.encoder);
        let cfg = self.cfg.clone();
        let enc_lr = cfg.encoder_lr.unwrap_or(cfg.lr);
        let sh = LossShape { seeds: ns, critics: nq, rows: n, act: ad };
        let bt = self.upload_batches(be, batches, t, b);
        let (obs, obs_q) = (&bt.obs, &bt.obs_q);

        // 1. summaries (online passes keep activations for BPTT)
        let h_q = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), false, obs_q, t, b, true),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), false, obs, t, b, true),
        };
        // TD3 steps its actor (and the targets) every policy_delay updates: the actor's own
        // summaries are needed then, and by SAC for its next actions, never otherwise
        let delayed_step = rule != Rule::Td3 || (self.updates + 1).is_multiple_of(cfg.policy_delay.max(1));
        let actor_steps = train_actor && delayed_step;
        let h_pi = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork if actor_steps || rule == Rule::Sac => {
                Self::summaries(be, self.actor_enc.as_ref().unwrap(), false, obs, t, b, true)
            }
            Encoder::PerNetwork => obs.clone(), // unused this update
            Encoder::Shared => h_q.clone(),     // detached: the actor never trains the shared summarizer
        };
        let h_q_targ = match enc_kind {
            Encoder::None => obs.clone(),
            Encoder::PerNetwork => Self::summaries(be, self.critic_enc.as_ref().unwrap(), true, obs_q, t, b, false),
            Encoder::Shared => Self::summaries(be, self.shared.as_ref().unwrap(), true, obs, t, b, false),
        };
        let h_pi_targ = match (enc_kind, rule) {
            (Encoder::None, _) => obs.clone(),
            (Encoder::PerNetwork, Rule::Sac) => h_pi.clone(),
            (Encoder::PerNetwork, _) => Self::summaries(be, self.actor_enc.as_ref().unwrap(), true, obs, t, b, false),
            (Encoder::Shared, _) => h_q_targ.clone(),
        };

        // RSAC, when its actor steps: the actor's head once over all T+1 steps of its own
        // summaries. The next actions of the TD target need steps 1..=T of them and the actor
        // step steps 0..T, through the same weights (the actor steps last), so one pass serves
        // both (the reference makes two); the actor's backward then runs over every step, the
        // last one's gradient zero. (RSAC-Share's next actions read the target summarizer's
        // features instead.)
        let once = self.actor_head_once && rule == Rule::Sac && enc_kind == Encoder::PerNetwork && actor_steps;
        let whole_head = once.then(|| {
            let x = h_pi.reshape(&[ns, (t + 1) * b, f]);
            self.actor.mlp.forward(be, &self.actor.ps, &x, (t + 1) * b, &self.actor.work)
        });

        // 2. target y = r + γ(1−d)(min_k Q'_k(h'_next, a') − α log π(a'|h_next))
        let next_in = || self.seq_rows(be, &h_pi_targ, 1, t, b, &self.next);
        let eps = self.eps.sub(0, &[ns, n, ad]);
        let a_buf = self.act_next.sub(0, &[ns, n, ad]);
        let logp_next = self.logp_next.sub(0, &[ns, n]);
        let (a_next, soft) = match rule {
            Rule::Ddpg => {
                (self.actor.mlp.forward(be, self.actor.targ.as_ref().unwrap(), &next_in(), n, &self.actor.aux), None)
            }
            Rule::Td3 => {
                let mu = self.actor.mlp.forward(be, self.actor.targ.as_ref().unwrap(), &next_in(), n, &self.actor.aux);
                be.randn_streams(&eps, &self.noise_keys, noise_counter(self.updates, Noise::Target));
                be.smooth_action(&mu, &eps, cfg.target_noise, cfg.target_noise_clip, &a_buf);
                (a_buf, None)
            }
            Rule::Sac => {
                let head = match &whole_head {
                    Some(all) => Self::rows_of(be, ns, self.actor.mlp.outputs(), all, 1, t, b, &self.head_rows),
                    None => self.actor.mlp.forward(be, &self.actor.ps, &next_in(), n, &self.actor.aux),
                };
                be.randn_streams(&eps, &self.noise_keys, noise_counter(self.updates, Noise::Target));
                be.squash(&sh, &head, &eps, &a_buf, &logp_next);
                (a_buf, Some(&logp_next))
            }
        };
        let xq_next = self.critic_input(be, &h_q_targ, 1, &a_next, t, b);
        let q_next = self.critic.mlp.forward(be, self.critic.targ.as_ref().unwrap(), &xq_next, n, &self.critic.aux);
        let y = self.y.sub(0, &[ns, n]);
        be.td_target(&sh, &q_next, soft, &self.log_alpha, &bt.rew, &bt.done, cfg.gamma, &y);

        // 3. critics: Σ_k masked-mean (Q_k(h, a) − y)², one step of each critic and its encoder
        let xq = self.critic_input(be, &h_q, 0, &bt.act, t, b);
        let q = self.critic.mlp.forward(be, &self.critic.ps, &xq, n, &self.critic.work);
        let dq = self.dq.sub(0, &[ns * nq, n, 1]);
        be.critic_loss(&sh, &q, &y, &bt.w, &dq, &self.stats, self.updates + 1);
        self.critic.ps.zero_grads(be);
        let dxq = self.dxq.sub(0, &[ns * nq, n, f + ad]);
        let with_enc = enc_kind != Encoder::None;
        self.critic.mlp.backward(be, &self.critic.ps, &xq, n, &self.critic.work, &dq, with_enc.then_some(&dxq));
        if with_enc {
            self.critic_encoder_step(be, &dxq, if enc_kind == Encoder::PerNetwork { obs_q } else { obs }, t, b, enc_lr);
        }
        Self::adam(be, &mut self.critic.ps, cfg.lr, &self.clip);
        self.updates += 1;

        // 4. actor (TD3: every policy_delay updates), and 5. SAC's temperature
        if actor_steps {
            self.actor_step(be, &sh, &h_q, &h_pi, whole_head.as_ref(), &bt, t, b);
        }

        // 6. targets: every update (DDPG, SAC) or with the actor (TD3)
        if delayed_step {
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
        be.flush();
    }

    /// The critics' summarizer(s) from the critic heads' input gradient `dxq`: BPTT and one
    /// Adam step (a shared summarizer gets the sum of the twin critics' gradients).
    fn critic_encoder_step(&mut self, be: &B, dxq: &B::Tensor, x: &B::Tensor, t: usize, b: usize, lr: f64) {
        let (ns, nq, f, ad, n) = (self.seeds, self.cfg.critics(), self.feat_dim(), self.act_dim, t * b);
        let enc = if self.cfg.encoder == Encoder::PerNetwork {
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
        let rows =
            Blocks { dims: [1, m, n, f], src_strides: [0, n * (f + ad), f + ad], dst_strides: [0, seq, f], value: 0.0 };
        if m == ns * nq {
            be.copy_blocks(Some(dxq), &dfeat, &rows);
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
            be.copy_blocks(Some(dxq), &both, &gather);
            let sum = self.tmp[1].sub(0, &[ns * n * f]);
            be.binary(Binary::Add, &both.sub(0, &[ns * n * f]), &both.sub(ns * n * f, &[ns * n * f]), &sum);
            be.copy_blocks(Some(&sum), &dfeat, &Blocks::rows(ns, n * f, n * f, seq));
        }
        enc.ps.zero_grads(be);
        enc.rnn.backward(be, &enc.ps, x, t + 1, b, &enc.work, None, &dfeat, None);
        Self::adam(be, &mut enc.ps, lr, &self.clip);
    }

    /// Steps 4 and 5: the actor (and its summarizer) on `masked-mean(α log π − min_k Q_k)` (or
    /// `−Q_1`), SAC's temperature on `masked-mean(−log π − H̄)`.
    #[allow(clippy::too_many_arguments)]
    fn actor_step(
        &mut self,
        be: &B,
        sh: &LossShape,
        h_q: &B::Tensor,
        h_pi: &B::Tensor,
        whole_head: Option<&B::Tensor>,
        bt: &BatchViews<B>,
        t: usize,
        b: usize,
    ) {
        let (ns, n, ad, f, nq) = (self.seeds, t * b, self.act_dim, self.feat_dim(), self.cfg.critics());
        let cfg = self.cfg.clone();
        let sac = cfg.rule == Rule::Sac;
        let width = self.actor.mlp.outputs();
        // the head's input: steps 0..T of the summaries, or all T+1 with `whole_head`
        let (rows, x) = match whole_head {
            Some(_) => ((t + 1) * b, h_pi.reshape(&[ns, (t + 1) * b, f])),
            None => (n, self.seq_rows(be, h_pi, 0, t, b, &self.cur)),
        };
        let head = match whole_head {
            Some(all) => Self::rows_of(be, ns, width, all, 0, t, b, &self.head_rows),
            None => self.actor.mlp.forward(be, &self.actor.ps, &x, n, &self.actor.work),
        };
        // SAC: a fresh sample a ~ π(·|h) and its log-probability; DDPG/TD3: a = μ(h)
        let (eps, logp) = (self.eps.sub(0, &[ns, n, ad]), self.logp.sub(0, &[ns, n]));
        let a_pi = if sac {
            let a = self.act_next.sub(0, &[ns, n, ad]);
            be.randn_streams(&eps, &self.noise_keys, noise_counter(self.updates - 1, Noise::Actor));
            be.squash(sh, &head, &eps, &a, &logp);
            a
        } else {
            head.clone()
        };
        // Q of the new actions, through the updated critic heads and the detached summaries
        let xa = self.critic_input(be, h_q, 0, &a_pi, t, b);
        let qa = self.critic.mlp.forward(be, &self.critic.ps, &xa, n, &self.critic.work);
        let dqa = self.dq.sub(0, &[ns * nq, n, 1]);
        let logp_term = sac.then_some(&logp);
        be.actor_loss(sh, &qa, logp_term, &self.log_alpha, &bt.w, sac, &dqa, &self.stats, self.updates);
        // dL/da: the critics' input gradient in the action columns (the critics already
        // stepped, so their parameter gradients are not needed), then through the sample
        let dxa = self.dxq.sub(0, &[ns * nq, n, ad]);
        self.critic.mlp.input_grad(be, &self.critic.ps, n, &self.critic.work, &dqa, f..f + ad, &dxa);
        let dout = self.dout.sub(0, &[ns, n, if sac { 2 * ad } else { ad }]);
        let through = sac.then_some(SacGrad { head: &head, eps: &eps, a: &a_pi, log_alpha: &self.log_alpha, w: &bt.w });
        be.actor_grad(sh, &dxa, through, &dout);
        // over every step (`whole_head`): the last one's gradient is zero
        let dout = match whole_head {
            Some(_) => {
                let all = self.dout_all.sub(0, &[ns, rows, width]);
                be.copy_blocks(Some(&dout), &all, &Blocks::rows(ns, n * width, n * width, rows * width));
                be.copy_blocks(
                    None,
                    &all.sub(n * width, &[ns * rows * width - n * width]),
                    &Blocks::rows(ns, b * width, 0, rows * width),
                );
                all
            }
            None => dout,
        };
        self.actor.ps.zero_grads(be);
        let actor_has_enc = cfg.encoder == Encoder::PerNetwork;
        // the summaries' gradient: straight into the encoder's `[S, T+1, B, f]` over every
        // step, else rows 0..T, then the last step's zeros
        let dfeat = match (whole_head, self.actor_enc.as_ref()) {
            (Some(_), Some(enc)) => enc.dfeat.sub(0, &[ns, rows, f]),
            _ => self.dfeat_head.sub(0, &[ns, n, f]),
        };
        self.actor.mlp.backward(be, &self.actor.ps, &x, rows, &self.actor.work, &dout, actor_has_enc.then_some(&dfeat));
        if let Some(enc) = self.actor_enc.as_mut() {
            let full = enc.dfeat.sub(0, &[ns, t + 1, b, f]);
            let seq = (t + 1) * b * f;
            if whole_head.is_none() {
                be.copy_blocks(Some(&dfeat), &full, &Blocks::rows(ns, n * f, n * f, seq));
                be.copy_blocks(None, &full.sub(n * f, &[ns * seq - n * f]), &Blocks::rows(ns, b * f, 0, seq));
            }
            enc.ps.zero_grads(be);
            enc.rnn.backward(be, &enc.ps, &bt.obs, t + 1, b, &enc.work, None, &full, None);
            Self::adam(be, &mut enc.ps, cfg.encoder_lr.unwrap_or(cfg.lr), &self.clip);
        }
        Self::adam(be, &mut self.actor.ps, cfg.lr, &self.clip);

        // 5. temperature
        if sac {
            let step = AlphaStep { lr: cfg.lr, target_entropy: -(ad as f64), autotune: cfg.autotune_alpha };
            be.alpha_step(sh, &logp, &bt.w_alpha, &self.log_alpha, &self.alpha_opt, &self.stats, step);
        }
    }

    /// Per seed, what its updates since the last call left: the means of their statistics
    /// (non-finite values skipped), the first divergence, or `Skipped` when it had no update.
    /// One read; the sums start again from zero (a divergence stays recorded).
    pub fn take_stats(&self, be: &B) -> Vec<SeedUpdate> {
        let (ns, w) = (self.seeds, stat::WIDTH);
        let all = host(be, &self.stats);
        be.copy_blocks(None, &self.stats, &Blocks::rows(ns, 2 * stat::COUNT, 0, w));
        (0..ns)
            .map(|s| {
                let row = &all[s * w..][..w];
                if let Some(msg) = divergence(row) {
                    return SeedUpdate::Diverged(msg);
                }
                let mean = |j: usize| (row[2 * j + 1] > 0.0).then(|| row[2 * j] / row[2 * j + 1]);
                // every update with a batch counts a finite critic loss (or flags a divergence)
                let Some(qf1_loss) = mean(stat::LOSS1) else { return SeedUpdate::Skipped };
                SeedUpdate::Stats(UpdateStats {
                    qf1_values: mean(stat::Q1).unwrap_or(f64::NAN),
                    qf2_values: mean(stat::Q2),
                    qf1_loss,
                    qf2_loss: mean(stat::LOSS2),
                    qf_corr: mean(stat::CORR),
                    actor_loss: mean(stat::ACTOR),
                    alpha: mean(stat::ALPHA),
                    alpha_loss: mean(stat::ALPHA_LOSS),
                    entropy: mean(stat::ENTROPY),
                })
            })
            .collect()
    }

    /// Per seed, the first non-finite loss recorded so far (one read; the statistics stay).
    pub fn divergences(&self, be: &B) -> Vec<Option<String>> {
        let all = host(be, &self.stats);
        all.chunks(stat::WIDTH).map(divergence).collect()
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
                let mut a = vec![0.0; ad];
                losses::squash_row(&out, &eps, &mut a);
                a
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
                let one = self.scratch.sub(0, &[1]);
                be.sum_squares(&ps.values, &one);
                host(be, &one)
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
        let log_alpha = host(be, &self.log_alpha);
        for (slot, la) in bad.iter_mut().zip(log_alpha) {
            if slot.is_none() && !la.is_finite() {
                *slot = Some(format!("log alpha is {la} after update {}: training diverged", self.updates));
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

    /// Everything of seed `s` but the networks' tensors, for checkpoints: log α and its Adam
    /// state, the statistics of the open evaluation window (so a resumed window averages
    /// exactly what an uninterrupted one does), the update count and the acting RNG.
    fn scalars(&self, be: &B, s: usize) -> serde_json::Value {
        let opt = host(be, &self.alpha_opt.sub(3 * s, &[3]));
        let stats = host(be, &self.stats.sub(s * stat::WIDTH, &[stat::WIDTH]));
        serde_json::json!({
            "log_alpha": self.log_alpha(be, s),
            "alpha_adam": [opt[0], opt[1], opt[2] as u64],
            "stats": stats,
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
        std::fs::write(&json, self.scalars(be, s).to_string())
            .with_context(|| format!("writing {}", json.display()))?;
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
        upload(be, &self.log_alpha.sub(s, &[1]), &[v["log_alpha"].as_f64().ok_or_else(bad)?]);
        let a = &v["alpha_adam"];
        let opt =
            [a[0].as_f64().ok_or_else(bad)?, a[1].as_f64().ok_or_else(bad)?, a[2].as_u64().ok_or_else(bad)? as f64];
        upload(be, &self.alpha_opt.sub(3 * s, &[3]), &opt);
        // checkpoints before the statistics moved to the device have none: an empty window
        let stats: Vec<f64> = match v["stats"].as_array() {
            Some(x) if x.len() == stat::WIDTH => x.iter().map(|e| e.as_f64().unwrap_or(f64::NAN)).collect(),
            Some(_) => return Err(bad()),
            None => vec![0.0; stat::WIDTH],
        };
        upload(be, &self.stats.sub(s * stat::WIDTH, &[stat::WIDTH]), &stats);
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
