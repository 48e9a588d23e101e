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

pub(super) fn over_seeds(v: &[f64]) -> Option<OverSeeds> {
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
            let v: Vec<f64> = per_seed.iter().filter_map(|s| measures_if_reached(s, b)).map(|m| m[0]).collect();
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

/// Evaluations averaged for a seed's "last 10" score (single evaluations of 5 episodes swing).
pub const LAST_EVALS: usize = 10;

/// Episodes of uniformly random actions behind a score's zero.
pub const RANDOM_EPISODES: u64 = 20;

/// A seed's final evaluation, its best and the mean of its last [`LAST_EVALS`], over its
/// evaluations up to step `upto`; `None` without one.
fn measures(ev: &[(u64, f64)], upto: u64) -> Option<[f64; 3]> {
    let ev: Vec<f64> = ev.iter().filter(|(t, _)| *t <= upto).map(|(_, v)| *v).collect();
    let tail = &ev[ev.len().saturating_sub(LAST_EVALS)..];
    Some([
        *ev.last()?,
        ev.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        tail.iter().sum::<f64>() / tail.len() as f64,
    ])
}

/// [`measures`] up to `step` of a seed that trained as far (an evaluation at or after it): a
/// seed that stopped earlier has no value at that step.
fn measures_if_reached(ev: &[(u64, f64)], step: u64) -> Option<[f64; 3]> {
    ev.iter().any(|(t, _)| *t >= step).then(|| measures(ev, step)).flatten()
}

/// One seed's returns beside the full-state SAC reference's at the same step.
#[derive(Clone, Debug)]
pub struct SeedScore {
    pub seed: u64,
    /// The seed's last evaluation step.
    pub step: u64,
    /// Final, best and last-[`LAST_EVALS`] mean evaluation return.
    pub returns: [f64; 3],
    /// The same three of the reference, each over its evaluations up to `step` and averaged over
    /// its seeds that trained as far; `None` when none did.
    pub reference: Option<[f64; 3]>,
}

/// One experiment scored against full-state SAC: `100 (R − random) / (SAC − random)`, each of
/// final, best and last-10 return against the same measure of SAC up to the same step, so that
/// uniformly random actions score 0 and the reference 100 (the paper reads its table 1 as
/// "similar performance at convergence as SAC-state").
#[derive(Clone, Debug)]
pub struct ScoreRow {
    pub env: String,
    pub label: String,
    pub algo: String,
    pub variant: String,
    pub reference_env: String,
    pub reference_label: String,
    /// Mean return of uniformly random actions on `reference_env`.
    pub random: f64,
    pub seeds: Vec<SeedScore>,
}

/// What the scores' tables (Markdown and HTML) say above their rows.
pub fn scores_intro() -> String {
    format!(
        "Each seed's final evaluation, best evaluation and the mean of its last {LAST_EVALS} evaluations, \
         scored 100 (R − random) / (SAC − random): uniformly random actions (mean of {RANDOM_EPISODES} \
         episodes) score 0, and the same measure of the full-state SAC experiment, over its evaluations up \
         to the seed's last step and averaged over its seeds, scores 100. Seeds in order, / between them; \
         the last column counts seeds at 90 or more."
    )
}

pub const SCORE_COLUMNS: [&str; 9] =
    ["env", "algorithm", "reference", "random", "steps", "final", "best", "last 10", "≥ 90: final, last 10"];

impl ScoreRow {
    /// Each seed's (final, best, last-10) scores; `None` where the reference is too short (or
    /// not above random).
    pub fn scores(&self) -> Vec<Option<[f64; 3]>> {
        let score = |v: f64, r: f64| 100.0 * (v - self.random) / (r - self.random);
        // a reference no better than random actions gives no scale
        let scaled = |r: &[f64; 3]| r.iter().all(|&x| x - self.random > 1e-9);
        self.seeds
            .iter()
            .map(|s| s.reference.filter(scaled).map(|r| [0, 1, 2].map(|i| score(s.returns[i], r[i]))))
            .collect()
    }

    /// The row of the scores' tables, one string per [`SCORE_COLUMNS`] entry.
    pub fn cells(&self) -> [String; 9] {
        let scores = self.scores();
        let col = |i: usize| -> String {
            let v: Vec<String> =
                scores.iter().map(|sc| sc.map(|v| format!("{:.0}", v[i])).unwrap_or("–".into())).collect();
            v.join(" / ")
        };
        let count = |i: usize| scores.iter().filter(|sc| sc.is_some_and(|v| v[i] >= 90.0)).count();
        let mut steps: Vec<String> = self.seeds.iter().map(|sd| sd.step.to_string()).collect();
        steps.dedup();
        [
            self.env.clone(),
            self.label.clone(),
            format!("{} on {}", self.reference_label, self.reference_env),
            fmt_num(self.random),
            steps.join(" / "),
            col(0),
            col(1),
            col(2),
            format!("{} of {n}, {} of {n}", count(0), count(2), n = scores.len()),
        ]
    }
}

/// The full-state SAC experiment `g` is compared with: SAC on the env itself for a full-state
/// env, on its full-state version for a partially observed one (none for push-r-bump), the
/// paper's configuration first; `None` for that experiment itself or when the report has none.
pub fn sac_reference<'a>(groups: &'a [Group], g: &Group) -> Option<&'a Group> {
    let full = super::runs::full_state_of(&g.env).unwrap_or(&g.env);
    if g.env == full && g.algo == "sac" {
        return None;
    }
    groups.iter().filter(|r| r.env == full && r.algo == "sac").min_by_key(|r| !r.variant.is_empty())
}

