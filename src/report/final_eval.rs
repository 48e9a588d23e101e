//! The final actors over many episodes: what `rocp-gpu eval --save` kept in each run's
//! `final-eval.json`, per experiment (Markdown and HTML tables) and per seed (`final_eval.csv`).
//!
//! A training evaluation has 5 or 10 episodes, and on noisy domains (watermaze, push-r-bump) a
//! seed's last one can sit far from what its actor does on average; this table is the number to
//! quote for the final actor, beside the last training evaluation it replaces.

use super::runs::{Group, Run};
use super::stats::{csv_field, csv_num, fmt_num, fmt_over, md_table, over_seeds, summarize};
use crate::train::eval::{success_by_case, SavedEval};

/// One seed's saved evaluation, with what its training records say.
#[derive(Clone, Debug)]
pub struct SeedEval {
    pub seed: u64,
    /// The run's configured steps.
    pub budget: Option<u64>,
    /// The run's last training evaluation: (step, mean return).
    pub last_training_eval: Option<(u64, f64)>,
    pub eval: SavedEval,
}

/// One experiment's seeds that have a saved evaluation.
#[derive(Clone, Debug)]
pub struct FinalEvalRow {
    pub env: String,
    pub algo: String,
    pub label: String,
    pub variant: String,
    pub seeds: Vec<SeedEval>,
}

pub const TITLE: &str = "The final actor over many episodes";

pub const COLUMNS: [&str; 9] = [
    "env",
    "algorithm",
    "seeds",
    "checkpoint step",
    "episodes per seed",
    "return",
    "each seed",
    "last training evaluation",
    "success (per case)",
];

pub fn intro() -> &'static str {
    "The actor of each seed's newest checkpoint over many deterministic episodes (rocp-gpu eval \
     --episodes N --save, kept in the run's final-eval.json; its own seed stream, apart from every \
     training evaluation's). Return: mean [min, max] over seeds of each seed's mean; each seed's mean \
     and its last training evaluation (fewer episodes) in seed order, / between them; success: the \
     share of all episodes, and per case for push-r-bump (successes / episodes). * marks a checkpoint \
     short of the run's budget."
}

/// The experiments' saved evaluations, in the groups' order; a file that cannot be read, or that
/// belongs to another run (copied in from elsewhere), is left out with a warning naming it.
pub fn rows(groups: &[Group], warnings: &mut Vec<String>) -> Vec<FinalEvalRow> {
    groups
        .iter()
        .filter_map(|g| {
            let seeds: Vec<SeedEval> = g.runs.iter().filter_map(|r| seed_eval(r, warnings)).collect();
            (!seeds.is_empty()).then(|| FinalEvalRow {
                env: g.env.clone(),
                algo: g.algo.clone(),
                label: g.label.clone(),
                variant: g.variant.clone(),
                seeds,
            })
        })
        .collect()
}

fn seed_eval(run: &Run, warnings: &mut Vec<String>) -> Option<SeedEval> {
    let path = run.final_eval.as_ref()?;
    let eval = match SavedEval::read(path) {
        Ok(e) => e,
        Err(e) => {
            warnings.push(format!("skipped {e:#}"));
            return None;
        }
    };
    if (eval.env.as_str(), eval.algo.as_str(), eval.run_seed) != (run.env.as_str(), run.algo.as_str(), run.seed) {
        warnings.push(format!(
            "skipped {}: it evaluated {} on {} seed {}, the run beside it is {} on {} seed {}",
            path.display(),
            eval.algo,
            eval.env,
            eval.run_seed,
            run.algo,
            run.env,
            run.seed
        ));
        return None;
    }
    let last_step = run.last_step();
    if eval.checkpoint_step < last_step {
        warnings.push(format!(
            "{}: evaluates the checkpoint at step {}, and the run's records go on to step {last_step}",
            path.display(),
            eval.checkpoint_step
        ));
    }
    let last_training_eval = run.series("/eval", "eval_return_mean").into_iter().max_by_key(|(s, _)| *s);
    Some(SeedEval { seed: run.seed, budget: run.budget, last_training_eval, eval })
}

