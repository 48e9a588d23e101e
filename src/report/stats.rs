//! Statistics over seeds: curves (mean, min–max, ± one standard deviation at each logged step),
//! the return tables (final, best, at step budgets) and the cost figures, as Markdown and CSV.

use std::collections::BTreeMap;
use std::fmt::Write;

use super::runs::{Group, Run};

/// One step of a curve over seeds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub step: u64,
    /// Seeds with a value at this step (a seed whose records stop earlier drops out).
    pub n: usize,
    pub mean: f64,
    pub min: f64,
    pub max: f64,
    /// Population standard deviation over the seeds (numpy's default `ddof=0`): 0 for one seed.
    pub std: f64,
}

/// Mean, min, max and std of `v` (non-empty).
pub fn summarize(v: &[f64]) -> (f64, f64, f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let min = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    (mean, min, max, var.sqrt())
}

/// Combine per-seed series of `field` on `topic` step by step (the union of their steps).
pub fn curve(runs: &[Run], topic: &str, field: &str) -> Vec<Point> {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for r in runs {
        for (s, v) in r.series(topic, field) {
            at.entry(s).or_default().push(v);
        }
    }
    at.into_iter()
        .map(|(step, v)| {
            let (mean, min, max, std) = summarize(&v);
            Point { step, n: v.len(), mean, min, max, std }
        })
        .collect()
}

/// Mean, min and max over seeds of one number per seed; `None` when no seed has it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OverSeeds {
    pub n: usize,
    pub mean: f64,
    pub min: f64,
    pub max: f64,
}

fn over_seeds(v: &[f64]) -> Option<OverSeeds> {
    (!v.is_empty()).then(|| {
        let (mean, min, max, _) = summarize(v);
        OverSeeds { n: v.len(), mean, min, max }
    })
}

/// The return table's numbers for one experiment.
#[derive(Clone, Debug)]
pub struct ReturnRow {
    pub env: String,
    pub label: String,
    pub algo: String,
    pub variant: String,
    pub seeds: Vec<u64>,
    /// The fewest steps any seed reached.
    pub min_step: u64,
    /// Each seed's last evaluation (`eval_return_mean`), over seeds.
    pub final_: Option<OverSeeds>,
    /// Each seed's best evaluation, over seeds.
    pub best: Option<OverSeeds>,
    /// Each budget with each seed's last evaluation at or before it (seeds that trained that far).
    pub at_budget: Vec<(u64, Option<OverSeeds>)>,
    pub partial: bool,
}

pub fn return_row(g: &Group, budgets: &[u64]) -> ReturnRow {
    let per_seed: Vec<Vec<(u64, f64)>> = g.runs.iter().map(|r| r.series("/eval", "eval_return_mean")).collect();
    let finals: Vec<f64> =
        per_seed.iter().filter_map(|s| s.iter().max_by_key(|(step, _)| *step).map(|(_, v)| *v)).collect();
    let bests: Vec<f64> = per_seed.iter().filter_map(|s| s.iter().map(|(_, v)| *v).reduce(f64::max)).collect();
    let at_budget = budgets
        .iter()
        .map(|&b| {
            let v: Vec<f64> = per_seed
                .iter()
                .filter(|s| s.iter().any(|(step, _)| *step >= b))
                .filter_map(|s| s.iter().filter(|(step, _)| *step <= b).max_by_key(|(step, _)| *step).map(|(_, v)| *v))
                .collect();
            (b, over_seeds(&v))
        })
        .collect();
    ReturnRow {
        env: g.env.clone(),
        label: g.label.clone(),
        algo: g.algo.clone(),
        variant: g.variant.clone(),
        seeds: g.seeds(),
        min_step: g.runs.iter().map(|r| r.last_step()).min().unwrap_or(0),
        final_: over_seeds(&finals),
        best: over_seeds(&bests),
        at_budget,
        partial: g.runs.iter().any(|r| r.shortfall().is_some()),
    }
}

/// The default step budgets of an env: quarters of the largest budget its runs completed (a
/// killed run's far-off budget would leave the table empty), or of the furthest step reached
/// when no run is complete.
pub fn default_budgets(groups: &[&Group]) -> Vec<u64> {
    let runs = || groups.iter().flat_map(|g| &g.runs);
    let done = runs().filter(|r| r.shortfall().is_none()).map(|r| r.last_step()).max();
    let top = done.unwrap_or_else(|| runs().map(|r| r.last_step()).max().unwrap_or(0));
    if top == 0 {
        return vec![];
    }
    let mut b: Vec<u64> = (1..=4).map(|k| top * k / 4).filter(|&b| b > 0).collect();
    b.dedup();
    b
}