/// `g` against `reference`, whose env's random return is `random`.
pub fn score_row(g: &Group, reference: &Group, random: f64) -> ScoreRow {
    let ref_evals: Vec<Vec<(u64, f64)>> =
        reference.runs.iter().map(|r| r.series("/eval", "eval_return_mean")).collect();
    let seeds = g
        .runs
        .iter()
        .filter_map(|r| {
            let ev = r.series("/eval", "eval_return_mean");
            let step = ev.iter().map(|(t, _)| *t).max()?;
            let at: Vec<[f64; 3]> = ref_evals.iter().filter_map(|s| measures_if_reached(s, step)).collect();
            let n = at.len() as f64;
            Some(SeedScore {
                seed: r.seed,
                step,
                returns: measures(&ev, step)?,
                reference: (!at.is_empty()).then(|| [0, 1, 2].map(|i| at.iter().map(|m| m[i]).sum::<f64>() / n)),
            })
        })
        .collect();
    ScoreRow {
        env: g.env.clone(),
        label: g.label.clone(),
        algo: g.algo.clone(),
        variant: g.variant.clone(),
        reference_env: reference.env.clone(),
        reference_label: reference.label.clone(),
        random,
        seeds,
    }
}

// ---------------------------------------------------------------------------------------------
// Formatting. CSV numbers are Rust's shortest round-trip form (the values in the MCAP files,
// exactly); Markdown rounds for reading.

