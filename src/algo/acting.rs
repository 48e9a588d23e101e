//! Where the acting copy of the policy runs (config key `acting_device`): on the training
//! backend, or on the host's CPU backend while training runs on a GPU. One action is a handful
//! of single-row products; on a GPU each costs a submission and a read back, which takes longer
//! than doing the products on the CPU (`rocp-gpu bench act`, BENCHMARKS.md "Acting").

use serde::{Deserialize, Serialize};

use super::agent::{Agent, Policy};
use crate::backend::cpu::CpuBackend;
use crate::backend::Backend;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActingDevice {
    /// The CPU backend when training on a GPU, else the training backend.
    Auto,
    /// The training backend.
    Train,
    /// The CPU backend (f32).
    Cpu,
}

/// The acting networks with their recurrent state, on the backend `ActingDevice` chose (one per
/// run, so the variants' size difference does not matter).
#[allow(clippy::large_enum_variant)]
pub enum Acting<B: Backend> {
    Train(Policy<B>),
    Host(CpuBackend<f32>, Policy<CpuBackend<f32>>),
}

impl<B: Backend> Acting<B> {
    /// The current acting networks of seed `seed` of `agent` (training on `be`), placed as
    /// `device` says.
    pub fn new(be: &B, agent: &Agent<B>, seed: usize, device: ActingDevice) -> Self {
        let host = match device {
            ActingDevice::Auto => !be.is_cpu(),
            ActingDevice::Train => false,
            ActingDevice::Cpu => true,
        };
        if host {
            let cpu = CpuBackend::<f32>::new();
            let p = agent.policy_on(be, &cpu, seed);
            Acting::Host(cpu, p)
        } else {
            Acting::Train(agent.policy_of(be, seed))
        }
    }

    /// Where the actions are computed, for the run's log.
    pub fn describe(&self, be: &B) -> String {
        match self {
            Acting::Train(_) => be.describe(),
            Acting::Host(cpu, _) => cpu.describe(),
        }
    }

    pub fn act(&mut self, be: &B, agent: &mut Agent<B>, obs: &[f64], deterministic: bool) -> Vec<f64> {
        match self {
            Acting::Train(p) => agent.act(be, p, obs, deterministic),
            Acting::Host(cpu, p) => agent.act(cpu, p, obs, deterministic),
        }
    }

    /// Advance the state over `obs` as `act` did, `action` being what was taken
    /// ([`Agent::observe`]).
    pub fn observe(&mut self, be: &B, agent: &Agent<B>, obs: &[f64], action: &[f64]) {
        match self {
            Acting::Train(p) => agent.observe(be, p, obs, action),
            Acting::Host(cpu, p) => agent.observe(cpu, p, obs, action),
        }
    }

    /// Save the acting weights (checkpoints inside an episode).
    pub fn save_weights(&self, be: &B, path: &std::path::Path) -> anyhow::Result<()> {
        match self {
            Acting::Train(p) => p.save_weights(be, path),
            Acting::Host(cpu, p) => p.save_weights(cpu, path),
        }
    }

    /// Restore what [`Acting::save_weights`] wrote.
    pub fn load_weights(&self, be: &B, path: &std::path::Path) -> anyhow::Result<()> {
        match self {
            Acting::Train(p) => p.load_weights(be, path),
            Acting::Host(cpu, p) => p.load_weights(cpu, path),
        }
    }

    /// Take the agent's current weights and reset the state ([`Agent::refresh`]).
    pub fn refresh(&mut self, be: &B, agent: &Agent<B>) {
        match self {
            Acting::Train(p) => agent.refresh(be, p),
            Acting::Host(cpu, p) => agent.refresh_on(be, cpu, p),
        }
    }

    /// Episode start: zero the recurrent state and the previous action.
    pub fn reset(&mut self, be: &B, agent: &Agent<B>) {
        match self {
            Acting::Train(p) => agent.reset(be, p),
            Acting::Host(cpu, p) => agent.reset(cpu, p),
        }
    }

    /// The summarizer's state per layer ([`Policy::memory`]).
    pub fn memory(&self, be: &B) -> Vec<(Vec<f64>, Vec<f64>)> {
        match self {
            Acting::Train(p) => p.memory(be),
            Acting::Host(cpu, p) => p.memory(cpu),
        }
    }
}