/// Cost of one experiment: what the `/perf` channel and the run's clock say.
#[derive(Clone, Debug)]
pub struct CostRow {
    pub env: String,
    pub label: String,
    /// Each seed's mean `ms_per_update` over its windows with updates, over seeds.
    pub ms_per_update: Option<OverSeeds>,
    /// Each seed's wall-clock seconds per 1000 environment steps over the whole run (warm-up,
    /// updates and evaluations included), over seeds.
    pub s_per_1000_steps: Option<OverSeeds>,
    /// The distinct devices of the seeds.
    pub devices: Vec<String>,
}

pub fn cost_row(g: &Group) -> CostRow {
    let ms: Vec<f64> = g
        .runs
        .iter()
        .filter_map(|r| {
            let v: Vec<f64> = r.series("/perf", "ms_per_update").into_iter().map(|(_, v)| v).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        })
        .collect();
    let wall: Vec<f64> = g
        .runs
        .iter()
        .filter_map(|r| {
            let step = r.last_step();
            r.last_wall_s().filter(|_| step > 0).map(|w| 1000.0 * w / step as f64)
        })
        .collect();
    let mut devices: Vec<String> = g.runs.iter().map(|r| r.device.clone()).collect();
    devices.sort();
    devices.dedup();
    CostRow {
        env: g.env.clone(),
        label: g.label.clone(),
        ms_per_update: over_seeds(&ms),
        s_per_1000_steps: over_seeds(&wall),
        devices,
    }
}

// ---------------------------------------------------------------------------------------------
// Formatting. CSV numbers are Rust's shortest round-trip form (the values in the MCAP files,
// exactly); Markdown rounds for reading.

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn csv_num(v: Option<f64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

fn md(s: &str) -> String {
    s.replace('|', "\\|")
}

/// `mean [min, max]` with precision fitted to the magnitude.
pub fn fmt_over(o: &Option<OverSeeds>) -> String {
    match o {
        None => "–".into(),
        Some(o) => format!("{} [{}, {}]", fmt_num(o.mean), fmt_num(o.min), fmt_num(o.max)),
    }
}

pub fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if a >= 100.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

pub fn returns_csv(rows: &[ReturnRow]) -> String {
    let mut s = String::from(
        "env,algo,variant,label,seeds,steps_reached,partial,final_mean,final_min,final_max,best_mean,best_min,best_max\n",
    );
    for r in rows {
        let seeds: Vec<String> = r.seeds.iter().map(|s| s.to_string()).collect();
        let f = |o: &Option<OverSeeds>| [o.map(|o| o.mean), o.map(|o| o.min), o.map(|o| o.max)].map(csv_num).join(",");
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            csv_field(&r.env),
            csv_field(&r.algo),
            csv_field(&r.variant),
            csv_field(&r.label),
            seeds.join(" "),
            r.min_step,
            r.partial,
            f(&r.final_),
            f(&r.best)
        );
    }
    s
}

pub fn budgets_csv(rows: &[ReturnRow]) -> String {
    let mut s = String::from("env,algo,variant,label,budget,seeds_reached,mean,min,max\n");
    for r in rows {
        for (b, o) in &r.at_budget {
            let _ = writeln!(
                s,
                "{},{},{},{},{b},{},{},{},{}",
                csv_field(&r.env),
                csv_field(&r.algo),
                csv_field(&r.variant),
                csv_field(&r.label),
                o.map(|o| o.n).unwrap_or(0),
                csv_num(o.map(|o| o.mean)),
                csv_num(o.map(|o| o.min)),
                csv_num(o.map(|o| o.max))
            );
        }
    }
    s
}

pub fn cost_csv(rows: &[CostRow]) -> String {
    let mut s = String::from(
        "env,label,ms_per_update_mean,ms_per_update_min,ms_per_update_max,s_per_1000_steps_mean,s_per_1000_steps_min,s_per_1000_steps_max,devices\n",
    );
    for r in rows {
        let f = |o: &Option<OverSeeds>| [o.map(|o| o.mean), o.map(|o| o.min), o.map(|o| o.max)].map(csv_num).join(",");
        let _ = writeln!(
            s,
            "{},{},{},{},{}",
            csv_field(&r.env),
            csv_field(&r.label),
            f(&r.ms_per_update),
            f(&r.s_per_1000_steps),
            csv_field(&r.devices.join("; "))
        );
    }
    s
}

/// One evaluation recording (`eval --record`) summed up: its episodes' mean return and, where the
/// env has a success signal, the success rate (per case for push-r-bump).
#[derive(Clone, Debug)]
pub struct RecordingRow {
    pub env: String,
    pub label: String,
    pub seed: u64,
    pub file: String,
    pub checkpoint_step: Option<u64>,
    pub episodes: usize,
    pub mean_return: f64,
    /// Successful episodes (envs with a success signal).
    pub successes: Option<usize>,
    /// (case, successes, episodes) per case (push-r-bump).
    pub by_case: Vec<(i64, usize, usize)>,
}

