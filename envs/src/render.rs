//! Pictures of episodes (`rocp-gpu envs render`): SVG or PNG by the output's extension.
//!
//! PNG text is drawn with ab_glyph from the DejaVu Sans font embedded in the binary (the `dejavu`
//! crate), so no system font is needed at run time. SVG text is left to the viewer's fonts.

use crate::bumps::{self, BUMP_BLOCK_H, BUMP_R, Y_LIMIT, Z_PIVOT};
use crate::policy::{random_policy, run_episode, scripted_policy, EpisodeRecord};
use crate::reacher::{fingertip, LINK1};
use crate::watermaze::{PLATFORM_RADIUS, WORLD_RADIUS};
use crate::{make, pendulum::angle_normalize, spec_of, EnvError};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::error::Error;
use std::path::{Path, PathBuf};
use std::sync::Once;

/// What [`render_episode`] drew.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderSummary {
    pub id: String,
    pub policy: String,
    pub seed: u64,
    pub steps: usize,
    pub episode_return: f64,
    /// push-r-bump: whether the episode succeeded.
    pub success: Option<bool>,
    pub out: PathBuf,
}

const SIZE: (u32, u32) = (1200, 800);
/// The font family every picture uses (registered by [`register_fonts`]).
pub const FONT: &str = "sans-serif";

type DrawResult = Result<(), Box<dyn Error>>;

/// Register the embedded DejaVu Sans under [`FONT`] (once per process). Call before drawing text
/// with plotters: PNG text and the label layout of both backends go through it.
pub fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font is known-good: a failure here is a build problem, reported at draw.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

/// Run one episode of `policy` (`"random"` or `"scripted"`) on env `id` from seed `seed` and draw
/// it to `out` (`.svg` or `.png`): pendulum/cartpole as angle, position, action and reward over
/// time; reacher as the arm and goal seen from above; watermaze as the arena, platform and path;
/// push-r-bump as a side view of the finger track, its deflection and the bumps.
pub fn render_episode(id: &str, policy: &str, seed: u64, out: &Path) -> Result<RenderSummary, EnvError> {
    let spec = spec_of(id)?;
    let mut pol = match policy {
        "random" => random_policy(spec.act_dim, seed),
        "scripted" => scripted_policy(id)?,
        other => return Err(EnvError::UnknownPolicy { name: other.to_string() }),
    };
    let ext = out.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    if !matches!(ext.as_deref(), Some("svg") | Some("png")) {
        return Err(EnvError::Render(format!("{}: the output file must end in .svg or .png", out.display())));
    }
    let mut env = make(id, seed)?;
    let rec = run_episode(env.as_mut(), pol.as_mut(), Some(seed))?;
    let mut title = format!(
        "{id}: {} policy ({}), seed {seed}: return {:.2} in {} steps",
        policy,
        pol.name(),
        rec.episode_return,
        rec.len()
    );
    if let Some(s) = rec.success {
        title.push_str(if s { ", success" } else { ", no success" });
    }
    if rec.terminated {
        title.push_str(" (terminated)");
    }
    render_record(id, &rec, &title, out)?;
    Ok(RenderSummary {
        id: id.to_string(),
        policy: policy.to_string(),
        seed,
        steps: rec.len(),
        episode_return: rec.episode_return,
        success: rec.success,
        out: out.to_path_buf(),
    })
}

