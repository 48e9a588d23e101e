//! `rocp-gpu report` over small real runs made here (two seeds, short budgets): every expected
//! file is written, PNGs decode, SVGs and the index parse, the tables hold the MCAP files'
//! numbers, a killed run's cut-off file still reports, an unreadable file is a warning, and the
//! PCA behind the memory picture recovers a known low-dimensional structure.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use rocp_gpu::backend::cpu::CpuBackend;
use rocp_gpu::metrics;
use rocp_gpu::report::{self, pca::Pca, recording, Options};
use rocp_gpu::train::eval::{eval_checkpoint, SAVED_EVAL_FILE};
use rocp_gpu::train::{train, Config, Progress};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rocp-report-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Tiny networks and budgets: the point is the records, not learning.
fn run(root: &Path, algo: &str, env: &str, seed: u64, steps: u64, every: u64) -> PathBuf {
    run_with(root, algo, env, seed, steps, every, &[])
}

/// [`run`] with more `--set`s (`cell=gru`).
fn run_with(root: &Path, algo: &str, env: &str, seed: u64, steps: u64, every: u64, extra: &[&str]) -> PathBuf {
    let mut sets: Vec<String> = [
        format!("steps={steps}"),
        format!("seed={seed}"),
        format!("warmup_steps={every}"),
        format!("eval_every={every}"),
        "eval_episodes=2".into(),
        "mlp_hidden=[16,16]".into(),
        "rnn_hidden=8".into(),
        "rnn_layers=2".into(),
        "batch_size=2".into(),
    ]
    .into();
    sets.extend(extra.iter().map(|s| s.to_string()));
    let cfg = Config::resolve(Some(algo), Some(env), None, &sets).unwrap();
    let dir = root.join(env).join(algo).join(format!("seed-{seed}"));
    train(&CpuBackend::<f32>::new(), &cfg, Some(&dir), Progress::Quiet).unwrap();
    dir
}

/// The runs, made once for all tests: push-r-bump RSAC and RSAC-Share (two seeds each, with an
/// evaluation recording of each case), RSAC on pendulum-p (one seed) with SAC on the full-state
/// pendulum as its reference (two seeds), RSAC on watermaze with a recording, RSAC with a GRU
/// on pendulum-v (the cell ablation of the paper's table 4).
fn runs() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let root = tmp("runs");
        let be = CpuBackend::<f32>::new();
        for seed in 0..2 {
            let d = run(&root, "rsac", "push-r-bump", seed, 300, 100);
            if seed == 0 {
                // 8 episodes: each of the three cases (drawn per episode) shows up
                eval_checkpoint(&be, &d, 8, 0, Some(&d.join("eval.mcap"))).unwrap();
            }
            run(&root, "rsac-share", "push-r-bump", seed, 300, 100);
            run(&root, "sac", "pendulum", seed, 400, 200);
        }
        let d = run(&root, "rsac", "pendulum-p", 0, 400, 200);
        eval_checkpoint(&be, &d, 1, 0, Some(&d.join("eval.mcap"))).unwrap();
        let d = run(&root, "rsac", "watermaze", 0, 400, 200);
        eval_checkpoint(&be, &d, 2, 0, Some(&d.join("eval-record.mcap"))).unwrap();
        run_with(&root, "rsac", "pendulum-v", 0, 400, 200, &["cell=gru"]);
        root
    })
}

fn check_png(p: &Path) {
    let img = image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).to_rgb8();
    assert!(img.width() >= 600 && img.height() >= 300, "{}: {:?}", p.display(), img.dimensions());
    // drawn on: dark pixels (text, axes, lines) make up a real share of the picture
    let dark = img.pixels().filter(|px| px.0.iter().map(|&c| c as u32).sum::<u32>() < 300).count();
    assert!(dark > 2000, "{}: only {dark} dark pixels", p.display());
}

fn check_svg(p: &Path) -> String {
    let text = std::fs::read_to_string(p).unwrap();
    let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg", "{}", p.display());
    text
}