impl RecordingRow {
    pub fn new(label: &str, seed: u64, rec: &super::recording::Recording) -> RecordingRow {
        let eps = &rec.episodes;
        let has_success = super::recording::has_success(&rec.env);
        let by_case = crate::train::eval::success_by_case(
            eps.iter().map(|e| (e.case(&rec.state_names), has_success.then(|| e.success()))),
        );
        RecordingRow {
            env: rec.env.clone(),
            label: label.to_string(),
            seed,
            file: rec.path.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
            checkpoint_step: rec.checkpoint_step,
            episodes: eps.len(),
            mean_return: eps.iter().map(|e| e.episode_return()).sum::<f64>() / eps.len().max(1) as f64,
            successes: has_success.then(|| eps.iter().filter(|e| e.success()).count()),
            by_case,
        }
    }
}

/// The Markdown tables: final and best returns, returns at budgets (one table per env, as the
/// budgets differ between envs), cost, and the evaluation recordings.
pub fn tables_md(rows: &[ReturnRow], cost: &[CostRow], recordings: &[RecordingRow]) -> String {
    let mut s = String::from("# Evaluation returns\n\n");
    s += "Mean [min, max] over seeds of each seed's evaluation return (`eval_return_mean`): its last \
          evaluation (final) and its best one. * marks an experiment with a seed whose records stop \
          short of its budget (killed, still running or ended early).\n\n";
    s += "| env | algorithm | seeds | steps | final | best |\n|---|---|---|---|---|---|\n";
    for r in rows {
        let seeds: Vec<String> = r.seeds.iter().map(|s| s.to_string()).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {}{} | {} | {} |",
            md(&r.env),
            md(&r.label),
            seeds.join(", "),
            r.min_step,
            if r.partial { "*" } else { "" },
            fmt_over(&r.final_),
            fmt_over(&r.best)
        );
    }
    let mut envs: Vec<&str> = rows.iter().map(|r| r.env.as_str()).collect();
    envs.dedup();
    s += "\n# Returns at step budgets\n\nEach seed's last evaluation at or before the budget, over the \
          seeds that trained that far (their number in parentheses when not all).\n";
    for env in envs {
        let rs: Vec<&ReturnRow> = rows.iter().filter(|r| r.env == env).collect();
        let budgets: Vec<u64> = rs[0].at_budget.iter().map(|(b, _)| *b).collect();
        if budgets.is_empty() {
            continue;
        }
        let _ = write!(s, "\n## {}\n\n| algorithm |", md(env));
        for b in &budgets {
            let _ = write!(s, " {b} steps |");
        }
        s += "\n|---|";
        s += &"---|".repeat(budgets.len());
        s += "\n";
        for r in rs {
            let _ = write!(s, "| {} |", md(&r.label));
            for (_, o) in &r.at_budget {
                let n = match o {
                    Some(o) if o.n < r.seeds.len() => format!(" ({})", o.n),
                    _ => String::new(),
                };
                let _ = write!(s, " {}{n} |", fmt_over(o));
            }
            s += "\n";
        }
    }
    s += "\n# Cost\n\nMean [min, max] over seeds: milliseconds per gradient update (the `/perf` channel's \
          windows), and wall-clock seconds per 1000 environment steps over the whole run (warm-up, \
          updates and evaluations included).\n\n";
    s += "| env | algorithm | ms per update | s per 1000 steps | device |\n|---|---|---|---|---|\n";
    for c in cost {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} |",
            md(&c.env),
            md(&c.label),
            fmt_over(&c.ms_per_update),
            fmt_over(&c.s_per_1000_steps),
            md(&c.devices.join("; "))
        );
    }
    if !recordings.is_empty() {
        s += "\n# Evaluation recordings\n\nThe recordings (`rocp-gpu eval --record`) in the run directories: \
              the checkpoint they ran, their episodes' mean return and, for push-r-bump, the success \
              rate overall and per case (successes / episodes).\n\n";
        s += "| env | algorithm | seed | file | checkpoint step | episodes | mean return | success | per case |\n\
              |---|---|---|---|---|---|---|---|---|\n";
        for r in recordings {
            let ok = r.successes.map(|k| format!("{:.2}", k as f64 / r.episodes.max(1) as f64));
            let by_case: Vec<String> = r.by_case.iter().map(|(c, k, n)| format!("{c}: {k}/{n}")).collect();
            let ok = ok.unwrap_or_else(|| "-".into());
            let by_case = if by_case.is_empty() { "-".into() } else { by_case.join(", ") };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {:.3} | {ok} | {by_case} |",
                md(&r.env),
                md(&r.label),
                r.seed,
                md(&r.file),
                r.checkpoint_step.map(|k| k.to_string()).unwrap_or_else(|| "-".into()),
                r.episodes,
                r.mean_return
            );
        }
    }
    s
}
