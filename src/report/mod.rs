//! `rocp-gpu report RUN_DIR... --out DIR`: the paper's figures and tables from run records.
//!
//! Runs (directories holding `metrics.mcap`) are grouped into experiments (env, algorithm,
//! variant; [`runs`]) whose seeds are drawn and tabulated together:
//! - `curves.*` and `curves_ENV.*`: evaluation return against steps, mean over seeds with the
//!   min–max band, algorithms overlaid, the full-state SAC result as a dashed reference line;
//! - `success_ENV.*` (push-r-bump): success rate per seed;
//! - `stats_ENV.*`: Q1/Q2 correlation, mean Q, α, losses: mean ± one std over seeds;
//! - `cost.*`: ms per update and wall time per 1000 steps, with the devices;
//! - `tables.md`, `returns.csv`, `returns_at_budgets.csv`, `cost.csv`, and `final_eval.csv`
//!   with the final actors over many episodes (`eval --save`; [`final_eval`]);
//! - `traj_*.*` from evaluation recordings (`*.mcap` in a run directory) and `memory_*.*`: the
//!   summarizer's states of one layer along recorded episodes on their principal components;
//! - `paper_*.*`: the same curves in the paper's own layouts (`paper.rs`);
//! - `index.html` showing all of it.
//!
//! Data that stops short (a killed run, a run still going, one seed) is drawn as far as it goes
//! and a note on the figure says so; a file that cannot be read is skipped with a warning that
//! names it. Every figure is written as SVG and PNG.

pub mod final_eval;
mod html;
mod paper;
pub mod pca;
pub mod plot;
pub mod recording;
pub mod runs;
pub mod stats;

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use plot::{Band, Colors, CurveSet, Panel, RefLine};
use runs::Group;
use stats::Point;

/// What `rocp-gpu report` takes besides the run directories.
#[derive(Clone, Debug)]
pub struct Options {
    pub out: PathBuf,
    /// Step budgets of the returns-at-budget table (default: quarters of each env's budget).
    pub budgets: Option<Vec<u64>>,
    /// Summarizer layer of the memory pictures (default: the last).
    pub memory_layer: Option<usize>,
    /// Episodes drawn per recording (push-r-bump: one per case, at least the three cases).
    pub episodes: usize,
}

impl Options {
    pub fn new(out: impl Into<PathBuf>) -> Options {
        Options { out: out.into(), budgets: None, memory_layer: None, episodes: 3 }
    }
}

/// What a report wrote.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub runs: usize,
    pub experiments: usize,
    pub files: Vec<PathBuf>,
    pub warnings: Vec<String>,
}

/// `name` as a file name: letters, digits, `-`, `_` and `.` kept, the rest `_`.
fn file_stem(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect()
}