/// Draw an already recorded episode of env `id` to `out` (`.svg` or `.png`) under `title`: the
/// pictures of [`render_episode`], for episodes that come from elsewhere (the trainer's evaluation
/// recordings). `rec` needs `states` and `obs` with one entry more than `actions`; watermaze
/// teleports are drawn where `infos[t].final_pos` is set.
pub fn render_record(id: &str, rec: &EpisodeRecord, title: &str, out: &Path) -> Result<(), EnvError> {
    spec_of(id)?;
    let ext = out.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    if rec.states.len() != rec.len() + 1 || rec.obs.len() != rec.len() + 1 || rec.infos.len() != rec.len() {
        return Err(EnvError::Render(format!(
            "{}: an episode record needs T+1 states and observations and T infos ({} actions, {} states, {} obs, {} infos)",
            out.display(),
            rec.len(),
            rec.states.len(),
            rec.obs.len(),
            rec.infos.len()
        )));
    }
    register_fonts();
    let res = match ext.as_deref() {
        Some("svg") => {
            let root = SVGBackend::new(out, SIZE).into_drawing_area();
            draw(&root, id, rec, title).and_then(|_| root.present().map_err(|e| e.into()))
        }
        Some("png") => {
            let root = BitMapBackend::new(out, SIZE).into_drawing_area();
            draw(&root, id, rec, title).and_then(|_| root.present().map_err(|e| e.into()))
        }
        _ => return Err(EnvError::Render(format!("{}: the output file must end in .svg or .png", out.display()))),
    };
    res.map_err(|e| EnvError::Render(format!("{}: {e}", out.display())))
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, id: &str, rec: &EpisodeRecord, title: &str) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let body = root.titled(title, (FONT, 22))?;
    if id.starts_with("pendulum") {
        draw_pendulum(&body, rec)
    } else if id.starts_with("cartpole") {
        draw_cartpole(&body, rec)
    } else if id.starts_with("reacher") {
        draw_reacher(&body, rec)
    } else if id.starts_with("watermaze") {
        draw_watermaze(&body, rec)
    } else {
        draw_bumps(&body, rec)
    }
}

// ---------------------------------------------------------------------------------------------
// Helpers.

/// Light-to-dark colour along an episode (t in [0, 1]).
pub fn time_color(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
    RGBColor(lerp(150.0, 10.0), lerp(200.0, 40.0), lerp(255.0, 120.0))
}

/// The padded range of the finite values (`pad` of the span on each side), at least `min_span`
/// wide; `(-1, 1)` when there are none.
pub fn range_of(vals: impl Iterator<Item = f64>, pad: f64, min_span: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals {
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    if hi - lo < min_span {
        let m = 0.5 * (lo + hi);
        lo = m - 0.5 * min_span;
        hi = m + 0.5 * min_span;
    }
    let p = (hi - lo) * pad;
    (lo - p, hi + p)
}

/// Compact tick label: at most 3 decimals, trailing zeros dropped, no "-0".
pub fn tick(v: &f64) -> String {
    let mut t = format!("{:.3}", v);
    if t.contains('.') {
        while t.ends_with('0') {
            t.pop();
        }
        if t.ends_with('.') {
            t.pop();
        }
    }
    if t == "-0" {
        t = "0".into();
    }
    t
}

struct Series<'a> {
    label: &'a str,
    ys: Vec<f64>,
    color: RGBColor,
}

/// Split a wrapped-angle series into runs without the ±π jumps (so no vertical lines).
fn wrapped_runs(xs: &[f64], ys: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
    for (i, (&x, &y)) in xs.iter().zip(ys).enumerate() {
        if i > 0 && (y - ys[i - 1]).abs() > std::f64::consts::PI {
            runs.push(Vec::new());
        }
        runs.last_mut().expect("non-empty").push((x, y));
    }
    runs
}

/// A chart in this module's style: `caption` on top, f64 axes over `x` and `y` with their
/// descriptions and `tick` labels, grid lines of grey `grid`; `margin` and the y labels' width
/// as the panel needs.
fn styled_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    caption: impl AsRef<str>,
    (margin, y_labels, grid): (u32, u32, u8),
    (x, x_desc): (std::ops::Range<f64>, &str),
    (y, y_desc): (std::ops::Range<f64>, &str),
) -> Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>, Box<dyn Error>>
where
    DB::ErrorType: 'static,
{
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 17))
        .margin(margin)
        .x_label_area_size(38)
        .y_label_area_size(y_labels)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .light_line_style(RGBColor(grid, grid, grid))
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .draw()?;
    Ok(chart)
}

