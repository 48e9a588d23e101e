//! Run configuration: one flat table of keys (TOML file, `--set key=value`), whose defaults are
//! the paper's for the chosen algorithm and environment. Every key is documented in README.md.

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::algo::{self, ActingDevice, AgentConfig, CellName, Encoder, Layout};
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
    /// several seeds: auto (one agent per seed side by side on the CPU, one batched agent on a
    /// device), batched, per-seed; results are the same, only the speed differs
    #[serde(default)]
    pub seed_layout: Layout,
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
    /// steps between checkpoints (at that step, anywhere in an episode; always one at the end)
    pub checkpoint_every: u64,
    /// episodes of the final actor's evaluation when the run reaches `steps` (`final-eval.json`,
    /// as `eval --save` writes it); 0: none
    #[serde(default = "default_final_eval_episodes")]
    pub final_eval_episodes: usize,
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

/// The final evaluation's episodes (not the paper's: a steadier number for its final actors than
/// the last training evaluation's 10 episodes).
fn default_final_eval_episodes() -> usize {
    100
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
            seed_layout: Layout::Auto,
            warmup_steps: if rec { 10_000 } else { 1_000 },
            batch_size: if rec { 10 } else { 100 },
            buffer_capacity: if rec { 5_000 } else { 1_000_000 },
            episode_sampling: EpisodeSampling::Uniform,
            eval_every: 1_000,
            eval_episodes: 10,
            checkpoint_every: 10_000,
            final_eval_episodes: default_final_eval_episodes(),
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
    /// The file may set `algo` and `env` itself. Every error is one line naming the file (when the
    /// value came from one), the key, what it must be and what it got.
    pub fn resolve(
        algo: Option<&str>,
        env: Option<&str>,
        file: Option<&std::path::Path>,
        sets: &[String],
    ) -> Result<Config> {
        let file_table: toml::Table = match file {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("reading config {}", p.display()))?;
                text.parse::<toml::Table>().map_err(|e| toml_error(&p.display().to_string(), &text, &e))?
            }
            None => toml::Table::new(),
        };
        let file_name = file.map(|p| p.display().to_string()).unwrap_or_default();
        let pick = |key: &str, cli: Option<&str>| -> Result<String> {
            if let Some(v) = cli {
                return Ok(v.to_string());
            }
            match file_table.get(key) {
                Some(toml::Value::String(s)) => Ok(s.clone()),
                Some(v) => bail!("{file_name}: config key '{key}' must be a string, got {v}"),
                None => bail!("no {key} given: pass --{key} or set '{key}' in the config file"),
            }
        };
        let (algo, env) = (pick("algo", algo)?, pick("env", env)?);
        let base = Config::paper(&algo, &env).map_err(|e| match file {
            Some(p) => anyhow!("{}: {e:#}", p.display()),
            None => e,
        })?;
        let base_table = toml::Table::try_from(&base)?;
        let mut table = base_table.clone();
        // the optional keys are left out of the serialized defaults while off
        let mut valid: Vec<String> = table.keys().cloned().chain(OPTIONAL_KEYS.map(String::from)).collect();
        valid.push("seeds".into());
        valid.sort();
        let check = |key: &str| -> Result<()> {
            if !valid.iter().any(|k| k == key) {
                bail!("unknown config key '{key}'; valid keys: {}", valid.join(", "));
            }
            Ok(())
        };
        // the file a value came from, for the error messages
        let mut origin: std::collections::BTreeMap<String, String> = Default::default();
        for (k, v) in file_table {
            check(&k).map_err(|e| anyhow!("{file_name}: {e}"))?;
            if k != "algo" && k != "env" {
                origin.insert(k.clone(), format!("{file_name}: "));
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
            origin.remove(k); // an error then names the key the user typed, no file
            table.insert(k.to_string(), value);
        }
        // seeds as a list or a range string ("0-4", "0,3,7")
        if let Some(toml::Value::String(spec)) = table.get("seeds") {
            let v = parse_seeds(spec)?;
            table.insert(
                "seeds".into(),
                toml::Value::Array(v.into_iter().map(|s| toml::Value::Integer(s as i64)).collect()),
            );
        }
        // optional keys set to "none" turn off
        for k in OPTIONAL_KEYS {
            if table.get(k).and_then(|v| v.as_str()) == Some("none") {
                table.remove(k);
            }
        }
        // integer keys accept integral floats (`buffer_capacity = 1e6`)
        for (k, v) in table.iter_mut() {
            if let (Some(toml::Value::Integer(_)), toml::Value::Float(f)) = (base_table.get(k), &*v) {
                if f.is_finite() && f.fract() == 0.0 && f.abs() < 9.0e15 {
                    *v = toml::Value::Integer(*f as i64);
                }
            }
        }
        let from = |k: &str| origin.get(k).cloned().unwrap_or_default();
        let cfg: Config = match toml::Value::Table(table.clone()).try_into() {
            Ok(c) => c,
            Err(e) => {
                let e: toml::de::Error = e;
                // find the key at fault: the defaults with that one value replaced fail too
                for (k, v) in &table {
                    let mut one = base_table.clone();
                    one.insert(k.clone(), v.clone());
                    if toml::Value::Table(one).try_into::<Config>().is_err() {
                        bail!("{}config key '{k}' must be {}, got {}", from(k), expected(k), show(v));
                    }
                }
                bail!("invalid config: {}", e.message());
            }
        };
        if let Some((k, got)) = cfg.invalid() {
            bail!("{}config key '{k}' must be {}, got {got}", from(k), expected(k));
        }
        cfg.device.parse::<crate::backend::DeviceChoice>().map_err(|e| anyhow!("{}{e}", from("device")))?;
        Ok(cfg)
    }

    /// The config of the run in `dir` (its `config.toml`); a folder that is no run is an error
    /// saying so.
    pub fn of_run(dir: &Path) -> Result<Config> {
        if !dir.exists() {
            bail!("{}: no such run directory", dir.display());
        }
        if !dir.is_dir() {
            bail!("{}: a file, not a run directory", dir.display());
        }
        let file = dir.join("config.toml");
        if dir.join("manifest.json").is_file() {
            let run = dir.parent().and_then(Path::parent).unwrap_or(dir);
            bail!("{}: a checkpoint, not a run directory; pass the run directory {}", dir.display(), run.display());
        }
        if !file.is_file() {
            bail!("{}: not a run directory (no config.toml)", dir.display());
        }
        Config::resolve(None, None, Some(&file), &[])
    }

    pub fn validate(&self) -> Result<()> {
        if let Some(seeds) = &self.seeds {
            super::check_seeds(seeds).map_err(|e| anyhow!("config key 'seeds': {e}"))?;
        }
        if let Some((k, got)) = self.invalid() {
            bail!("config key '{k}' must be {}, got {got}", expected(k));
        }
        self.device.parse::<crate::backend::DeviceChoice>()?;
        Ok(())
    }

    /// The first key whose value is out of its range, with the value.
    fn invalid(&self) -> Option<(&'static str, String)> {
        let ints: [(&'static str, u64); 8] = [
            ("steps", self.steps),
            ("batch_size", self.batch_size as u64),
            ("buffer_capacity", self.buffer_capacity as u64),
            ("eval_every", self.eval_every),
            ("eval_episodes", self.eval_episodes as u64),
            ("rnn_layers", self.rnn_layers as u64),
            ("rnn_hidden", self.rnn_hidden as u64),
            ("policy_delay", self.policy_delay),
        ];
        if let Some((k, v)) = ints.into_iter().find(|(_, v)| *v == 0) {
            return Some((k, v.to_string()));
        }
        if self.mlp_hidden.is_empty() || self.mlp_hidden.contains(&0) {
            return Some(("mlp_hidden", format!("{:?}", self.mlp_hidden)));
        }
        let positive: fn(f64) -> bool = |v| v.is_finite() && v > 0.0;
        let non_negative: fn(f64) -> bool = |v| v.is_finite() && v >= 0.0;
        let unit: fn(f64) -> bool = |v| (0.0..=1.0).contains(&v);
        let floats: [RangeCheck; 9] = [
            ("gamma", Some(self.gamma), unit),
            ("polyak", Some(self.polyak), unit),
            ("lr", Some(self.lr), positive),
            ("encoder_lr", self.encoder_lr, positive),
            ("alpha_init", Some(self.alpha_init), positive),
            ("grad_clip", self.grad_clip, positive),
            ("exploration_noise", Some(self.exploration_noise), non_negative),
            ("target_noise", Some(self.target_noise), non_negative),
            ("target_noise_clip", Some(self.target_noise_clip), non_negative),
        ];
        floats.into_iter().find_map(|(k, v, ok)| v.filter(|&v| !ok(v)).map(|v| (k, v.to_string())))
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
    let bad =
        |p: &str| anyhow!("seeds '{spec}': '{p}' is not a seed or a range like 0-4 (seeds are non-negative integers)");
    let mut out = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u64, u64) =
                    (a.trim().parse().map_err(|_| bad(part))?, b.trim().parse().map_err(|_| bad(part))?);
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

/// A float key, its value (None: off) and its valid range.
type RangeCheck = (&'static str, Option<f64>, fn(f64) -> bool);

/// Keys that may be absent (off); `--set key=none` turns them off again.
const OPTIONAL_KEYS: [&str; 2] = ["encoder_lr", "grad_clip"];

/// What a key's value must be, for error messages.
fn expected(key: &str) -> &'static str {
    match key {
        "steps" | "batch_size" | "buffer_capacity" | "eval_every" | "eval_episodes" | "rnn_layers" | "rnn_hidden"
        | "policy_delay" => "a positive integer",
        "seed" | "warmup_steps" | "checkpoint_every" => "an integer >= 0",
        "final_eval_episodes" => "an integer >= 0 (0: no final evaluation)",
        "device" => "one of \"auto\", \"gpu\", \"cpu\", \"software\"",
        "acting_device" => "one of \"auto\", \"train\", \"cpu\"",
        "seed_layout" => "one of \"auto\", \"batched\", \"per-seed\"",
        "episode_sampling" => "one of \"uniform\", \"length\"",
        "cell" => "one of \"lstm\", \"gru\", \"vrnn\"",
        "mlp_hidden" => "a non-empty list of positive integers (e.g. [256, 256])",
        "gamma" | "polyak" => "a number in [0, 1]",
        "lr" | "alpha_init" => "a positive number",
        "encoder_lr" | "grad_clip" => "a positive number or \"none\" (off)",
        "exploration_noise" | "target_noise" | "target_noise_clip" => "a number >= 0",
        "autotune_alpha" | "prev_action" | "masked_alpha_loss" => "true or false",
        _ => "a valid value (README, Config keys)",
    }
}

/// A TOML value as it would be written in the file.
fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => format!("{s:?}"),
        o => o.to_string(),
    }
}

/// A TOML syntax error as one line: file, line, column, message.
fn toml_error(file: &str, text: &str, e: &toml::de::Error) -> anyhow::Error {
    let msg = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let col = before.rsplit('\n').next().map(|l| l.chars().count()).unwrap_or(0) + 1;
            anyhow!("{file}: line {line}, column {col}: {msg} (not valid TOML)")
        }
        None => anyhow!("{file}: {msg} (not valid TOML)"),
    }
}