/// Make the report of the runs under `inputs` (directories, parents of run directories,
/// `metrics.mcap` files or glob patterns) in `opts.out`.
pub fn report(inputs: &[String], opts: &Options) -> Result<Summary> {
    let mut warnings = Vec::new();
    let dirs = runs::find_run_dirs(inputs, &mut warnings)?;
    if dirs.is_empty() {
        bail!("no run directory (one holding metrics.mcap) found in {}", inputs.join(", "));
    }
    let mut loaded = Vec::new();
    for d in &dirs {
        match runs::load_run(d) {
            Ok(r) => loaded.push(r),
            // the error names the file
            Err(e) => warnings.push(format!("skipped {}: {e:#}", d.display())),
        }
    }
    let n_runs = loaded.len();
    let groups = runs::group(loaded, &mut warnings);
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let colors = Colors::new(groups.iter().map(|g| g.label.clone()).collect());
    let mut files = Vec::new();
    let mut sections = Vec::new();
    let envs: Vec<String> = {
        let mut seen = BTreeSet::new();
        groups.iter().filter(|g| seen.insert(g.env.clone())).map(|g| g.env.clone()).collect()
    };
    let of_env = |env: &str| -> Vec<&Group> { groups.iter().filter(|g| g.env == env).collect() };

    // ---- learning curves
    let mut entries = Vec::new();
    let mut all_panels = Vec::new();
    let mut all_notes = Vec::new();
    for env in &envs {
        let gs = of_env(env);
        let sets = curve_sets(&gs, &colors, "/eval", "eval_return_mean");
        let mut notes: Vec<String> = gs.iter().flat_map(|g| g.notes()).collect();
        notes.extend(gs.iter().zip(&sets).filter_map(|(g, s)| thinning_note(g, &s.points)));
        let refs = reference_lines(&groups, env, &mut notes);
        let caption = format!("{env}: evaluation return (mean over seeds, min–max shaded)");
        let fig = plot::Curves {
            title: format!("Learning curves: {env}"),
            panels: vec![Panel {
                caption: caption.clone(),
                y_desc: "return".into(),
                sets,
                refs,
                y_range: None,
                empty: None,
            }],
            band: Band::MinMax,
            cols: 1,
            panel_size: (1100, 680),
            notes: notes.clone(),
        };
        let stem = format!("curves_{}", file_stem(env));
        files.extend(plot::save(&fig, &opts.out, &stem)?);
        entries.push(html::Entry { stem, caption });
        // the same panel in the all-envs grid, captioned by the env alone
        let mut panel = fig.panels.into_iter().next().expect("one panel");
        panel.caption = env.clone();
        all_panels.push(panel);
        all_notes.extend(notes.into_iter().map(|n| format!("{env}: {n}")));
    }
    if !all_panels.is_empty() {
        let fig = plot::Curves {
            title:
                "Evaluation return against environment steps (mean over seeds, min–max shaded; dashed: full-state SAC)"
                    .into(),
            panels: all_panels,
            band: Band::MinMax,
            cols: 3,
            panel_size: (620, 430),
            notes: all_notes,
        };
        files.extend(plot::save(&fig, &opts.out, "curves")?);
        entries.insert(0, html::Entry { stem: "curves".into(), caption: "all environments".into() });
    }
    sections.push(html::Section {
        title: "Learning curves".into(),
        intro: "Deterministic evaluation return (eval_return_mean) at each evaluation: the line is the mean over seeds, the band their min–max; a dashed line is the full-state SAC experiment's final return where one is in the report.".into(),
        entries,
    });

    // ---- the paper's own multi-panel layouts
    let mut entries = Vec::new();
    for p in paper::figures(&groups, &colors) {
        files.extend(plot::save(&p.fig, &opts.out, p.stem)?);
        entries.push(html::Entry { stem: p.stem.into(), caption: p.caption.into() });
    }
    sections.push(html::Section {
        title: "The paper's figures".into(),
        intro: "The same curves in the paper's layouts (tables 1 to 4 of Yang & Nguyen); a panel whose experiments are not in this report says so.".into(),
        entries,
    });

    // ---- success rate per seed
    let mut entries = Vec::new();
    for env in &envs {
        let gs = of_env(env);
        if !gs.iter().any(|g| g.runs.iter().any(|r| !r.series("/eval", "success_rate").is_empty())) {
            continue;
        }
        let sets = gs.iter().flat_map(|g| success_sets(g, &colors)).collect();
        let notes: Vec<String> = gs.iter().flat_map(|g| g.notes()).collect();
        let caption = format!("{env}: success rate of each seed's evaluation episodes");
        let fig = plot::Curves {
            title: format!("Success rate per seed: {env}"),
            panels: vec![Panel {
                caption: caption.clone(),
                y_desc: "success rate".into(),
                sets,
                refs: vec![],
                y_range: Some((-0.05, 1.05)),
                empty: None,
            }],
            band: Band::MinMax,
            cols: 1,
            panel_size: (1100, 650),
            notes,
        };
        let stem = format!("success_{}", file_stem(env));
        files.extend(plot::save(&fig, &opts.out, &stem)?);
        entries.push(html::Entry { stem, caption });
    }
    sections.push(html::Section {
        title: "Success rate (push-r-bump)".into(),
        intro: "One line per seed, as in the paper: the share of evaluation episodes that pushed the right bump."
            .into(),
        entries,
    });

    // ---- statistics panels
    const STATS: [(&str, &str, &str); 6] = [
        ("qf_corr", "Pearson correlation of Q1 and Q2", "correlation"),
        ("qf1_values", "mean Q1 value", "Q"),
        ("alpha", "entropy temperature α", "α"),
        ("qf1_loss", "critic loss (Q1)", "loss"),
        ("actor_loss", "actor loss", "loss"),
        ("alpha_loss", "α loss", "loss"),
    ];
    let mut entries = Vec::new();
    for env in &envs {
        let gs = of_env(env);
        let panels = STATS
            .iter()
            .map(|(field, caption, y)| {
                let mut sets = curve_sets(&gs, &colors, "/update", field);
                sets.retain(|s| !s.points.is_empty());
                Panel {
                    caption: caption.to_string(),
                    y_desc: y.to_string(),
                    sets,
                    refs: vec![],
                    y_range: None,
                    empty: None,
                }
            })
            .collect();
        let fig = plot::Curves {
            title: format!("Training statistics: {env} (mean over seeds, ± one standard deviation shaded)"),
            panels,
            band: Band::Std,
            cols: 3,
            panel_size: (600, 420),
            notes: gs.iter().flat_map(|g| g.notes()).collect(),
        };
        let stem = format!("stats_{}", file_stem(env));
        files.extend(plot::save(&fig, &opts.out, &stem)?);
        entries.push(html::Entry { stem, caption: format!("{env}: Q-value correlation, mean Q, α and losses") });
    }
    sections.push(html::Section {
        title: "Training statistics".into(),
        intro: "Means of each logging window's updates (the /update channel), mean ± one standard deviation over seeds (population std).".into(),
        entries,
    });

    // ---- cost
    let cost: Vec<stats::CostRow> = groups.iter().map(stats::cost_row).collect();
    let mut entries = Vec::new();
    if !cost.is_empty() {
        let notes: Vec<String> = groups
            .iter()
            .filter(|g| g.runs.len() == 1)
            .map(|g| format!("{} on {}: 1 seed only", g.label, g.env))
            .collect();
        let fig =
            plot::Cost { rows: cost.clone(), colors: groups.iter().map(|g| colors.of(&g.label)).collect(), notes };
        files.extend(plot::save(&fig, &opts.out, "cost")?);
        entries.push(html::Entry {
            stem: "cost".into(),
            caption: "ms per gradient update and wall-clock seconds per 1000 environment steps, with each run's device"
                .into(),
        });
    }
    sections.push(html::Section {
        title: "Cost".into(),
        intro: "ms per update: mean of the /perf windows' ms_per_update per seed; s per 1000 steps: a seed's last wall_s over its last step, warm-up and evaluations included.".into(),
        entries,
    });

    // ---- tables
    let rows: Vec<stats::ReturnRow> = envs
        .iter()
        .flat_map(|env| {
            let gs = of_env(env);
            let budgets = opts.budgets.clone().unwrap_or_else(|| stats::default_budgets(&gs));
            gs.into_iter().map(move |g| stats::return_row(g, &budgets)).collect::<Vec<_>>()
        })
        .collect();

    let scores = scores(&groups)?;

    // ---- trajectories and memory, from evaluation recordings
    let (traj, memory, rec_rows) = recordings(&groups, opts, &mut files, &mut warnings)?;
    let final_evals = final_eval::rows(&groups, &mut warnings);
    let mut tables = stats::tables_md(&rows, &scores, &cost, &rec_rows);
    if !final_evals.is_empty() {
        tables += &final_eval::markdown(&final_evals);
    }
    for (name, text) in [
        ("tables.md", tables),
        ("returns.csv", stats::returns_csv(&rows)),
        ("scores.csv", stats::scores_csv(&scores)),
        ("returns_at_budgets.csv", stats::budgets_csv(&rows)),
        ("cost.csv", stats::cost_csv(&cost)),
        ("final_eval.csv", final_eval::csv(&final_evals)),
    ] {
        let p = opts.out.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        files.push(p);
    }
    sections.push(html::Section {
        title: "Trajectories".into(),
        intro: "Episodes of evaluation recordings (rocp-gpu eval --record) found in the run directories.".into(),
        entries: traj,
    });
    sections.push(html::Section {
        title: "Memory".into(),
        intro: "The summarizer's cell state (LSTM; hidden state otherwise) of one layer along recorded episodes, projected on the principal components of all of them.".into(),
        entries: memory,
    });

    let all_runs: Vec<runs::Run> = groups.iter().flat_map(|g| g.runs.iter().cloned()).collect();
    let page = html::Page {
        runs: &all_runs,
        warnings: &warnings,
        returns: &rows,
        scores: &scores,
        final_evals: &final_evals,
        cost: &cost,
        sections,
        tables: vec![
            ("tables.md", "tables.md"),
            ("returns.csv", "returns.csv"),
            ("returns_at_budgets.csv", "returns_at_budgets.csv"),
            ("scores.csv", "scores.csv"),
            ("cost.csv", "cost.csv"),
            ("final_eval.csv", "final_eval.csv"),
        ],
    };
    let index = opts.out.join("index.html");
    std::fs::write(&index, html::render(&page)).with_context(|| format!("writing {}", index.display()))?;
    files.push(index);
    Ok(Summary { runs: n_runs, experiments: groups.len(), files, warnings })
}

