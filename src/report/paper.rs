//! The paper's multi-panel figures in its own layout (Yang & Nguyen, tables 1 to 4), made from
//! whichever experiments a report holds. A panel whose experiments are not in the report says
//! so: the grid shows what a full reproduction still has to fill.
//! - `paper_sensor_integration` (table 1): a row per domain (pendulum, cartpole-balance,
//!   cartpole-swingup) with four columns: DDPG, TD3 and SAC on the state; the recurrent agents
//!   on the state; the position-only (`-p`) and the velocity-only (`-v`) variants.
//! - `paper_memory_tasks` (table 2): reacher-pomdp's and watermaze's returns, then push-r-bump's
//!   success rate per seed, a panel per algorithm.
//! - `paper_share` (table 3): RSAC against RSAC-Share on each env that has both, in rows:
//!   return, Q1/Q2 correlation, mean Q1.
//! - `paper_cells` (table 4): RSAC with LSTM, GRU and VRNN on each env with a cell ablation.

use crate::algo::{parse_algo, Encoder};

use super::plot::{Band, Colors, CurveSet, Curves, Panel, RefLine};
use super::runs::Group;

/// A figure, its file stem and what the report page calls it.
pub struct PaperFigure {
    pub stem: &'static str,
    pub caption: &'static str,
    pub fig: Curves,
}

/// Every paper figure for which the report holds at least one experiment.
pub fn figures(groups: &[Group], colors: &Colors) -> Vec<PaperFigure> {
    [sensor_integration(groups, colors), memory_tasks(groups, colors), share(groups, colors), cells(groups, colors)]
        .into_iter()
        .flatten()
        .map(|mut p| {
            // a note on a group or reference shared by several panels, once
            let mut seen = std::collections::BTreeSet::new();
            p.fig.notes.retain(|n| seen.insert(n.clone()));
            p
        })
        .collect()
}

/// What a panel says when the report has none of its experiments.
const NO_RUNS: &str = "no runs of these in the report";

/// The sensor-integration domains, in the paper's row order.
const SENSOR_DOMAINS: [&str; 3] = ["pendulum", "cartpole-balance", "cartpole-swingup"];

fn sensor_integration(groups: &[Group], colors: &Colors) -> Option<PaperFigure> {
    let recurrent = |g: &Group| parse_algo(&g.algo).is_ok_and(|(_, e)| e != Encoder::None);
    // the paper's six agents with their LSTM: RSAC-Share (table 3) and the other cells (table 4)
    // have their own figures
    let table1 = |g: &&Group| g.algo != "rsac-share" && cell(g) == "lstm";
    let mut panels = Vec::new();
    let mut notes = Vec::new();
    for base in SENSOR_DOMAINS {
        let (p, v) = (format!("{base}-p"), format!("{base}-v"));
        if !groups.iter().any(|g| [base, &p, &v].contains(&g.env.as_str())) {
            continue;
        }
        let on = |env: &str, recurrent_agents: Option<bool>| -> Vec<&Group> {
            groups
                .iter()
                .filter(table1)
                .filter(|g| g.env == env && recurrent_agents.is_none_or(|r| recurrent(g) == r))
                .collect()
        };
        // (caption, experiments, whether SAC on the state is drawn as the reference)
        let columns = [
            (format!("{base}: DDPG, TD3, SAC (state)"), on(base, Some(false)), false),
            (format!("{base}: recurrent agents (state)"), on(base, Some(true)), true),
            (p.clone(), on(&p, None), true),
            (v.clone(), on(&v, None), true),
        ];
        for (caption, gs, with_ref) in columns {
            let refs = if with_ref { super::state_references(groups, base, &mut notes) } else { vec![] };
            panels.push(return_panel(caption, &gs, refs, colors, &mut notes));
        }
    }
    if panels.is_empty() {
        return None;
    }
    Some(PaperFigure {
        stem: "paper_sensor_integration",
        caption: "the paper's table 1 (sensor integration): a row per domain; DDPG/TD3/SAC and the recurrent agents on the state, then the position-only and velocity-only variants",
        fig: Curves {
            title: "Sensor integration, as the paper's table 1 (mean over seeds, min–max shaded; dashed: SAC on the state)"
                .into(),
            panels,
            band: Band::MinMax,
            cols: 4,
            panel_size: (560, 400),
            notes,
        },
    })
}

fn memory_tasks(groups: &[Group], colors: &Colors) -> Option<PaperFigure> {
    const PUSH: &str = "push-r-bump";
    if !groups.iter().any(|g| ["reacher-pomdp", "watermaze", PUSH].contains(&g.env.as_str())) {
        return None;
    }
    let mut notes = Vec::new();
    let mut panels = Vec::new();
    for env in ["reacher-pomdp", "watermaze"] {
        let gs: Vec<&Group> = groups.iter().filter(|g| g.env == env).collect();
        let refs = super::reference_lines(groups, env, &mut notes);
        panels.push(return_panel(env.to_string(), &gs, refs, colors, &mut notes));
    }
    let pushes: Vec<&Group> = groups.iter().filter(|g| g.env == PUSH).collect();
    if pushes.is_empty() {
        panels.push(success_panel(format!("{PUSH}: success rate per seed"), vec![]));
    }
    for g in pushes {
        notes.extend(g.notes().into_iter().map(|n| format!("{PUSH}: {n}")));
        panels
            .push(success_panel(format!("{PUSH}: {}, success rate per seed", g.label), super::success_sets(g, colors)));
    }
    let cols = panels.len();
    Some(PaperFigure {
        stem: "paper_memory_tasks",
        caption: "the paper's table 2 (memory and active exploration): reacher-pomdp and watermaze returns, push-r-bump success rate per seed and algorithm",
        fig: Curves {
            title: "Memory and active exploration, as the paper's table 2 (mean over seeds, min–max shaded; dashed: SAC on the state)".into(),
            panels,
            band: Band::MinMax,
            cols,
            panel_size: (520, 400),
            notes,
        },
    })
}

