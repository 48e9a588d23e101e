//! Run configuration: one flat table of keys (TOML file, `--set key=value`), whose defaults are
//! the paper's for the chosen algorithm and environment. Every key is documented in README.md.

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::algo::{self, ActingDevice, AgentConfig, CellName, Encoder};
use crate::replay::EpisodeSampling;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// ddpg td3 sac rdpg rtd3 rsac rsac-share
    pub algo: String,
    /// environment id (`rocp-gpu envs`)
    pub env: String,
    pub seed: u64,
    /// several seeds in one run (`--seeds 0-4`); each seed's own config.toml has `seed` only
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Vec<u64>>,
    /// total environment steps
    pub steps: u64,
    /// auto gpu cpu software
    pub device: String,
    /// where actions are computed: auto (the CPU when training on a GPU), train, cpu
    pub acting_device: ActingDevice,
    /// random actions before the first update
    pub warmup_steps: u64,
    /// transitions (MLP agents) or whole episodes (recurrent agents) per update
    pub batch_size: usize,
    /// transitions (MLP agents) or episodes (recurrent agents)
    pub buffer_capacity: usize,
    /// recurrent agents: uniform or length (the reference's length-weighted sampling)
    pub episode_sampling: EpisodeSampling,
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// steps between checkpoints (taken at the next episode end; always one at the end)
    pub checkpoint_every: u64,
    // agent
    pub cell: CellName,
    pub rnn_layers: usize,
    pub rnn_hidden: usize,
    pub mlp_hidden: Vec<usize>,
    pub gamma: f64,
    pub polyak: f64,
    pub lr: f64,
    pub encoder_lr: Option<f64>,
    pub exploration_noise: f64,
    pub target_noise: f64,
    pub target_noise_clip: f64,
    pub policy_delay: u64,
    pub alpha_init: f64,
    pub autotune_alpha: bool,
    pub grad_clip: Option<f64>,
    pub prev_action: bool,
    pub masked_alpha_loss: bool,
}

/// The paper's step budget of a domain (spec §0).
fn paper_steps(env: &str) -> u64 {
    if env.starts_with("pendulum") {
        100_000
    } else if env.starts_with("watermaze") || env == "push-r-bump" {
        500_000
    } else {
        200_000
    }
}

impl Config {
    /// The paper's defaults for an (algorithm, environment) pair.
    pub fn paper(algo_id: &str, env: &str) -> Result<Config> {
        let a = AgentConfig::paper(algo_id)?;
        rocp_envs::make(env, 0).map_err(|e| anyhow!("{e}"))?;
        let rec = a.recurrent();
        Ok(Config {
            algo: algo_id.to_string(),
            env: env.to_string(),
            seed: 0,
            seeds: None,
            steps: paper_steps(env),
            device: "auto".into(),
            acting_device: ActingDevice::Auto,
            warmup_steps: if rec { 10_000 } else { 1_000 },
            batch_size: if rec { 10 } else { 100 },
            buffer_capacity: if rec { 5_000 } else { 1_000_000 },
            episode_sampling: EpisodeSampling::Uniform,
            eval_every: 1_000,
            eval_episodes: 10,
            checkpoint_every: 10_000,
            cell: a.cell,
            rnn_layers: a.rnn_layers,
            rnn_hidden: a.rnn_hidden,
            mlp_hidden: a.mlp_hidden,
            gamma: a.gamma,
            polyak: a.polyak,
            lr: a.lr,
            encoder_lr: a.encoder_lr,
            exploration_noise: a.exploration_noise,
            target_noise: a.target_noise,
            target_noise_clip: a.target_noise_clip,
            policy_delay: a.policy_delay,
            alpha_init: a.alpha_init,
            autotune_alpha: a.autotune_alpha,
            grad_clip: a.grad_clip,
            prev_action: a.prev_action,
            masked_alpha_loss: a.masked_alpha_loss,
        })
    }