pub(super) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub(super) fn csv_num(v: Option<f64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

pub(super) fn md(s: &str) -> String {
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

pub fn scores_csv(rows: &[ScoreRow]) -> String {
    let mut s = String::from(
        "env,algo,variant,label,seed,step,reference_env,reference_label,random,final,best,last10,\
         reference_final,reference_best,reference_last10,final_score,best_score,last10_score\n",
    );
    let join = |v: Option<[f64; 3]>| v.map(|v| v.map(|x| x.to_string()).join(",")).unwrap_or_else(|| ",,".into());
    for r in rows {
        for (sd, sc) in r.seeds.iter().zip(r.scores()) {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{}",
                csv_field(&r.env),
                csv_field(&r.algo),
                csv_field(&r.variant),
                csv_field(&r.label),
                sd.seed,
                sd.step,
                csv_field(&r.reference_env),
                csv_field(&r.reference_label),
                r.random,
                join(Some(sd.returns)),
                join(sd.reference),
                join(sc)
            );
        }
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
pub fn tables_md(rows: &[ReturnRow], scores: &[ScoreRow], cost: &[CostRow], recordings: &[RecordingRow]) -> String {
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
    if !scores.is_empty() {
        s += &scores_md(scores);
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

/// The scores' table, one row per experiment and the seeds side by side.
fn scores_md(rows: &[ScoreRow]) -> String {
    md_table("Against full-state SAC", &scores_intro(), &SCORE_COLUMNS, rows.iter().map(|r| r.cells().to_vec()))
}

/// A Markdown section: a `#` title, a paragraph, and a table of `rows` under `columns`.
pub(super) fn md_table(title: &str, intro: &str, columns: &[&str], rows: impl Iterator<Item = Vec<String>>) -> String {
    let mut s = format!("\n# {title}\n\n{intro}\n\n| {} |\n|", columns.join(" | "));
    s += &"---|".repeat(columns.len());
    s += "\n";
    for r in rows {
        let cells: Vec<String> = r.iter().map(|c| md(c)).collect();
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Message;

    /// A run whose evaluations are `evals` (step, return).
    fn run(env: &str, algo: &str, seed: u64, evals: &[(u64, f64)]) -> Run {
        let msgs = evals
            .iter()
            .map(|&(step, v)| {
                let fields = serde_json::json!({ "step": step, "eval_return_mean": v });
                Message { topic: "/eval".into(), fields: fields.as_object().unwrap().clone() }
            })
            .collect();
        Run {
            dir: Default::default(),
            algo: algo.into(),
            env: env.into(),
            seed,
            device: "cpu".into(),
            config: Default::default(),
            budget: None,
            complete: true,
            msgs,
            recordings: vec![],
            final_eval: None,
        }
    }

    fn group(env: &str, algo: &str, variant: &str, runs: Vec<Run>) -> Group {
        Group { env: env.into(), algo: algo.into(), variant: variant.into(), label: algo.into(), runs }
    }

    #[test]
    fn scores_use_the_same_measure_of_sac_up_to_the_same_step() {
        // SAC on pendulum: seed 0 to step 3000, seed 1 to step 2000 only
        let sac0 = [(1000, -400.0), (2000, -200.0), (3000, -300.0)];
        let sac1 = [(1000, -600.0), (2000, -100.0)];
        let groups = vec![
            group("pendulum", "sac", "lr=0.001", vec![run("pendulum", "sac", 0, &[(1000, 0.0)])]),
            group("pendulum", "sac", "", vec![run("pendulum", "sac", 0, &sac0), run("pendulum", "sac", 1, &sac1)]),
            group(
                "pendulum-p",
                "rsac",
                "",
                vec![
                    run("pendulum-p", "rsac", 0, &[(1000, -700.0), (2000, -500.0)]),
                    run("pendulum-p", "rsac", 2, &[(1000, -900.0), (2000, -800.0), (3000, -650.0), (4000, -600.0)]),
                ],
            ),
            group("push-r-bump", "rsac", "", vec![run("push-r-bump", "rsac", 0, &[(1000, 0.5)])]),
        ];
        // the paper's configuration is the reference; none for SAC itself or push-r-bump
        let reference = sac_reference(&groups, &groups[2]).unwrap();
        assert_eq!(reference.variant, "");
        assert!(sac_reference(&groups, &groups[1]).is_none() && sac_reference(&groups, &groups[3]).is_none());

        let random = -1000.0;
        let row = score_row(&groups[2], reference, random);
        assert_eq!(row.reference_env, "pendulum");
        // seed 0 stops at 2000: both SAC seeds count, each up to 2000:
        // final (-200 + -100) / 2, best the same, last 10 (-300 + -350) / 2
        let s0 = &row.seeds[0];
        assert_eq!((s0.seed, s0.step, s0.returns), (0, 2000, [-500.0, -500.0, -600.0]));
        assert_eq!(s0.reference, Some([-150.0, -150.0, -325.0]));
        // seed 2 reaches 4000, which no SAC seed reached
        assert_eq!((row.seeds[1].step, row.seeds[1].reference), (4000, None));
        let sc = row.scores();
        let want = [100.0 * 500.0 / 850.0, 100.0 * 500.0 / 850.0, 100.0 * 400.0 / 675.0];
        assert!(sc[0].unwrap().iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{sc:?}");
        assert_eq!(sc[1], None);
        // a reference no better than random actions gives no scale
        assert_eq!(score_row(&groups[2], reference, -100.0).scores()[0], None);
        // at step 3000 only SAC seed 0 trained as far
        let row = score_row(&group("pendulum", "rtd3", "", vec![run("pendulum", "rtd3", 0, &sac0)]), reference, random);
        assert_eq!(row.seeds[0].reference, Some([-300.0, -200.0, -300.0]));
        assert_eq!(row.scores()[0], Some([100.0; 3]));
        let md = scores_md(&[row]);
        assert!(
            md.contains("| pendulum | rtd3 | sac on pendulum | -1000.0 | 3000 | 100 | 100 | 100 | 1 of 1, 1 of 1 |"),
            "{md}"
        );
    }
}
