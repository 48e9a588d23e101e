//! Several seeds trained together: one batched agent, or one agent per seed side by side.
//!
//! On a GPU one batched [`Agent`] (every seed's networks in the module dimension) makes an
//! update of N seeds cost the dispatches of one. On the CPU backend batching saves nothing (an
//! update there is arithmetic, not call overhead) and costs cache: every op sweeps all seeds'
//! activations before the next op reads them (measured 1.08-1.3x the seeds one by one on one
//! thread, BENCHMARKS.md). There each seed gets its own agent, and the seeds' updates run as
//! independent tasks on the thread pool: one thread does them one after another, more threads
//! do them side by side. Both layouts give every seed exactly what its one-seed run computes
//! (tests/agents.rs, tests/seeds.rs), so the choice changes speed only.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::agent::{Agent, SeedUpdate};
use super::AgentConfig;
use crate::backend::Backend;
use crate::replay::Batch;

/// How the seeds' networks are laid out (config key `seed_layout`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// Per seed on the CPU backend, batched on a device.
    #[default]
    Auto,
    /// One agent, every seed in the module dimension (one dispatch covers all seeds).
    Batched,
    /// One agent per seed; on the CPU their updates run side by side on the thread pool.
    PerSeed,
}

impl Layout {
    /// `Auto` made concrete for backend `be`.
    pub fn resolve<B: Backend>(self, be: &B) -> Layout {
        match self {
            Layout::Auto if be.is_cpu() => Layout::PerSeed,
            Layout::Auto => Layout::Batched,
            l => l,
        }
    }
}

/// The agents of a run's seeds; seed `s` is addressed by its index in the run (one per run:
/// the variants' size difference does not matter).
#[allow(clippy::large_enum_variant)]
pub enum Learners<B: Backend> {
    Batched(Agent<B>),
    PerSeed(Vec<Agent<B>>),
}

impl<B: Backend> Learners<B> {
    /// Seed `s` initialised from `seeds[s]`, as a one-seed agent of that seed would be.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        be: &B,
        layout: Layout,
        cfg: AgentConfig,
        obs_dim: usize,
        act_dim: usize,
        t_max: usize,
        b_max: usize,
        seeds: &[u64],
    ) -> Self {
        match layout.resolve(be) {
            Layout::Auto => unreachable!("resolved above"),
            Layout::Batched => Learners::Batched(Agent::new_seeds(be, cfg, obs_dim, act_dim, t_max, b_max, seeds)),
            Layout::PerSeed => Learners::PerSeed(
                seeds
                    .iter()
                    .map(|&s| Agent::new_seeds(be, cfg.clone(), obs_dim, act_dim, t_max, b_max, &[s]))
                    .collect(),
            ),
        }
    }

    /// How the seeds are laid out, for the start of a run's output.
    pub fn describe(&self) -> String {
        match self {
            Learners::Batched(_) => "one batched agent (every seed in the module dimension)".into(),
            Learners::PerSeed(_) => {
                format!("one agent per seed, updated side by side on {} threads", rayon::current_num_threads())
            }
        }
    }

    pub fn cfg(&self) -> &AgentConfig {
        match self {
            Learners::Batched(a) => &a.cfg,
            Learners::PerSeed(v) => &v[0].cfg,
        }
    }

    /// The agent that holds seed `s`, and the seed's index in it.
    pub fn seed(&self, s: usize) -> (&Agent<B>, usize) {
        match self {
            Learners::Batched(a) => (a, s),
            Learners::PerSeed(v) => (&v[s], 0),
        }
    }

    /// [`Learners::seed`], mutable.
    pub fn seed_mut(&mut self, s: usize) -> (&mut Agent<B>, usize) {
        match self {
            Learners::Batched(a) => (a, s),
            Learners::PerSeed(v) => (&mut v[s], 0),
        }
    }

    /// See [`Agent::update_seeds`]; per seed, the seeds with a batch update side by side.
    pub fn update_seeds(&mut self, be: &B, batches: &[Option<&Batch>], train_actor: bool) {
        match self {
            Learners::Batched(a) => a.update_seeds(be, batches, train_actor),
            Learners::PerSeed(v) => {
                assert_eq!(batches.len(), v.len(), "one batch (or None) per seed");
                let mut work: Vec<(&mut Agent<B>, &Batch)> =
                    v.iter_mut().zip(batches).filter_map(|(a, b)| b.map(|b| (a, b))).collect();
                if be.is_cpu() {
                    work.par_iter_mut().for_each(|(a, b)| a.update_seeds(be, &[Some(*b)], train_actor));
                } else {
                    // a device queue gains nothing from threads recording into it
                    work.iter_mut().for_each(|(a, b)| a.update_seeds(be, &[Some(*b)], train_actor));
                }
            }
        }
    }

    /// Per seed: see [`Agent::take_stats`].
    pub fn take_stats(&self, be: &B) -> Vec<SeedUpdate> {
        self.per_seed(|a| a.take_stats(be))
    }

    /// Per seed: see [`Agent::divergences`].
    pub fn divergences(&self, be: &B) -> Vec<Option<String>> {
        self.per_seed(|a| a.divergences(be))
    }

    /// Per seed: see [`Agent::parameter_check_seeds`].
    pub fn parameter_check_seeds(&self, be: &B) -> Vec<Option<String>> {
        self.per_seed(|a| a.parameter_check_seeds(be))
    }

    /// Test hook: see [`Agent::poison_seed`].
    pub fn poison_seed(&self, be: &B, s: usize) {
        let (a, i) = self.seed(s);
        a.poison_seed(be, i);
    }

    /// One value per seed, in seed order, from a per-agent query.
    fn per_seed<T>(&self, f: impl Fn(&Agent<B>) -> Vec<T>) -> Vec<T> {
        match self {
            Learners::Batched(a) => f(a),
            Learners::PerSeed(v) => v.iter().flat_map(f).collect(),
        }
    }
}