/// Every experiment that has a full-state SAC reference in the report, scored against it (the
/// random returns computed here, once per reference env).
fn scores(groups: &[Group]) -> Result<Vec<stats::ScoreRow>> {
    let mut random: BTreeMap<String, f64> = BTreeMap::new();
    let mut rows = Vec::new();
    for g in groups {
        let Some(reference) = stats::sac_reference(groups, g) else { continue };
        let zero = match random.get(&reference.env) {
            Some(&z) => z,
            None => {
                let z = rocp_envs::random_return(&reference.env, stats::RANDOM_EPISODES)
                    .with_context(|| format!("random actions on {}", reference.env))?;
                random.insert(reference.env.clone(), z);
                z
            }
        };
        rows.push(stats::score_row(g, reference, zero));
    }
    Ok(rows)
}

/// Where a curve's mean and band rest on fewer seeds than the experiment has (seeds that
/// stopped earlier), say from which step on.
fn thinning_note(g: &Group, points: &[Point]) -> Option<String> {
    let all = g.runs.len();
    let first = points.iter().find(|p| p.n < all)?;
    let fewest = points.iter().skip_while(|p| p.n == all).map(|p| p.n).min().unwrap_or(first.n);
    Some(format!(
        "{}: from step {} on the curve rests on {} of {all} seeds{}",
        g.label,
        first.step,
        first.n,
        if fewest < first.n { format!(" (at the end {fewest})") } else { String::new() }
    ))
}

