//! Finding run directories, reading their records, and grouping seeds into experiments.
//!
//! An experiment is (env, algorithm, variant): the variant is every config key that changes what
//! is trained (not the seed, budget, device or evaluation schedule) and differs from the paper's
//! default for that pair. Runs of one experiment with different seeds are drawn and tabulated
//! together.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use crate::metrics::{self, Message};
use crate::train::Config;

/// Config keys that do not change what is trained: runs differing only in these are seeds of one
/// experiment (a killed run, a shorter budget, another device or seeds batched otherwise, which
/// trains the same bit for bit, still belongs to it).
const RUN_KEYS: &[&str] = &[
    "algo",
    "env",
    "seed",
    "steps",
    "device",
    "eval_every",
    "eval_episodes",
    "checkpoint_every",
    "seed_layout",
    "final_eval_episodes",
];

/// One run directory, read.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub algo: String,
    pub env: String,
    pub seed: u64,
    /// The backend the run used (`device` in the run metadata).
    pub device: String,
    /// The resolved config as a TOML table (from the metadata, else `config.toml`).
    pub config: toml::Table,
    /// Configured total steps, if the config says.
    pub budget: Option<u64>,
    /// Whether `metrics.mcap` ended cleanly (false: killed, or still being written).
    pub complete: bool,
    pub msgs: Vec<Message>,
    /// Evaluation recordings (`*.mcap` other than `metrics.mcap`) in the run directory.
    pub recordings: Vec<PathBuf>,
    /// `final-eval.json` (`eval --save`), where the run directory has one.
    pub final_eval: Option<PathBuf>,
}

impl Run {
    /// `(step, value)` of `field` on `topic`, in logging order, where present and finite.
    pub fn series(&self, topic: &str, field: &str) -> Vec<(u64, f64)> {
        self.msgs
            .iter()
            .filter(|m| m.topic == topic)
            .filter_map(|m| Some((m.get("step")? as u64, m.get(field).filter(|v| v.is_finite())?)))
            .collect()
    }

    /// The last step any message reports (0 for an empty file).
    pub fn last_step(&self) -> u64 {
        self.msgs.iter().filter_map(|m| m.get("step")).fold(0.0, f64::max) as u64
    }

    /// The last wall-clock time any message reports.
    pub fn last_wall_s(&self) -> Option<f64> {
        self.msgs.iter().filter_map(|m| m.get("wall_s")).reduce(f64::max)
    }

    /// Why this run's data stops short, if it does: a cut-off file or an early end.
    pub fn shortfall(&self) -> Option<String> {
        let last = self.last_step();
        let of = self.budget.map(|b| format!(" of {b}")).unwrap_or_default();
        if !self.complete {
            Some(format!("seed {}: records end at step {last}{of} (file cut off: killed or still running)", self.seed))
        } else if self.budget.is_some_and(|b| last < b) {
            Some(format!("seed {}: records end at step {last}{of}", self.seed))
        } else {
            None
        }
    }
}

/// Seeds of one experiment.
#[derive(Clone, Debug)]
pub struct Group {
    pub env: String,
    pub algo: String,
    /// Config keys that set this experiment apart (`cell=gru`, ...), `key=value` joined by `, `;
    /// empty for the paper's configuration.
    pub variant: String,
    /// What figures and tables call it: the algorithm, `-cell` for a summarizer ablation (the
    /// paper's `rsac-gru`), and the other distinguishing keys in parentheses.
    pub label: String,
    /// Sorted by seed.
    pub runs: Vec<Run>,
}

impl Group {
    pub fn seeds(&self) -> Vec<u64> {
        self.runs.iter().map(|r| r.seed).collect()
    }

    /// Notes for a figure: one seed only, and every run whose records stop short.
    pub fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        if self.runs.len() == 1 {
            notes.push(format!("{}: 1 seed only (seed {})", self.label, self.runs[0].seed));
        }
        for r in &self.runs {
            if let Some(s) = r.shortfall() {
                notes.push(format!("{}: {s}", self.label));
            }
        }
        notes
    }
}