/// Split one CSV line (quoted fields may hold commas).
fn csv_line(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

fn csv(p: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut lines = text.lines();
    let head = csv_line(lines.next().unwrap());
    lines.map(|l| head.iter().cloned().zip(csv_line(l)).collect()).collect()
}

/// Each seed's eval returns, read straight from the MCAP files, keyed by (env, algo).
type Evals = BTreeMap<(String, String), Vec<Vec<(u64, f64)>>>;

fn evals_from_mcap(root: &Path) -> Evals {
    let mut out = Evals::new();
    let mut dirs = vec![root.to_path_buf()];
    while let Some(d) = dirs.pop() {
        let path = d.join("metrics.mcap");
        if let (Ok(meta), Ok((msgs, _))) = (metrics::metadata(&path), metrics::read(&path)) {
            let ev = msgs
                .iter()
                .filter(|m| m.topic == "/eval")
                .map(|m| (m.get("step").unwrap() as u64, m.get("eval_return_mean").unwrap()))
                .collect();
            out.entry((meta["env"].clone(), meta["algo"].clone())).or_default().push(ev);
        }
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            }
        }
    }
    out
}

fn num(row: &BTreeMap<String, String>, k: &str) -> f64 {
    row[k].parse().unwrap_or_else(|_| panic!("{k} = {:?}", row[k]))
}

/// mean/min/max columns `prefix_*` equal the per-seed values (min and max exactly, the mean to
/// the last bits of a sum in another order).
fn assert_over_seeds(row: &BTreeMap<String, String>, prefix: &str, per_seed: &[f64]) {
    let mean = per_seed.iter().sum::<f64>() / per_seed.len() as f64;
    let min = per_seed.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = per_seed.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(num(row, &format!("{prefix}_min")), min, "{row:?}");
    assert_eq!(num(row, &format!("{prefix}_max")), max, "{row:?}");
    assert!((num(row, &format!("{prefix}_mean")) - mean).abs() <= 1e-12 * mean.abs().max(1.0), "{row:?}");
}