/// A time-series panel: several series over a shared x, plus dashed horizontal guides.
#[allow(clippy::too_many_arguments)]
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    x_desc: &str,
    y_desc: &str,
    xs: &[f64],
    series: &[Series],
    guides: &[(f64, RGBColor)],
    y_range: Option<(f64, f64)>,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let (x0, x1) = range_of(xs.iter().cloned(), 0.0, 1e-9);
    // at least 0.02 tall: `tick` prints 3 decimals, so a flatter range would repeat its labels
    let (y0, y1) = y_range.unwrap_or_else(|| {
        range_of(series.iter().flat_map(|s| s.ys.iter().cloned()).chain(guides.iter().map(|g| g.0)), 0.08, 0.02)
    });
    let mut chart = styled_chart(area, caption, (8, 62, 235), (x0..x1, x_desc), (y0..y1, y_desc))?;
    for &(g, c) in guides {
        chart.draw_series(DashedLineSeries::new(vec![(x0, g), (x1, g)], 6, 4, c.stroke_width(1)))?;
    }
    // Wrapped angles are drawn in runs, without the vertical ±π jumps.
    let wrapped = caption.contains("(0 = upright)");
    for s in series {
        let c = s.color;
        if wrapped {
            for run in wrapped_runs(xs, &s.ys) {
                chart.draw_series(LineSeries::new(run, c.stroke_width(2)))?;
            }
            continue;
        }
        chart
            .draw_series(LineSeries::new(xs.iter().cloned().zip(s.ys.iter().cloned()), c.stroke_width(2)))?
            .label(s.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    if series.len() > 1 || !series.is_empty() && !series[0].label.is_empty() {
        chart
            .configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

const DARK_BLUE: RGBColor = RGBColor(31, 90, 180);
const ORANGE: RGBColor = RGBColor(230, 120, 20);
const DARK_GREEN: RGBColor = RGBColor(30, 140, 60);
const GREY: RGBColor = RGBColor(120, 120, 120);
const BUMP1: RGBColor = RGBColor(210, 50, 50);
const BUMP2: RGBColor = RGBColor(40, 90, 210);

// ---------------------------------------------------------------------------------------------
// Domains.

fn draw_pendulum<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rec: &EpisodeRecord) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let dt = crate::pendulum::DT;
    let ts: Vec<f64> = (0..rec.states.len()).map(|i| i as f64 * dt).collect();
    let ts_step: Vec<f64> = (0..rec.len()).map(|i| i as f64 * dt).collect();
    let cells = area.split_evenly((2, 2));
    panel(
        &cells[0],
        "pole angle, wrapped to ±π (0 = upright)",
        "t (s)",
        "θ (rad)",
        &ts,
        &[Series { label: "", ys: rec.states.iter().map(|s| angle_normalize(s[0])).collect(), color: DARK_BLUE }],
        &[(0.0, DARK_GREEN)],
        Some((-3.3, 3.3)),
    )?;
    panel(
        &cells[1],
        "angular velocity",
        "t (s)",
        "dθ/dt (rad/s)",
        &ts,
        &[Series { label: "", ys: rec.states.iter().map(|s| s[1]).collect(), color: ORANGE }],
        &[(0.0, GREY)],
        Some((-8.5, 8.5)),
    )?;
    panel(
        &cells[2],
        "torque",
        "t (s)",
        "u (N·m)",
        &ts_step,
        &[Series {
            label: "",
            ys: rec.actions.iter().map(|a| crate::pendulum::MAX_TORQUE * a[0].clamp(-1.0, 1.0)).collect(),
            color: DARK_GREEN,
        }],
        &[],
        Some((-2.2, 2.2)),
    )?;
    panel(
        &cells[3],
        "reward per step",
        "t (s)",
        "r",
        &ts_step,
        &[Series { label: "", ys: rec.rewards.clone(), color: BUMP1 }],
        &[(0.0, GREY)],
        Some((crate::pendulum::MIN_REWARD - 0.5, 0.5)),
    )
}

fn draw_cartpole<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rec: &EpisodeRecord) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let dt = crate::cartpole::DT * crate::cartpole::FRAME_SKIP as f64;
    let ts: Vec<f64> = (0..rec.states.len()).map(|i| i as f64 * dt).collect();
    let ts_step: Vec<f64> = (0..rec.len()).map(|i| i as f64 * dt).collect();
    let cells = area.split_evenly((2, 2));
    let lim = crate::cartpole::SLIDER_LIMIT;
    panel(
        &cells[0],
        "cart position (slider limit ±1.8 dashed)",
        "t (s)",
        "x (m)",
        &ts,
        &[Series { label: "", ys: rec.states.iter().map(|s| s[0]).collect(), color: DARK_BLUE }],
        &[(lim, BUMP1), (-lim, BUMP1), (0.0, GREY)],
        Some((-2.1, 2.1)),
    )?;
    panel(
        &cells[1],
        "pole angle, wrapped to ±π (0 = upright)",
        "t (s)",
        "θ (rad)",
        &ts,
        &[Series { label: "", ys: rec.states.iter().map(|s| angle_normalize(s[1])).collect(), color: ORANGE }],
        &[(0.0, DARK_GREEN)],
        Some((-3.3, 3.3)),
    )?;
    panel(
        &cells[2],
        "action (force = 10u N)",
        "t (s)",
        "u",
        &ts_step,
        &[Series { label: "", ys: rec.actions.iter().map(|a| a[0].clamp(-1.0, 1.0)).collect(), color: DARK_GREEN }],
        &[(0.0, GREY)],
        Some((-1.1, 1.1)),
    )?;
    panel(
        &cells[3],
        "reward per step (sum of 5 physics steps)",
        "t (s)",
        "r",
        &ts_step,
        &[Series { label: "", ys: rec.rewards.clone(), color: BUMP1 }],
        &[],
        Some((-0.1, 5.2)),
    )
}