/// Expand the command line's inputs into run directories: a directory holding `metrics.mcap` is
/// a run; any other directory is searched (recursively) for runs; a `metrics.mcap` file names its
/// directory; `*`, `?` and `[` patterns are expanded (for shells that pass them on unexpanded).
pub fn find_run_dirs(inputs: &[String], warnings: &mut Vec<String>) -> Result<Vec<PathBuf>> {
    let mut dirs = BTreeSet::new();
    for input in inputs {
        let paths: Vec<PathBuf> = if input.contains(['*', '?', '[']) {
            match glob::glob(input) {
                Ok(it) => it.filter_map(|p| p.ok()).collect(),
                Err(e) => bail!("bad pattern {input}: {e}"),
            }
        } else {
            vec![PathBuf::from(input)]
        };
        if paths.is_empty() {
            warnings.push(format!("{input}: matches nothing"));
        }
        for p in paths {
            let before = dirs.len();
            if p.is_file() && p.file_name().is_some_and(|n| n == "metrics.mcap") {
                dirs.insert(p.parent().unwrap_or(Path::new(".")).to_path_buf());
            } else if p.is_dir() {
                walk(&p, &mut dirs, warnings);
            } else if !p.exists() {
                warnings.push(format!("{}: no such file or directory", p.display()));
                continue;
            }
            if dirs.len() == before {
                warnings.push(format!("{}: no run directory (one holding metrics.mcap) found there", p.display()));
            }
        }
    }
    Ok(dirs.into_iter().collect())
}

fn walk(dir: &Path, out: &mut BTreeSet<PathBuf>, warnings: &mut Vec<String>) {
    if dir.join("metrics.mcap").is_file() {
        out.insert(dir.to_path_buf());
    }
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) => {
            warnings.push(format!("{}: cannot list: {e}", dir.display()));
            return;
        }
    };
    let mut subdirs: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
    subdirs.sort();
    for d in subdirs {
        // checkpoints hold no runs and are large: skip them
        if d.file_name().is_some_and(|n| n == "checkpoints") {
            continue;
        }
        walk(&d, out, warnings);
    }
}

/// Read one run directory. An unreadable or foreign metrics file is an error here, which the
/// caller turns into a warning naming the file.
pub fn load_run(dir: &Path) -> Result<Run> {
    let path = dir.join("metrics.mcap");
    let (msgs, complete) = metrics::read(&path)?;
    let meta = metrics::metadata(&path).ok();
    if meta.is_none() && msgs.is_empty() {
        bail!("{}: not a readable metrics file (no MCAP records in it)", path.display());
    }
    let from_meta = |k: &str| meta.as_ref().and_then(|m| m.get(k)).cloned();
    let config: toml::Table = match from_meta("config").and_then(|t| t.parse::<toml::Table>().ok()) {
        Some(t) => t,
        None => match std::fs::read_to_string(dir.join("config.toml")).ok().and_then(|t| t.parse().ok()) {
            Some(t) => t,
            None => bail!("{}: no run metadata and no readable config.toml beside it", path.display()),
        },
    };
    let key =
        |k: &str| from_meta(k).or_else(|| config.get(k).map(|v| v.as_str().map(String::from).unwrap_or(v.to_string())));
    let (Some(algo), Some(env)) = (key("algo"), key("env")) else {
        bail!("{}: the run's algorithm or environment is not recorded", path.display());
    };
    let seed = key("seed").and_then(|s| s.parse().ok()).unwrap_or(0);
    let budget = config.get("steps").and_then(|v| v.as_integer()).map(|v| v as u64);
    let mut recordings: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|it| {
            it.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().is_some_and(|e| e == "mcap") && p.file_name().is_some_and(|n| n != "metrics.mcap")
                })
                .collect()
        })
        .unwrap_or_default();
    recordings.sort();
    let final_eval = Some(dir.join(crate::train::eval::SAVED_EVAL_FILE)).filter(|p| p.is_file());
    Ok(Run {
        dir: dir.to_path_buf(),
        algo,
        env,
        seed,
        device: from_meta("device").unwrap_or_else(|| "unknown device".into()),
        config,
        budget,
        complete,
        msgs,
        recordings,
        final_eval,
    })
}