#[test]
fn report_over_real_runs() {
    let root = runs();
    let out = tmp("out");
    let r = report::report(&[root.display().to_string()], &Options::new(&out)).unwrap();
    assert_eq!(r.runs, 9);
    assert_eq!(r.experiments, 6, "push-r-bump x2, pendulum, pendulum-p, watermaze, pendulum-v");
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);

    // every expected figure, in both formats
    let mut stems = vec!["curves".to_string(), "cost".to_string(), "success_push-r-bump".to_string()];
    for env in ["push-r-bump", "pendulum", "pendulum-p", "watermaze", "pendulum-v"] {
        stems.push(format!("curves_{env}"));
        stems.push(format!("stats_{env}"));
    }
    for table in ["sensor_integration", "memory_tasks", "share", "cells"] {
        stems.push(format!("paper_{table}"));
    }
    for s in &stems {
        for ext in ["svg", "png"] {
            assert!(out.join(format!("{s}.{ext}")).is_file(), "{s}.{ext} missing");
        }
    }
    for f in ["index.html", "tables.md", "returns.csv", "returns_at_budgets.csv", "scores.csv", "cost.csv"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let names: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    let count = |prefix: &str| names.iter().filter(|n| n.starts_with(prefix) && n.ends_with(".png")).count();
    // push-r-bump: one trajectory per case (three cases in 8 episodes), one memory picture
    assert_eq!(count("traj_push-r-bump_rsac_seed0_eval_ep"), 3, "{names:?}");
    assert_eq!(count("memory_push-r-bump_rsac_seed0_eval_layer1"), 1, "{names:?}");
    assert_eq!(count("traj_pendulum-p_rsac_seed0_eval_ep0"), 1, "{names:?}");
    assert_eq!(count("traj_watermaze_rsac_seed0_eval-record_ep"), 2, "{names:?}");
    assert_eq!(count("memory_"), 3, "{names:?}");

    // every PNG decodes and is drawn on, every SVG parses
    let mut svg_text = BTreeMap::new();
    for n in &names {
        let p = out.join(n);
        if n.ends_with(".png") {
            check_png(&p);
        } else if n.ends_with(".svg") {
            svg_text.insert(n.clone(), check_svg(&p));
        }
    }
    assert_eq!(svg_text.len(), count(""), "one SVG per PNG");
    // the learning curves overlay both algorithms, with the full-state SAC line on pendulum-p,
    // and say that pendulum-p has one seed only
    let c = &svg_text["curves_push-r-bump.svg"];
    assert!(c.contains("rsac (2 seeds)") && c.contains("rsac-share (2 seeds)"), "legend");
    let c = &svg_text["curves_pendulum-p.svg"];
    assert!(c.contains("sac-state on pendulum (final, 2 seeds)"), "reference line");
    assert!(c.contains("1 seed only"), "one-seed note");
    assert!(svg_text["cost.svg"].contains("CPU") || svg_text["cost.svg"].contains("cpu"), "device named");
    // the paper's layouts: each panel holds its experiments, or says that the report has none
    let has = |stem: &str, texts: &[&str]| {
        for t in texts {
            assert!(svg_text[&format!("{stem}.svg")].contains(t), "{stem}: no {t:?}");
        }
    };
    let none = "no runs of these in the report";
    has("paper_sensor_integration", &["pendulum: DDPG, TD3, SAC (state)", "sac (2 seeds)", none]);
    has("paper_sensor_integration", &["pendulum-v", "sac-state on pendulum (final, 2 seeds)"]);
    // table 1 has the LSTM agents only: pendulum-v's GRU run is table 4's
    assert!(!svg_text["paper_sensor_integration.svg"].contains("rsac-gru"), "a cell ablation in table 1");
    let one_seed = "pendulum-p: rsac: 1 seed only (seed 0)";
    assert_eq!(svg_text["paper_sensor_integration.svg"].matches(one_seed).count(), 1, "notes: once each");
    assert!(!svg_text["paper_sensor_integration.svg"].contains("cartpole"), "rows only for domains with runs");
    has("paper_memory_tasks", &["watermaze", "reacher-pomdp", none]);
    has(
        "paper_memory_tasks",
        &["rsac, success rate per seed", "rsac-share, success rate per seed", "rsac-share seed 1"],
    );
    has("paper_share", &["push-r-bump: return", "push-r-bump: Q1/Q2 correlation", "push-r-bump: mean Q1"]);
    has("paper_cells", &["pendulum-v", "rsac-gru (1 seed)"]);
    assert!(!svg_text["paper_cells.svg"].contains("pendulum-p"), "pendulum-p has no cell ablation");
    // push-r-bump's memory picture marks each drawn episode's first touch of each bump, as the
    // recording's states say (watermaze's has no such marks)
    let rec = recording::read(&runs().join("push-r-bump/rsac/seed-0/eval.mcap")).unwrap();
    let touches: usize = recording::pick_episodes(&rec, Options::new(&out).episodes)
        .iter()
        .map(|e| e.first_touches("push-r-bump").len())
        .sum();
    let mem = &svg_text["memory_push-r-bump_rsac_seed0_eval_layer1.svg"];
    assert_eq!(mem.matches("\nbump 1\n").count() + mem.matches("\nbump 2\n").count(), 2 * touches, "two charts");
    assert_eq!(mem.contains("triangle: first touch of a bump"), touches > 0);
    assert!(!svg_text["memory_watermaze_rsac_seed0_eval-record_layer1.svg"].contains("first touch"));

    // the index is well-formed and every picture it shows exists
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(html.contains("<h3>Against full-state SAC</h3>") && html.contains("<td>sac on pendulum</td>"), "scores");
    let opt = roxmltree::ParsingOptions { allow_dtd: true, ..Default::default() };
    let doc = roxmltree::Document::parse_with_options(&html, opt).unwrap();
    let imgs: Vec<&str> =
        doc.descendants().filter(|n| n.has_tag_name("img")).map(|n| n.attribute("src").unwrap()).collect();
    assert_eq!(imgs.len(), count(""), "every figure on the page");
    for src in imgs {
        assert!(out.join(src).is_file(), "{src}");
    }

    // the tables hold the MCAP files' numbers
    let evals = evals_from_mcap(root);
    let rows = csv(&out.join("returns.csv"));
    assert_eq!(rows.len(), 6);
    for row in &rows {
        let seeds = &evals[&(row["env"].clone(), row["algo"].clone())];
        assert_eq!(row["seeds"].split(' ').count(), seeds.len());
        assert_eq!(row["partial"], "false");
        let finals: Vec<f64> = seeds.iter().map(|s| s.last().unwrap().1).collect();
        let bests: Vec<f64> = seeds.iter().map(|s| s.iter().map(|e| e.1).fold(f64::NEG_INFINITY, f64::max)).collect();
        assert_over_seeds(row, "final", &finals);
        assert_over_seeds(row, "best", &bests);
    }
    // budgets: quarters of the configured steps; each seed's last evaluation at or before one
    let rows = csv(&out.join("returns_at_budgets.csv"));
    let prb: Vec<_> = rows.iter().filter(|r| r["env"] == "push-r-bump" && r["algo"] == "rsac").collect();
    assert_eq!(prb.iter().map(|r| r["budget"].as_str()).collect::<Vec<_>>(), ["75", "150", "225", "300"]);
    assert_eq!(prb[0]["seeds_reached"], "0", "no evaluation before step 75");
    let seeds = &evals[&("push-r-bump".into(), "rsac".into())];
    let at = |b: u64| -> Vec<f64> { seeds.iter().map(|s| s.iter().rfind(|e| e.0 <= b).unwrap().1).collect() };
    let as_row = |r: &BTreeMap<String, String>| -> BTreeMap<String, String> {
        ["mean", "min", "max"].iter().map(|k| (format!("v_{k}"), r[*k].clone())).collect()
    };
    assert_over_seeds(&as_row(prb[1]), "v", &at(150));
    assert_over_seeds(&as_row(prb[3]), "v", &at(300));
    // scores against full-state SAC: pendulum-p's RSAC and pendulum-v's GRU run against SAC on
    // pendulum (no row for SAC itself, for push-r-bump, or for watermaze without watermaze-mdp),
    // each measure against the same measure of SAC's seeds, random actions at 0
    let rows = csv(&out.join("scores.csv"));
    let got: Vec<(&str, &str)> = rows.iter().map(|r| (r["env"].as_str(), r["label"].as_str())).collect();
    assert_eq!(got, [("pendulum-p", "rsac"), ("pendulum-v", "rsac-gru")]);
    let random = rocp_envs::random_return("pendulum", report::stats::RANDOM_EPISODES).unwrap();
    let sac = &evals[&("pendulum".into(), "sac".into())];
    let three = |ev: &[(u64, f64)]| -> [f64; 3] {
        let v: Vec<f64> = ev.iter().map(|e| e.1).collect();
        let tail = &v[v.len().saturating_sub(10)..];
        [
            *v.last().unwrap(),
            v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            tail.iter().sum::<f64>() / tail.len() as f64,
        ]
    };
    for row in &rows {
        let env = row["env"].as_str();
        let ev = &evals[&(env.to_string(), "rsac".into())][0];
        assert_eq!(num(row, "step"), ev.last().unwrap().0 as f64);
        assert_eq!(num(row, "random"), random);
        let mine = three(ev);
        let theirs: Vec<f64> =
            (0..3).map(|i| sac.iter().map(|s| three(s)[i]).sum::<f64>() / sac.len() as f64).collect();
        // these untrained SACs may be worse than random: then there is no scale, and no score
        let scaled = theirs.iter().all(|&r| r > random);
        for (i, m) in ["final", "best", "last10"].iter().enumerate() {
            assert_eq!(num(row, m), mine[i], "{env} {m}");
            assert!((num(row, &format!("reference_{m}")) - theirs[i]).abs() < 1e-9 * theirs[i].abs(), "{row:?}");
            let score = &row[&format!("{m}_score")];
            if scaled {
                let want = 100.0 * (mine[i] - random) / (theirs[i] - random);
                assert!((num(row, &format!("{m}_score")) - want).abs() < 1e-9 * want.abs().max(1.0), "{row:?}");
            } else {
                assert_eq!(score, "", "{env} {m}: {row:?}");
            }
        }
    }
    // cost: ms per update from /perf, one row per experiment
    assert_eq!(csv(&out.join("cost.csv")).len(), 6);
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("# Against full-state SAC") && md.contains("| pendulum-p | rsac | sac on pendulum |"), "{md}");
    assert!(md.contains("| push-r-bump | rsac-share | 0, 1 | 300 |"), "{md}");
    // the recordings' table: push-r-bump's success per case as `eval` counted it (the same
    // seed replays the same 8 episodes), watermaze with no success column
    let e = eval_checkpoint(&CpuBackend::<f32>::new(), &root.join("push-r-bump/rsac/seed-0"), 8, 0, None).unwrap();
    let by_case: Vec<String> = e.success_by_case().iter().map(|(c, k, n)| format!("{c}: {k}/{n}")).collect();
    let mean = e.returns.iter().sum::<f64>() / 8.0;
    let rate = e.successes.unwrap() as f64 / 8.0;
    let want =
        format!("| push-r-bump | rsac | 0 | eval.mcap | 300 | 8 | {mean:.3} | {rate:.2} | {} |", by_case.join(", "));
    assert!(md.contains(&want), "{want} not in {md}");
    assert_eq!(by_case.len(), 3, "all three cases in 8 episodes");
    assert!(md.contains("| watermaze | rsac | 0 | eval-record.mcap | 400 | 2 |") && md.contains("| - | - |\n"), "{md}");
}