/// One curve per experiment: `field` of `topic`, mean over its seeds, in its colour.
fn curve_sets(gs: &[&Group], colors: &Colors, topic: &str, field: &str) -> Vec<CurveSet> {
    gs.iter()
        .map(|g| CurveSet {
            label: seeds_label(g),
            color: colors.of(&g.label),
            points: stats::curve(&g.runs, topic, field),
        })
        .collect()
}

/// One curve per seed of `g`: its evaluations' success rate, in shades of `g`'s colour.
fn success_sets(g: &Group, colors: &Colors) -> Vec<CurveSet> {
    g.runs
        .iter()
        .enumerate()
        .map(|(k, r)| CurveSet {
            label: format!("{} seed {}", g.label, r.seed),
            color: plot::shade(colors.of(&g.label), k),
            points: r
                .series("/eval", "success_rate")
                .into_iter()
                .map(|(step, v)| Point { step, n: 1, mean: v, min: v, max: v, std: 0.0 })
                .collect(),
        })
        .collect()
}

/// Legend label: the experiment and its seed count.
fn seeds_label(g: &Group) -> String {
    format!("{} ({} seed{})", g.label, g.runs.len(), if g.runs.len() == 1 { "" } else { "s" })
}

/// The dashed full-state SAC line(s) of `env`'s panel: each SAC experiment on the full-state
/// version, at the mean over its seeds of their final evaluation.
fn reference_lines(groups: &[Group], env: &str, notes: &mut Vec<String>) -> Vec<RefLine> {
    let Some(full) = runs::full_state_of(env) else { return vec![] };
    state_references(groups, full, notes)
}

/// The dashed line of each SAC experiment on the full-state env `full`.
fn state_references(groups: &[Group], full: &str, notes: &mut Vec<String>) -> Vec<RefLine> {
    groups
        .iter()
        .filter(|g| g.env == full && g.algo == "sac")
        .filter_map(|g| {
            let row = stats::return_row(g, &[]);
            let f = row.final_?;
            if row.partial {
                notes.push(format!("reference {} on {full}: a seed's records stop short", g.label));
            }
            Some(RefLine {
                label: format!("{}-state on {full} (final, {} seed{})", g.label, f.n, if f.n == 1 { "" } else { "s" }),
                value: f.mean,
                color: plotters::style::RGBColor(40, 40, 40),
            })
        })
        .collect()
}