/// The keys (and values) of a run's config that differ from the paper's defaults for its pair,
/// leaving out [`RUN_KEYS`].
fn experiment_keys(run: &Run) -> BTreeMap<String, String> {
    let paper = Config::paper(&run.algo, &run.env).ok().and_then(|c| toml::Table::try_from(&c).ok());
    let mut out = BTreeMap::new();
    for (k, v) in &run.config {
        if RUN_KEYS.contains(&k.as_str()) {
            continue;
        }
        if paper.as_ref().and_then(|p| p.get(k)) != Some(v) {
            out.insert(k.clone(), v.as_str().map(String::from).unwrap_or_else(|| v.to_string()));
        }
    }
    // a key the run left unset (an optional one turned off) while the default sets it
    if let Some(p) = &paper {
        for k in p.keys().filter(|k| !RUN_KEYS.contains(&k.as_str()) && !run.config.contains_key(*k)) {
            out.insert(k.clone(), "none".into());
        }
    }
    out
}

/// Group runs into experiments, sorted by env, then algorithm, then variant. Two runs of the
/// same experiment and seed (a copy, or a resumed run's old directory) are both kept; the
/// caller is warned.
pub fn group(runs: Vec<Run>, warnings: &mut Vec<String>) -> Vec<Group> {
    // (env, algo, signature) -> the runs, each with its experiment keys
    type Keys = BTreeMap<String, String>;
    let mut by_key: BTreeMap<(String, String, String), Vec<(Run, Keys)>> = BTreeMap::new();
    for r in runs {
        let keys = experiment_keys(&r);
        let sig = keys.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(", ");
        by_key.entry((r.env.clone(), r.algo.clone(), sig)).or_default().push((r, keys));
    }
    // keys whose values differ between experiments of one algorithm on one env name them apart
    // (across envs, settings differ for the env's sake: rsac stays "rsac" on every panel)
    let mut per_pair: BTreeMap<(&str, &str), Vec<&BTreeMap<String, String>>> = BTreeMap::new();
    for ((env, algo, _), runs) in &by_key {
        per_pair.entry((env.as_str(), algo.as_str())).or_default().push(&runs[0].1);
    }
    let distinguishing: BTreeMap<(String, String), BTreeSet<String>> = per_pair
        .iter()
        .map(|((env, algo), sigs)| {
            let all: BTreeSet<&String> = sigs.iter().flat_map(|s| s.keys()).collect();
            let differ = all
                .into_iter()
                .filter(|k| sigs.iter().map(|s| s.get(*k)).collect::<BTreeSet<_>>().len() > 1)
                .cloned()
                .collect();
            ((env.to_string(), algo.to_string()), differ)
        })
        .collect();
    let mut groups = Vec::new();
    for ((env, algo, variant), mut runs) in by_key {
        runs.sort_by_key(|(r, _)| r.seed);
        for w in runs.windows(2) {
            if w[0].0.seed == w[1].0.seed {
                warnings.push(format!(
                    "{} and {}: the same experiment and seed ({env}, {algo}, seed {}); both are counted",
                    w[0].0.dir.display(),
                    w[1].0.dir.display(),
                    w[0].0.seed
                ));
            }
        }
        let keys = &runs[0].1;
        let mut label = algo.clone();
        if let Some(cell) = keys.get("cell") {
            label = format!("{label}-{cell}");
        }
        let extra: Vec<String> = keys
            .iter()
            .filter(|(k, _)| *k != "cell" && distinguishing[&(env.clone(), algo.clone())].contains(*k))
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        if !extra.is_empty() {
            label = format!("{label} ({})", extra.join(", "));
        }
        groups.push(Group { env, algo, variant, label, runs: runs.into_iter().map(|(r, _)| r).collect() });
    }
    groups
}

/// The full-state environment whose SAC result is the reference line for `env`'s panel
/// (the paper's "SAC-state"), if `env` is a partially observed variant.
pub fn full_state_of(env: &str) -> Option<&'static str> {
    match env {
        "pendulum-p" | "pendulum-v" => Some("pendulum"),
        "cartpole-balance-p" | "cartpole-balance-v" => Some("cartpole-balance"),
        "cartpole-swingup-p" | "cartpole-swingup-v" => Some("cartpole-swingup"),
        "reacher-pomdp" => Some("reacher"),
        "watermaze" => Some("watermaze-mdp"),
        _ => None,
    }
}