    /// Defaults for `algo`/`env`, then a TOML file, then `key=value` overrides, in that order.
    /// The file may set `algo` and `env` itself.
    pub fn resolve(
        algo: Option<&str>,
        env: Option<&str>,
        file: Option<&std::path::Path>,
        sets: &[String],
    ) -> Result<Config> {
        let file_table: toml::Table = match file {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("reading config {}", p.display()))?;
                text.parse::<toml::Table>().map_err(|e| anyhow!("{}: {e}", p.display()))?
            }
            None => toml::Table::new(),
        };
        let pick = |key: &str, cli: Option<&str>| -> Result<String> {
            if let Some(v) = cli {
                return Ok(v.to_string());
            }
            match file_table.get(key) {
                Some(toml::Value::String(s)) => Ok(s.clone()),
                Some(v) => bail!("config key '{key}' must be a string, got {v}"),
                None => bail!("no {key} given: pass --{key} or set '{key}' in the config file"),
            }
        };
        let (algo, env) = (pick("algo", algo)?, pick("env", env)?);
        let base = Config::paper(&algo, &env)?;
        let mut table = toml::Table::try_from(&base)?;
        let mut valid: Vec<String> = table.keys().cloned().collect();
        valid.push("seeds".into());
        let check = |key: &str| -> Result<()> {
            if !valid.iter().any(|k| k == key) {
                bail!("unknown config key '{key}'; valid keys: {}", valid.join(", "));
            }
            Ok(())
        };
        for (k, v) in file_table {
            check(&k)?;
            if k != "algo" && k != "env" {
                table.insert(k, v);
            }
        }
        for s in sets {
            let (k, v) = s.split_once('=').ok_or_else(|| anyhow!("--set expects key=value, got '{s}'"))?;
            let k = k.trim();
            check(k)?;
            if k == "algo" || k == "env" {
                bail!("'{k}' cannot be changed with --set; use --{k}");
            }
            // a TOML value, or a bare string
            let value = format!("v = {v}")
                .parse::<toml::Table>()
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(v.trim().to_string()));
            table.insert(k.to_string(), value);
        }
        // seeds as a list or a range string ("0-4", "0,3,7")
        if let Some(toml::Value::String(spec)) = table.get("seeds") {
            let v = parse_seeds(spec)?;
            table.insert("seeds".into(), toml::Value::Array(v.into_iter().map(|s| toml::Value::Integer(s as i64)).collect()));
        }
        // optional keys set to "none" turn off
        for k in ["encoder_lr", "grad_clip"] {
            if table.get(k).and_then(|v| v.as_str()) == Some("none") {
                table.remove(k);
            }
        }
        let cfg: Config = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| anyhow!("invalid config: {}", e.message()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if let Some(seeds) = &self.seeds {
            super::check_seeds(seeds).map_err(|e| anyhow!("config key 'seeds': {e}"))?;
        }
        let pos = |name: &str, v: f64| {
            if v > 0.0 {
                Ok(())
            } else {
                Err(anyhow!("config key '{name}' must be positive, got {v}"))
            }
        };
        pos("steps", self.steps as f64)?;
        pos("batch_size", self.batch_size as f64)?;
        pos("buffer_capacity", self.buffer_capacity as f64)?;
        pos("eval_every", self.eval_every as f64)?;
        pos("lr", self.lr)?;
        pos("rnn_hidden", self.rnn_hidden as f64)?;
        pos("rnn_layers", self.rnn_layers as f64)?;
        if !(0.0..=1.0).contains(&self.gamma) {
            bail!("config key 'gamma' must be in [0, 1], got {}", self.gamma);
        }
        if !(0.0..=1.0).contains(&self.polyak) {
            bail!("config key 'polyak' must be in [0, 1], got {}", self.polyak);
        }
        if self.mlp_hidden.is_empty() {
            bail!("config key 'mlp_hidden' needs at least one layer size");
        }
        self.device.parse::<crate::backend::DeviceChoice>()?;
        Ok(())
    }

    pub fn agent(&self) -> Result<AgentConfig> {
        let (rule, encoder) = algo::parse_algo(&self.algo)?;
        Ok(AgentConfig {
            rule,
            encoder,
            cell: self.cell,
            rnn_layers: self.rnn_layers,
            rnn_hidden: self.rnn_hidden,
            mlp_hidden: self.mlp_hidden.clone(),
            gamma: self.gamma,
            polyak: self.polyak,
            lr: self.lr,
            encoder_lr: self.encoder_lr,
            exploration_noise: self.exploration_noise,
            target_noise: self.target_noise,
            target_noise_clip: self.target_noise_clip,
            policy_delay: self.policy_delay,
            alpha_init: self.alpha_init,
            autotune_alpha: self.autotune_alpha,
            grad_clip: self.grad_clip,
            prev_action: self.prev_action && encoder != Encoder::None,
            masked_alpha_loss: self.masked_alpha_loss,
        })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

/// Seeds as `0-4` (inclusive range), `0,3,7`, or a mix (`0-2,7`).
pub fn parse_seeds(spec: &str) -> Result<Vec<u64>> {
    let bad = |p: &str| anyhow!("seeds '{spec}': '{p}' is not a seed or a range like 0-4 (seeds are non-negative integers)");
    let mut out = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u64, u64) = (a.trim().parse().map_err(|_| bad(part))?, b.trim().parse().map_err(|_| bad(part))?);
                if b < a {
                    bail!("seeds '{spec}': the range {part} is empty");
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().map_err(|_| bad(part))?),
        }
    }
    if out.is_empty() {
        bail!("seeds '{spec}': no seeds");
    }
    super::check_seeds(&out)?;
    Ok(out)
}