/// Trajectory and memory pictures of every recording in the groups' run directories, and each
/// recording's summary row.
fn recordings(
    groups: &[Group],
    opts: &Options,
    files: &mut Vec<PathBuf>,
    warnings: &mut Vec<String>,
) -> Result<(Vec<html::Entry>, Vec<html::Entry>, Vec<stats::RecordingRow>)> {
    let (mut traj, mut memory, mut rows) = (Vec::new(), Vec::new(), Vec::new());
    for g in groups {
        for run in &g.runs {
            for path in &run.recordings {
                let rec = match recording::read(path) {
                    Ok(r) => r,
                    Err(e) => {
                        warnings.push(format!("skipped recording {}: {e:#}", path.display()));
                        continue;
                    }
                };
                if rec.episodes.is_empty() {
                    warnings.push(format!("skipped recording {}: no steps recorded", path.display()));
                    continue;
                }
                rows.push(stats::RecordingRow::new(&g.label, run.seed, &rec));
                let rec_name = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
                let base = file_stem(&format!("{}_{}_seed{}_{}", rec.env, g.label, run.seed, rec_name));
                let at = rec.checkpoint_step.map(|s| format!(", checkpoint at step {s}")).unwrap_or_default();
                let mut file_notes = Vec::new();
                if !rec.complete {
                    file_notes.push("recording cut off".to_string());
                }
                let picked = recording::pick_episodes(&rec, opts.episodes);
                for ep in &picked {
                    let (er, whole) = ep.to_record(&rec.env);
                    let mut title = format!(
                        "{} · {} seed {}{at} · episode {}: return {:.2} in {} steps",
                        rec.env,
                        g.label,
                        run.seed,
                        ep.index,
                        ep.episode_return(),
                        ep.steps.len()
                    );
                    if let Some(c) = ep.case(&rec.state_names) {
                        title += &format!(", case {c}, {}", if ep.success() { "success" } else { "no success" });
                    }
                    if !ep.ended() {
                        title += " (episode cut off)";
                    } else if !whole {
                        title += " (final state not recorded)";
                    }
                    let stem = format!("traj_{base}_ep{}", ep.index);
                    let mut ok = true;
                    for ext in ["svg", "png"] {
                        let p = opts.out.join(format!("{stem}.{ext}"));
                        match rocp_envs::render_record(&rec.env, &er, &title, &p) {
                            Ok(()) => files.push(p),
                            Err(e) => {
                                warnings.push(format!("recording {}: episode {}: {e}", path.display(), ep.index));
                                ok = false;
                                break;
                            }
                        }
                    }
                    if ok {
                        traj.push(html::Entry { stem, caption: title });
                    }
                }
                // memory
                let Some(first) = picked.first() else { continue };
                let n_layers = first.steps[0].h.len();
                if n_layers == 0 {
                    continue; // an MLP agent has no memory
                }
                let layer = opts.memory_layer.unwrap_or(n_layers - 1);
                if layer >= n_layers {
                    warnings.push(format!(
                        "recording {}: no summarizer layer {layer} (it has {n_layers}); no memory picture",
                        path.display()
                    ));
                    continue;
                }
                let mut eps = Vec::new();
                let mut kind = "";
                for ep in &picked {
                    if let Some((states, k)) = recording::memory(ep, layer) {
                        kind = k;
                        let label = match ep.case(&rec.state_names) {
                            Some(c) => format!("case {c}, {}", if ep.success() { "success" } else { "no success" }),
                            None => format!("episode {}: return {:.2}", ep.index, ep.episode_return()),
                        };
                        let events =
                            ep.first_touches(&rec.env).into_iter().map(|(k, b)| (k, format!("bump {b}"))).collect();
                        eps.push(plot::MemoryEpisode { label, states, events });
                    }
                }
                if eps.is_empty() {
                    continue;
                }
                let all: Vec<Vec<f64>> = eps.iter().flat_map(|e| e.states.iter().cloned()).collect();
                let dim = all[0].len();
                let pca = pca::Pca::fit(&all, 3);
                let mut notes = file_notes.clone();
                if dim < 3 {
                    notes.push(format!("the layer has {dim} units: fewer than three components"));
                }
                let title = format!(
                    "Memory: {} · {} seed {}{at} · layer {layer} {kind} ({dim} units), PCA over {} steps",
                    rec.env,
                    g.label,
                    run.seed,
                    all.len()
                );
                let fig = plot::Memory { title: title.clone(), pca, episodes: eps, notes };
                let stem = format!("memory_{base}_layer{layer}");
                files.extend(plot::save(&fig, &opts.out, &stem)?);
                memory.push(html::Entry { stem, caption: title });
            }
        }
    }
    Ok((traj, memory, rows))
}