#[test]
fn killed_run_and_unreadable_file_still_report() {
    let root = runs();
    let base = tmp("killed");
    // a finished run, copied, with its metrics file cut off as a SIGKILL would leave it
    let src = root.join("push-r-bump/rsac/seed-1");
    let killed = base.join("rsac-killed");
    std::fs::create_dir_all(&killed).unwrap();
    std::fs::copy(src.join("config.toml"), killed.join("config.toml")).unwrap();
    // (the summary section at the end is large: cut into the data, keeping some evaluations)
    let bytes = std::fs::read(src.join("metrics.mcap")).unwrap();
    let cut = (1..20)
        .rev()
        .map(|k| bytes.len() * k / 20)
        .find(|&n| {
            std::fs::write(killed.join("metrics.mcap"), &bytes[..n]).unwrap();
            let (msgs, _) = metrics::read(&killed.join("metrics.mcap")).unwrap();
            let last = msgs.iter().filter_map(|m| m.get("step")).fold(0.0, f64::max);
            last < 300.0 && msgs.iter().any(|m| m.topic == "/eval")
        })
        .expect("a cut that keeps some evaluations but not the last");
    std::fs::write(killed.join("metrics.mcap"), &bytes[..cut]).unwrap();
    let (msgs, complete) = metrics::read(&killed.join("metrics.mcap")).unwrap();
    assert!(!complete);
    let evals: Vec<f64> =
        msgs.iter().filter(|m| m.topic == "/eval").filter_map(|m| m.get("eval_return_mean")).collect();
    let last_step = msgs.iter().filter_map(|m| m.get("step")).fold(0.0, f64::max) as u64;
    // its sibling seed, whole
    let whole = base.join("rsac-whole");
    std::fs::create_dir_all(&whole).unwrap();
    std::fs::copy(root.join("push-r-bump/rsac/seed-0/metrics.mcap"), whole.join("metrics.mcap")).unwrap();
    // and a file that is no MCAP at all
    let junk = base.join("junk");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("metrics.mcap"), b"not an mcap file").unwrap();

    let out = tmp("killed-out");
    // a glob pattern, as a shell that does not expand it passes it on
    let pattern = format!("{}/rsac-*", base.display());
    let r = report::report(&[pattern, junk.display().to_string()], &Options::new(&out)).unwrap();
    assert_eq!(r.runs, 2);
    assert_eq!(r.warnings.len(), 1, "{:?}", r.warnings);
    assert!(r.warnings[0].contains(&junk.join("metrics.mcap").display().to_string()), "{:?}", r.warnings);

    let rows = csv(&out.join("returns.csv"));
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0]["partial"], "true");
    assert_eq!(rows[0]["steps_reached"], last_step.to_string());
    let whole_final = metrics::read(&whole.join("metrics.mcap"))
        .unwrap()
        .0
        .iter()
        .rfind(|m| m.topic == "/eval")
        .unwrap()
        .get("eval_return_mean")
        .unwrap();
    assert_over_seeds(&rows[0], "final", &[*evals.last().unwrap(), whole_final]);
    // the figure says how far the killed seed got
    let svg = check_svg(&out.join("curves_push-r-bump.svg"));
    assert!(svg.contains(&format!("records end at step {last_step} of 300 (file cut off")), "note missing");
    assert!(svg.contains("the curve rests on 1 of 2 seeds"), "thinning note missing");
    check_png(&out.join("curves_push-r-bump.png"));
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(html.contains("not an mcap file") || html.contains("junk"), "warning on the page");

    // nothing to report is an error that names the input
    let empty = tmp("empty");
    let e = report::report(&[empty.display().to_string()], &Options::new(tmp("empty-out"))).unwrap_err();
    assert!(e.to_string().contains(&empty.display().to_string()), "{e}");
}