/// Split off a square on the left (for the top views).
fn square_left<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>) -> (DrawingArea<DB, Shift>, DrawingArea<DB, Shift>) {
    let (w, h) = area.dim_in_pixel();
    area.split_horizontally(h.min(w * 3 / 5))
}

fn circle_points(c: (f64, f64), r: f64, n: usize) -> Vec<(f64, f64)> {
    (0..=n)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect()
}

fn draw_reacher<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rec: &EpisodeRecord) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let (left, right) = square_left(area);
    let goal = (rec.states[0][4], rec.states[0][5]);
    let caption = "arm seen from above (darker = later)";
    let mut chart = styled_chart(&left, caption, (12, 50, 238), (-0.25..0.25, "x (m)"), (-0.25..0.25, "y (m)"))?;
    // Reach and goal disc.
    chart.draw_series(std::iter::once(PathElement::new(
        circle_points((0.0, 0.0), 0.21, 120),
        RGBColor(200, 200, 200).stroke_width(1),
    )))?;
    chart.draw_series(std::iter::once(Polygon::new(circle_points(goal, 0.009, 40), BUMP1.mix(0.8).filled())))?;
    let n = rec.states.len();
    let every = (n / 10).max(1);
    for (k, s) in rec.states.iter().enumerate() {
        if k % every != 0 && k != n - 1 {
            continue;
        }
        let c = time_color(k as f64 / (n - 1).max(1) as f64);
        let elbow = (LINK1 * s[0].cos(), LINK1 * s[0].sin());
        let tip = fingertip(s[0], s[1]);
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(0.0, 0.0), elbow, (tip[0], tip[1])],
            c.stroke_width(3),
        )))?;
    }
    let path: Vec<(f64, f64)> = rec
        .states
        .iter()
        .map(|s| {
            let t = fingertip(s[0], s[1]);
            (t[0], t[1])
        })
        .collect();
    chart
        .draw_series(std::iter::once(PathElement::new(path, ORANGE.stroke_width(2))))?
        .label("fingertip path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], ORANGE.stroke_width(2)));
    chart
        .draw_series(std::iter::once(Circle::new(goal, 6, BUMP1.filled())))?
        .label("goal")
        .legend(|(x, y)| Circle::new((x + 9, y), 5, BUMP1.filled()));
    chart.draw_series(std::iter::once(Circle::new((0.0, 0.0), 5, BLACK.filled())))?;
    chart
        .configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .draw()?;

    let cells = right.split_evenly((2, 1));
    let steps: Vec<f64> = (0..rec.states.len()).map(|i| i as f64).collect();
    let dist: Vec<f64> = rec
        .states
        .iter()
        .map(|s| {
            let t = fingertip(s[0], s[1]);
            ((t[0] - s[4]).powi(2) + (t[1] - s[5]).powi(2)).sqrt()
        })
        .collect();
    panel(
        &cells[0],
        "fingertip distance to the goal",
        "step",
        "distance (m)",
        &steps,
        &[Series { label: "", ys: dist, color: DARK_BLUE }],
        &[(0.0, GREY)],
        None,
    )?;
    let st: Vec<f64> = (0..rec.len()).map(|i| i as f64).collect();
    panel(
        &cells[1],
        "actions (torque = 200a)",
        "step",
        "a",
        &st,
        &[
            Series {
                label: "shoulder",
                ys: rec.actions.iter().map(|a| a[0].clamp(-1.0, 1.0)).collect(),
                color: DARK_GREEN,
            },
            Series { label: "elbow", ys: rec.actions.iter().map(|a| a[1].clamp(-1.0, 1.0)).collect(), color: ORANGE },
        ],
        &[(0.0, GREY)],
        Some((-1.1, 1.1)),
    )
}

