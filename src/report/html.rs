//! `index.html`: one static page showing every figure (PNG, linked to its SVG) and table. It is
//! well-formed XML as well as HTML, so tests can parse it.

use std::fmt::Write;

use super::final_eval::{self, FinalEvalRow};
use super::runs::Run;
use super::stats::{fmt_over, scores_intro, CostRow, ReturnRow, ScoreRow, SCORE_COLUMNS};

pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// A figure on the page: its file stem (with `.png` and `.svg` beside the page) and a caption.
pub struct Entry {
    pub stem: String,
    pub caption: String,
}

pub struct Section {
    pub title: String,
    pub intro: String,
    pub entries: Vec<Entry>,
}

pub struct Page<'a> {
    pub runs: &'a [Run],
    pub warnings: &'a [String],
    pub returns: &'a [ReturnRow],
    pub scores: &'a [ScoreRow],
    pub final_evals: &'a [FinalEvalRow],
    pub cost: &'a [CostRow],
    pub sections: Vec<Section>,
    pub tables: Vec<(&'a str, &'a str)>,
}

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:1600px;color:#222}\
h2{border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:2em}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}\
th{background:#f3f3f3}figure{display:inline-block;margin:0 1em 1.5em 0;vertical-align:top}\
figure img{max-width:760px;border:1px solid #ddd}figcaption{max-width:760px;font-size:90%}\
.warn{color:#a02010}.note{color:#666}";

/// A titled table with a note above it.
fn table(title: &str, note: &str, columns: &[&str], rows: impl Iterator<Item = Vec<String>>) -> String {
    let mut s = format!("<h3>{}</h3>\n<p class=\"note\">{}</p>\n<table>\n<tr>", esc(title), esc(note));
    for c in columns {
        let _ = write!(s, "<th>{}</th>", esc(c));
    }
    s += "</tr>\n";
    for r in rows {
        s += "<tr>";
        for c in r {
            let _ = write!(s, "<td>{}</td>", esc(&c));
        }
        s += "</tr>\n";
    }
    s + "</table>\n"
}

pub fn render(p: &Page) -> String {
    let mut s = String::new();
    s += "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\"/>\n<title>rocp-gpu report</title>\n";
    let _ = writeln!(s, "<style>{STYLE}</style>\n</head>\n<body>");
    let _ = writeln!(s, "<h1>rocp-gpu report</h1>\n<p>{} runs. Each figure links to its SVG.</p>", p.runs.len());
    if !p.warnings.is_empty() {
        s += "<h2>Warnings</h2>\n<ul>\n";
        for w in p.warnings {
            let _ = writeln!(s, "<li class=\"warn\">{}</li>", esc(w));
        }
        s += "</ul>\n";
    }
    // contents
    s += "<ul>\n<li><a href=\"#runs\">Runs</a></li>\n<li><a href=\"#tables\">Tables</a></li>\n";
    for (i, sec) in p.sections.iter().enumerate() {
        let _ = writeln!(s, "<li><a href=\"#sec{i}\">{}</a> ({})</li>", esc(&sec.title), sec.entries.len());
    }
    s += "</ul>\n";

    s += "<h2 id=\"runs\">Runs</h2>\n<table>\n<tr><th>env</th><th>algorithm</th><th>seed</th><th>steps</th><th>status</th><th>device</th><th>directory</th></tr>\n";
    for r in p.runs {
        let status = r.shortfall().unwrap_or_else(|| "complete".into());
        let _ = writeln!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&r.env),
            esc(&r.algo),
            r.seed,
            r.last_step(),
            r.budget.map(|b| format!(" / {b}")).unwrap_or_default(),
            esc(&status),
            esc(&r.device),
            esc(&r.dir.display().to_string())
        );
    }
    s += "</table>\n";

    s += "<h2 id=\"tables\">Tables</h2>\n<p>Evaluation return per experiment: mean [min, max] over seeds of each seed's last (final) and best evaluation. * marks a seed whose records stop short.";
    for (name, desc) in &p.tables {
        let _ = write!(s, " <a href=\"{}\">{}</a>", esc(name), esc(desc));
    }
    s += "</p>\n<table>\n<tr><th>env</th><th>algorithm</th><th>seeds</th><th>steps</th><th>final</th><th>best</th></tr>\n";
    for r in p.returns {
        let seeds: Vec<String> = r.seeds.iter().map(|s| s.to_string()).collect();
        let _ = writeln!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}{}</td><td>{}</td><td>{}</td></tr>",
            esc(&r.env),
            esc(&r.label),
            seeds.join(", "),
            r.min_step,
            if r.partial { "*" } else { "" },
            esc(&fmt_over(&r.final_)),
            esc(&fmt_over(&r.best))
        );
    }
    s += "</table>\n";
    if !p.scores.is_empty() {
        let cells = p.scores.iter().map(|r| r.cells().to_vec());
        s += &table("Against full-state SAC", &scores_intro(), &SCORE_COLUMNS, cells);
    }
    if !p.final_evals.is_empty() {
        let cells = p.final_evals.iter().map(|r| r.cells().to_vec());
        s += &table(final_eval::TITLE, final_eval::intro(), &final_eval::COLUMNS, cells);
    }
    s += "<table>\n<tr><th>env</th><th>algorithm</th><th>ms per update</th><th>s per 1000 steps</th><th>device</th></tr>\n";
    for c in p.cost {
        let _ = writeln!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&c.env),
            esc(&c.label),
            esc(&fmt_over(&c.ms_per_update)),
            esc(&fmt_over(&c.s_per_1000_steps)),
            esc(&c.devices.join("; "))
        );
    }
    s += "</table>\n";

    for (i, sec) in p.sections.iter().enumerate() {
        let _ = writeln!(s, "<h2 id=\"sec{i}\">{}</h2>", esc(&sec.title));
        if !sec.intro.is_empty() {
            let _ = writeln!(s, "<p class=\"note\">{}</p>", esc(&sec.intro));
        }
        if sec.entries.is_empty() {
            s += "<p class=\"note\">nothing to show: no such data in these runs</p>\n";
        }
        for e in &sec.entries {
            let _ = writeln!(
                s,
                "<figure><a href=\"{0}.svg\"><img src=\"{0}.png\" alt=\"{1}\"/></a><figcaption>{1}</figcaption></figure>",
                esc(&e.stem),
                esc(&e.caption)
            );
        }
    }
    s += "</body>\n</html>\n";
    s
}