/// Copy the directory `from` (files and subfolders) to `to`.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dest);
        } else {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

#[test]
fn final_evaluations_are_tabulated_per_seed() {
    let root = runs();
    let base = tmp("final-eval");
    let be = CpuBackend::<f32>::new();
    // push-r-bump RSAC's two seeds, each with a saved evaluation of 6 episodes
    let mut saved = Vec::new();
    for seed in 0..2 {
        let d = base.join(format!("push-r-bump/rsac/seed-{seed}"));
        copy_dir(&root.join(format!("push-r-bump/rsac/seed-{seed}")), &d);
        let e = eval_checkpoint(&be, &d, 6, 3, None).unwrap();
        let s = e.to_saved(&be, &d, 3).unwrap();
        s.save(&d).unwrap();
        saved.push(s);
    }
    // RSAC on pendulum-p, whose returns are not all zero as an untrained push-r-bump's are
    let d = base.join("pendulum-p/rsac/seed-0");
    copy_dir(&root.join("pendulum-p/rsac/seed-0"), &d);
    let pend = eval_checkpoint(&be, &d, 4, 3, None).unwrap().to_saved(&be, &d, 3).unwrap();
    pend.save(&d).unwrap();
    assert!(pend.returns.iter().all(|r| *r < 0.0) && pend.successes().is_none());
    // RSAC-Share's seed 0 holds seed 1's file (copied in by mistake), its seed 1 a cut-off one
    let share = base.join("push-r-bump/rsac-share");
    for seed in 0..2 {
        copy_dir(&root.join(format!("push-r-bump/rsac-share/seed-{seed}")), &share.join(format!("seed-{seed}")));
    }
    let wrong = share.join("seed-0").join(SAVED_EVAL_FILE);
    std::fs::copy(base.join("push-r-bump/rsac/seed-1").join(SAVED_EVAL_FILE), &wrong).unwrap();
    let cut = share.join("seed-1").join(SAVED_EVAL_FILE);
    std::fs::write(&cut, b"{\"env\": \"push-r-bump\", \"returns\": [").unwrap();

    let out = tmp("final-eval-out");
    let r = report::report(&[base.display().to_string()], &Options::new(&out)).unwrap();
    assert_eq!((r.runs, r.experiments), (5, 3));
    assert_eq!(r.warnings.len(), 2, "{:?}", r.warnings);
    assert!(r
        .warnings
        .iter()
        .any(|w| w.contains(&wrong.display().to_string()) && w.contains("rsac on push-r-bump seed 1")));
    assert!(r.warnings.iter().any(|w| w.contains(&cut.display().to_string())));

    // one line per seed with a good file, the numbers of its episodes and of its training records
    let rows = csv(&out.join("final_eval.csv"));
    assert_eq!(rows.len(), 3, "{rows:?}");
    let p = &rows[0];
    assert_eq!((p["env"].as_str(), num(p, "episodes"), num(p, "return_mean")), ("pendulum-p", 4.0, pend.mean_return()));
    assert_eq!((p["successes"].as_str(), p["success_rate"].as_str()), ("", ""));
    let fmt = report::stats::fmt_num;
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    let m = fmt(pend.mean_return());
    assert!(md.contains(&format!("| pendulum-p | rsac | 0 | 400 | 4 | {m} [{m}, {m}] | {m} |")), "{md}");
    for (row, s) in rows[1..].iter().zip(&saved) {
        assert_eq!((row["label"].as_str(), num(row, "seed")), ("rsac", s.run_seed as f64));
        assert_eq!((num(row, "checkpoint_step"), num(row, "budget"), num(row, "episodes")), (300.0, 300.0, 6.0));
        assert_eq!(num(row, "return_mean"), s.mean_return());
        let max = s.returns.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(num(row, "return_max"), max);
        let k = s.successes().unwrap();
        assert_eq!((num(row, "successes"), num(row, "success_rate")), (k as f64, k as f64 / 6.0));
        let metrics = base.join(format!("push-r-bump/rsac/seed-{}/metrics.mcap", s.run_seed));
        let (msgs, _) = metrics::read(&metrics).unwrap();
        let last = msgs.iter().rfind(|m| m.topic == "/eval").unwrap();
        let last = (last.get("step").unwrap(), last.get("eval_return_mean").unwrap());
        assert_eq!((num(row, "last_training_eval_step"), num(row, "last_training_eval_return")), last);
        assert_eq!(num(row, "eval_seed"), 3.0);
    }
    // the experiment's row: seeds' means, their mean, success over all 12 episodes, per case
    assert!(md.contains("# The final actor over many episodes"), "{md}");
    let means: Vec<f64> = saved.iter().map(|s| s.mean_return()).collect();
    let k: usize = saved.iter().map(|s| s.successes().unwrap()).sum();
    let mut cases = BTreeMap::<i64, (usize, usize)>::new();
    for s in &saved {
        for (c, k, n) in s.success_by_case() {
            let e = cases.entry(c).or_default();
            e.0 += k;
            e.1 += n;
        }
    }
    let cases: Vec<String> = cases.iter().map(|(c, (k, n))| format!("{c}: {k}/{n}")).collect();
    let want = format!(
        "| push-r-bump | rsac | 0 / 1 | 300 | 6 | {} [{}, {}] | {} / {} |",
        fmt((means[0] + means[1]) / 2.0),
        fmt(means[0].min(means[1])),
        fmt(means[0].max(means[1])),
        fmt(means[0]),
        fmt(means[1])
    );
    assert!(md.contains(&want), "{want} not in {md}");
    assert!(md.contains(&format!("| {:.2} ({}) |", k as f64 / 12.0, cases.join(", "))), "{md}");
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(html.contains("<h3>The final actor over many episodes</h3>") && html.contains("final_eval.csv"));
}

#[test]
fn pca_recovers_a_plane_in_many_dimensions() {
    // states on a 2-D plane (two orthonormal directions of a 12-D space, ellipse-shaped with
    // variances 9 and 1) plus a little noise along a third direction
    let d = 12;
    let mut u = vec![0.0; d];
    let mut v = vec![0.0; d];
    let mut w = vec![0.0; d];
    for i in 0..d {
        u[i] = ((i as f64 + 1.0) * 0.7).sin();
        v[i] = ((i as f64 + 1.0) * 1.9).cos();
        w[i] = (i as f64 * 0.37 + 0.2).sin() * (i % 3) as f64;
    }
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let normalize = |a: &mut Vec<f64>| {
        let n = dot(a, a).sqrt();
        a.iter_mut().for_each(|x| *x /= n);
    };
    // Gram-Schmidt: u, v, w orthonormal
    normalize(&mut u);
    let p = dot(&v, &u);
    v.iter_mut().zip(&u).for_each(|(x, y)| *x -= p * y);
    normalize(&mut v);
    for b in [&u, &v] {
        let p = dot(&w, b);
        w.iter_mut().zip(b).for_each(|(x, y)| *x -= p * y);
    }
    normalize(&mut w);
    let offset: Vec<f64> = (0..d).map(|i| i as f64 * 0.1 - 0.4).collect();
    let data: Vec<Vec<f64>> = (0..400)
        .map(|k| {
            let t = k as f64 * 0.05;
            let (a, b, c) = (3.0 * t.cos(), t.sin(), 0.01 * (k as f64 * 7.3).sin());
            (0..d).map(|i| offset[i] + a * u[i] + b * v[i] + c * w[i]).collect()
        })
        .collect();
    let pca = Pca::fit(&data, 3);
    // the two leading components are the plane's directions (up to sign), in order of variance
    assert!(dot(&pca.components[0], &u).abs() > 0.9999, "{}", dot(&pca.components[0], &u));
    assert!(dot(&pca.components[1], &v).abs() > 0.9999, "{}", dot(&pca.components[1], &v));
    assert!(pca.explained[0] + pca.explained[1] > 0.9999, "{:?}", pca.explained);
    assert!((pca.variances[0] / pca.variances[1] - 9.0).abs() < 0.5, "{:?}", pca.variances);
    assert!(pca.explained[2] < 1e-4);
    for (i, m) in pca.mean.iter().enumerate() {
        let direct = data.iter().map(|x| x[i]).sum::<f64>() / data.len() as f64;
        assert!((m - direct).abs() < 1e-12, "mean {i}: {m} vs {direct}");
    }
    // projecting and mapping back through two components reproduces the states
    for x in data.iter().step_by(37) {
        let z = pca.project(x);
        for (i, xi) in x.iter().enumerate() {
            let back = pca.mean[i] + z[0] * pca.components[0][i] + z[1] * pca.components[1][i];
            assert!((back - xi).abs() < 0.02, "{back} vs {xi}");
        }
    }
}