fn draw_watermaze<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rec: &EpisodeRecord) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let (left, right) = square_left(area);
    let c = (rec.states[0][4], rec.states[0][5]);
    let caption = "arena, hidden platform and path (darker = later)";
    let mut chart = styled_chart(&left, caption, (12, 50, 240), (-1.05..1.05, "x"), (-1.05..1.05, "y"))?;
    chart.draw_series(std::iter::once(Polygon::new(
        circle_points((0.0, 0.0), WORLD_RADIUS, 200),
        RGBColor(225, 240, 255).filled(),
    )))?;
    chart.draw_series(std::iter::once(PathElement::new(
        circle_points((0.0, 0.0), WORLD_RADIUS, 200),
        DARK_BLUE.stroke_width(2),
    )))?;
    chart
        .draw_series(std::iter::once(Polygon::new(
            circle_points(c, PLATFORM_RADIUS, 100),
            DARK_GREEN.mix(0.35).filled(),
        )))?
        .label("platform")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], DARK_GREEN.mix(0.35).filled()));
    // Path: break at teleports (info.final_pos on the step that teleported).
    let n = rec.len().max(1);
    let mut teleports = Vec::new();
    for t in 0..rec.len() {
        let a = (rec.states[t][0], rec.states[t][1]);
        let b = match rec.infos[t].final_pos {
            Some(p) => {
                teleports.push((p[0], p[1]));
                (p[0], p[1])
            }
            None => (rec.states[t + 1][0], rec.states[t + 1][1]),
        };
        let col = time_color(t as f64 / n as f64);
        chart.draw_series(std::iter::once(PathElement::new(vec![a, b], col.stroke_width(2))))?;
    }
    chart
        .draw_series(teleports.iter().map(|&p| Cross::new(p, 6, BUMP1.stroke_width(2))))?
        .label("teleport to the centre")
        .legend(|(x, y)| Cross::new((x + 8, y), 5, BUMP1.stroke_width(2)));
    chart
        .draw_series(std::iter::once(Circle::new((0.0, 0.0), 5, BLACK.filled())))?
        .label("start")
        .legend(|(x, y)| Circle::new((x + 8, y), 4, BLACK.filled()));
    chart
        .configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;

    let cells = right.split_evenly((2, 1));
    let steps: Vec<f64> = (0..=rec.len()).map(|i| i as f64).collect();
    let mut cum = vec![0.0];
    for r in &rec.rewards {
        cum.push(cum.last().unwrap() + r);
    }
    panel(
        &cells[0],
        "return so far (1 per step on the platform)",
        "step",
        "return",
        &steps,
        &[Series { label: "", ys: cum, color: DARK_GREEN }],
        &[],
        None,
    )?;
    let dist: Vec<f64> = rec.states.iter().map(|s| ((s[0] - s[4]).powi(2) + (s[1] - s[5]).powi(2)).sqrt()).collect();
    panel(
        &cells[1],
        "distance to the platform centre (radius dashed)",
        "step",
        "distance",
        &steps,
        &[Series { label: "", ys: dist, color: DARK_BLUE }],
        &[(PLATFORM_RADIUS, DARK_GREEN)],
        Some((0.0, 1.8)),
    )
}

fn bump_outline(b: f64) -> Vec<(f64, f64)> {
    let mut pts = vec![(b - BUMP_R, 0.0), (b - BUMP_R, BUMP_BLOCK_H)];
    for k in 1..24 {
        let a = std::f64::consts::PI * (1.0 - k as f64 / 24.0);
        pts.push((b + BUMP_R * a.cos(), BUMP_BLOCK_H + BUMP_R * a.sin()));
    }
    pts.push((b + BUMP_R, BUMP_BLOCK_H));
    pts.push((b + BUMP_R, 0.0));
    pts
}

