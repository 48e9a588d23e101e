//! The seven agents as one DDPG/TD3/SAC core with a history encoder in front.
//!
//! | id | update rule | encoder |
//! |---|---|---|
//! | `ddpg`, `td3`, `sac` | DDPG / TD3 / SAC | none: MLPs on single transitions |
//! | `rdpg`, `rtd3`, `rsac` | DDPG / TD3 / SAC | one summarizer per network (actor, each critic, their targets) over whole episodes |
//! | `rsac-share` | SAC | one summarizer shared by actor and critics, trained by the critic losses only |
//!
//! A transition batch is a batch of length-1 sequences, so the same update code serves both.
//! Everything of an update runs on the backend, the losses too (`backend::losses`), one named
//! op per step of the paper's equations (see `agent.rs`).

pub mod acting;
pub mod agent;
pub mod seeds;

pub use acting::{Acting, ActingDevice};
pub use agent::Agent;
pub use seeds::{Layout, Learners};

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use crate::backend::Cell;

/// The update rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rule {
    Ddpg,
    Td3,
    Sac,
}

/// What sits in front of the MLP heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Encoder {
    /// MLP agents: the heads see the observation.
    None,
    /// One summarizer per network (RDPG, RTD3, RSAC).
    PerNetwork,
    /// One summarizer shared by actor and critics, trained by the critic losses (RSAC-Share).
    Shared,
}

/// Algorithm ids users type.
pub const ALGOS: &[&str] = &["ddpg", "td3", "sac", "rdpg", "rtd3", "rsac", "rsac-share"];

/// `(rule, encoder)` of an algorithm id.
pub fn parse_algo(id: &str) -> Result<(Rule, Encoder)> {
    Ok(match id {
        "ddpg" => (Rule::Ddpg, Encoder::None),
        "td3" => (Rule::Td3, Encoder::None),
        "sac" => (Rule::Sac, Encoder::None),
        "rdpg" => (Rule::Ddpg, Encoder::PerNetwork),
        "rtd3" => (Rule::Td3, Encoder::PerNetwork),
        "rsac" => (Rule::Sac, Encoder::PerNetwork),
        "rsac-share" => (Rule::Sac, Encoder::Shared),
        o => bail!("unknown algorithm '{o}'; valid algorithms: {}", ALGOS.join(", ")),
    })
}

/// Cell type names in configs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CellName {
    Lstm,
    Gru,
    Vrnn,
}

impl From<CellName> for Cell {
    fn from(c: CellName) -> Cell {
        match c {
            CellName::Lstm => Cell::Lstm,
            CellName::Gru => Cell::Gru,
            CellName::Vrnn => Cell::Vrnn,
        }
    }
}

/// Everything the update rule needs (a part of the run config, see `train::Config`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    pub rule: Rule,
    pub encoder: Encoder,
    pub cell: CellName,
    pub rnn_layers: usize,
    pub rnn_hidden: usize,
    pub mlp_hidden: Vec<usize>,
    pub gamma: f64,
    pub polyak: f64,
    pub lr: f64,
    /// Learning rate of the summarizers (defaults to `lr`).
    pub encoder_lr: Option<f64>,
    pub exploration_noise: f64,
    pub target_noise: f64,
    pub target_noise_clip: f64,
    pub policy_delay: u64,
    pub alpha_init: f64,
    pub autotune_alpha: bool,
    /// Gradient-norm clipping per network (off in the reference).
    pub grad_clip: Option<f64>,
    /// Feed the previous action to the summarizer with the observation (the paper's o‖a; off in
    /// the reference).
    pub prev_action: bool,
    /// Mask padded steps out of the α loss (the reference averages over them, spec §6.6).
    pub masked_alpha_loss: bool,
}

impl AgentConfig {
    /// The paper's defaults for an algorithm id.
    pub fn paper(id: &str) -> Result<AgentConfig> {
        let (rule, encoder) = parse_algo(id)?;
        Ok(AgentConfig {
            rule,
            encoder,
            cell: CellName::Lstm,
            rnn_layers: 2,
            rnn_hidden: 256,
            mlp_hidden: vec![256, 256],
            gamma: 0.99,
            polyak: 0.995,
            lr: 3e-4,
            encoder_lr: None,
            exploration_noise: 0.1,
            target_noise: 0.2,
            target_noise_clip: 0.5,
            policy_delay: 2,
            alpha_init: 1.0,
            autotune_alpha: true,
            grad_clip: None,
            prev_action: false,
            masked_alpha_loss: true,
        })
    }

    pub fn recurrent(&self) -> bool {
        self.encoder != Encoder::None
    }

    /// Critic modules: one for DDPG, twin critics otherwise.
    pub fn critics(&self) -> usize {
        if self.rule == Rule::Ddpg {
            1
        } else {
            2
        }
    }
}