fn share(groups: &[Group], colors: &Colors) -> Option<PaperFigure> {
    let find = |env: &str, label: &str| groups.iter().find(|g| g.env == env && g.label == label);
    let mut envs: Vec<&str> = groups
        .iter()
        .map(|g| g.env.as_str())
        .filter(|env| find(env, "rsac").is_some() && find(env, "rsac-share").is_some())
        .collect();
    envs.dedup();
    if envs.is_empty() {
        return None;
    }
    const ROWS: [(&str, &str, &str, &str); 3] = [
        ("/eval", "eval_return_mean", "return", "return"),
        ("/update", "qf_corr", "Q1/Q2 correlation", "correlation"),
        ("/update", "qf1_values", "mean Q1", "Q"),
    ];
    let mut notes = Vec::new();
    for env in &envs {
        for g in [find(env, "rsac"), find(env, "rsac-share")].into_iter().flatten() {
            notes.extend(g.notes().into_iter().map(|n| format!("{env}: {n}")));
        }
    }
    let mut panels = Vec::new();
    for (topic, field, what, y_desc) in ROWS {
        for env in &envs {
            let pair: Vec<&Group> = [find(env, "rsac"), find(env, "rsac-share")].into_iter().flatten().collect();
            let sets = super::curve_sets(&pair, colors, topic, field);
            panels.push(Panel {
                caption: format!("{env}: {what}"),
                y_desc: y_desc.into(),
                sets,
                refs: vec![],
                y_range: None,
                empty: None,
            });
        }
    }
    Some(PaperFigure {
        stem: "paper_share",
        caption: "the paper's table 3: RSAC-Share against RSAC, return, Q1/Q2 correlation and mean Q1 per env",
        fig: Curves {
            title: "RSAC-Share against RSAC, as the paper's table 3 (mean over seeds, ± one std shaded)".into(),
            cols: envs.len(),
            panels,
            band: Band::Std,
            panel_size: (620, 420),
            notes,
        },
    })
}

/// The experiment's summarizer cell (`lstm` unless its config sets another).
fn cell(g: &Group) -> &str {
    g.runs.first().and_then(|r| r.config.get("cell")).and_then(|c| c.as_str()).unwrap_or("lstm")
}

fn cells(groups: &[Group], colors: &Colors) -> Option<PaperFigure> {
    let ablation = |g: &&Group| g.algo == "rsac" && !g.runs.is_empty();
    let mut envs: Vec<&str> =
        groups.iter().filter(ablation).filter(|g| cell(g) != "lstm").map(|g| g.env.as_str()).collect();
    envs.dedup();
    if envs.is_empty() {
        return None;
    }
    let mut notes = Vec::new();
    let panels = envs
        .iter()
        .map(|env| {
            let mut gs: Vec<&Group> = groups.iter().filter(ablation).filter(|g| g.env == *env).collect();
            gs.sort_by_key(|g| ["lstm", "gru", "vrnn"].iter().position(|c| *c == cell(g)));
            return_panel(env.to_string(), &gs, vec![], colors, &mut notes)
        })
        .collect();
    Some(PaperFigure {
        stem: "paper_cells",
        caption: "the paper's table 4: RSAC with an LSTM, a GRU and a VRNN summarizer per env",
        fig: Curves {
            title: "RSAC's summarizer: LSTM, GRU, VRNN, as the paper's table 4 (mean over seeds, min–max shaded)"
                .into(),
            cols: envs.len().min(4),
            panels,
            band: Band::MinMax,
            panel_size: (620, 420),
            notes,
        },
    })
}

/// A panel of the evaluation return of `gs`, with `refs`; the groups' notes (one seed, runs
/// that stop short) go to `notes`, prefixed with the env.
fn return_panel(caption: String, gs: &[&Group], refs: Vec<RefLine>, colors: &Colors, notes: &mut Vec<String>) -> Panel {
    let sets = super::curve_sets(gs, colors, "/eval", "eval_return_mean");
    for (g, s) in gs.iter().zip(&sets) {
        notes
            .extend(g.notes().into_iter().chain(super::thinning_note(g, &s.points)).map(|n| format!("{}: {n}", g.env)));
    }
    let empty = sets.is_empty().then(|| NO_RUNS.to_string());
    Panel { caption, y_desc: "return".into(), sets, refs, y_range: None, empty }
}

fn success_panel(caption: String, sets: Vec<CurveSet>) -> Panel {
    let empty = sets.is_empty().then(|| NO_RUNS.to_string());
    Panel { caption, y_desc: "success rate".into(), sets, refs: vec![], y_range: Some((-0.05, 1.05)), empty }
}