fn draw_bumps<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, rec: &EpisodeRecord) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let (top, bottom) = area.split_vertically(area.dim_in_pixel().1 * 11 / 20);
    let s0 = &rec.states[0];
    let sl = rec.states.last().expect("at least the reset state");
    let caption = format!(
        "side view, case {}: finger at the end of each move (darker = later), bumps at start (grey) and end",
        s0[6]
    );
    let mut chart = styled_chart(&top, caption, (10, 55, 240), (-0.42..0.42, "y (m)"), (-0.01..0.19, "z (m)"))?;
    chart.draw_series(std::iter::once(Rectangle::new(
        [(-0.42, -0.01), (0.42, 0.0)],
        RGBColor(200, 190, 170).filled(),
    )))?;
    for lim in [-Y_LIMIT, Y_LIMIT] {
        chart.draw_series(DashedLineSeries::new(vec![(lim, -0.01), (lim, 0.19)], 6, 4, BUMP1.stroke_width(1)))?;
    }
    chart.draw_series(DashedLineSeries::new(vec![(-0.42, Z_PIVOT), (0.42, Z_PIVOT)], 4, 4, GREY.stroke_width(1)))?;
    for (i, col) in [(0usize, BUMP1), (1, BUMP2)] {
        chart.draw_series(std::iter::once(Polygon::new(
            bump_outline(s0[2 + i]),
            RGBColor(200, 200, 200).mix(0.7).filled(),
        )))?;
        chart
            .draw_series(std::iter::once(Polygon::new(bump_outline(sl[2 + i]), col.mix(0.75).filled())))?
            .label(if i == 0 { "bump 1 (left)" } else { "bump 2 (right)" })
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], col.mix(0.75).filled()));
    }
    let n = rec.states.len();
    let mut tips = Vec::with_capacity(n);
    for (k, s) in rec.states.iter().enumerate() {
        let (p, t) = bumps::finger(s[0], s[1]);
        tips.push((t[0], t[1]));
        let c = time_color(k as f64 / (n - 1).max(1) as f64);
        chart.draw_series(std::iter::once(PathElement::new(vec![(p[0], p[1]), (t[0], t[1])], c.stroke_width(2))))?;
    }
    chart
        .draw_series(tips.iter().map(|&p| Circle::new(p, 3, ORANGE.filled())))?
        .label("fingertip after each move")
        .legend(|(x, y)| Circle::new((x + 8, y), 3, ORANGE.filled()));
    chart
        .configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()?;

    let cells = bottom.split_evenly((1, 3));
    let steps: Vec<f64> = (0..n).map(|i| i as f64).collect();
    panel(
        &cells[0],
        "fingertip y and bumps",
        "step",
        "y (m)",
        &steps,
        &[
            Series { label: "tip", ys: rec.obs.iter().map(|o| o[0]).collect(), color: ORANGE },
            Series { label: "bump 1", ys: rec.states.iter().map(|s| s[2]).collect(), color: BUMP1 },
            Series { label: "bump 2", ys: rec.states.iter().map(|s| s[3]).collect(), color: BUMP2 },
        ],
        &[],
        Some((-0.42, 0.42)),
    )?;
    panel(
        &cells[1],
        "observed deflection θ",
        "step",
        "θ (rad)",
        &steps,
        &[Series { label: "", ys: rec.obs.iter().map(|o| o[1]).collect(), color: DARK_BLUE }],
        &[(0.0, GREY)],
        None,
    )?;
    // Step plot: move k (from state k to k+1) holds stiffness k.
    let mut st = Vec::new();
    let mut sv = Vec::new();
    for (k, a) in rec.actions.iter().enumerate() {
        let v = bumps::stiffness(a[1].clamp(-1.0, 1.0));
        st.extend([k as f64, (k + 1) as f64]);
        sv.extend([v, v]);
    }
    panel(
        &cells[2],
        "finger stiffness per move (yield at 0.0274)",
        "step",
        "N·m",
        &st,
        &[Series { label: "", ys: sv, color: DARK_GREEN }],
        &[(bumps::YIELD_TORQUE, BUMP1)],
        Some((0.0, 0.05)),
    )
}