impl FinalEvalRow {
    /// The row of the tables, one string per [`COLUMNS`] entry.
    pub fn cells(&self) -> [String; 9] {
        let joined = |f: &dyn Fn(&SeedEval) -> String| self.seeds.iter().map(f).collect::<Vec<_>>().join(" / ");
        let mut steps: Vec<String> = self
            .seeds
            .iter()
            .map(|s| {
                let short = s.budget.is_some_and(|b| s.eval.checkpoint_step < b);
                format!("{}{}", s.eval.checkpoint_step, if short { "*" } else { "" })
            })
            .collect();
        steps.dedup();
        let mut episodes: Vec<String> = self.seeds.iter().map(|s| s.eval.returns.len().to_string()).collect();
        episodes.dedup();
        let means: Vec<f64> = self.seeds.iter().map(|s| s.eval.mean_return()).collect();
        let success = match self.seeds.iter().map(|s| s.eval.successes()).collect::<Option<Vec<usize>>>() {
            None => "–".to_string(),
            Some(k) => {
                let n: usize = self.seeds.iter().map(|s| s.eval.returns.len()).sum();
                // every seed's episodes together
                let episodes =
                    self.seeds.iter().flat_map(|s| s.eval.cases.iter().copied().zip(s.eval.success.iter().copied()));
                let cases: Vec<String> =
                    success_by_case(episodes).iter().map(|(c, k, n)| format!("{c}: {k}/{n}")).collect();
                let cases = if cases.is_empty() { String::new() } else { format!(" ({})", cases.join(", ")) };
                format!("{:.2}{cases}", k.iter().sum::<usize>() as f64 / n.max(1) as f64)
            }
        };
        [
            self.env.clone(),
            self.label.clone(),
            joined(&|s| s.seed.to_string()),
            steps.join(" / "),
            episodes.join(" / "),
            fmt_over(&over_seeds(&means)),
            joined(&|s| fmt_num(s.eval.mean_return())),
            joined(&|s| s.last_training_eval.map(|(_, v)| fmt_num(v)).unwrap_or_else(|| "–".into())),
            success,
        ]
    }
}

pub fn markdown(rows: &[FinalEvalRow]) -> String {
    md_table(TITLE, intro(), &COLUMNS, rows.iter().map(|r| r.cells().to_vec()))
}

/// One line per seed: the episodes' statistics and where they came from.
pub fn csv(rows: &[FinalEvalRow]) -> String {
    let mut s = String::from(
        "env,algo,variant,label,seed,checkpoint_step,budget,episodes,return_mean,return_std,return_min,return_max,\
         successes,success_rate,last_training_eval_step,last_training_eval_return,eval_seed,device,rocp_gpu\n",
    );
    for r in rows {
        for sd in &r.seeds {
            let e = &sd.eval;
            let (mean, min, max, std) = summarize(&e.returns);
            let k = e.successes();
            let fields = [
                csv_field(&r.env),
                csv_field(&r.algo),
                csv_field(&r.variant),
                csv_field(&r.label),
                sd.seed.to_string(),
                e.checkpoint_step.to_string(),
                sd.budget.map(|b| b.to_string()).unwrap_or_default(),
                e.returns.len().to_string(),
                mean.to_string(),
                std.to_string(),
                min.to_string(),
                max.to_string(),
                k.map(|k| k.to_string()).unwrap_or_default(),
                csv_num(k.map(|k| k as f64 / e.returns.len() as f64)),
                sd.last_training_eval.map(|(t, _)| t.to_string()).unwrap_or_default(),
                csv_num(sd.last_training_eval.map(|(_, v)| v)),
                e.eval_seed.to_string(),
                csv_field(&e.device),
                csv_field(&e.rocp_gpu),
            ];
            s += &fields.join(",");
            s += "\n";
        }
    }
    s
}
