//! The report's figures, each written as SVG and PNG from one drawing routine (plotters, with
//! envs' embedded font so PNG text needs no system fonts).

use std::error::Error;
use std::path::{Path, PathBuf};

use anyhow::anyhow;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use rocp_envs::render::{range_of, register_fonts, tick, FONT};

use super::pca::Pca;
use super::stats::{CostRow, OverSeeds, Point};

pub type DrawResult = Result<(), Box<dyn Error>>;

/// A figure drawn the same way on either backend.
pub trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult
    where
        DB::ErrorType: 'static;
}

/// Write `fig` as `dir/name.svg` and `dir/name.png`; returns both paths.
pub fn save<F: Figure>(fig: &F, dir: &Path, name: &str) -> anyhow::Result<Vec<PathBuf>> {
    register_fonts();
    let size = fig.size();
    let svg = dir.join(format!("{name}.svg"));
    let png = dir.join(format!("{name}.png"));
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        fig.draw(&root)
            .and_then(|_| root.present().map_err(|e| e.into()))
            .map_err(|e| anyhow!("{}: {e}", svg.display()))?;
    }
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        fig.draw(&root)
            .and_then(|_| root.present().map_err(|e| e.into()))
            .map_err(|e| anyhow!("{}: {e}", png.display()))?;
    }
    Ok(vec![svg, png])
}

/// Colours that stay apart on white (matplotlib's tab10).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One colour per experiment label, the same in every figure of a report: the paper's
/// algorithms keep fixed colours, variants take the remaining ones in order.
pub struct Colors {
    labels: Vec<String>,
}

impl Colors {
    pub fn new(mut labels: Vec<String>) -> Colors {
        labels.sort();
        labels.dedup();
        Colors { labels }
    }

    pub fn of(&self, label: &str) -> RGBColor {
        const FIXED: [&str; 7] = ["rsac", "rtd3", "rdpg", "rsac-share", "sac", "td3", "ddpg"];
        if let Some(i) = FIXED.iter().position(|a| *a == label) {
            return PALETTE[i];
        }
        let others: Vec<&String> = self.labels.iter().filter(|l| !FIXED.contains(&l.as_str())).collect();
        let i = others.iter().position(|l| *l == label).unwrap_or(0);
        PALETTE[(FIXED.len() + i) % PALETTE.len()]
    }
}

/// Lighter shades of a colour for the seeds of one experiment.
pub fn shade(c: RGBColor, k: usize) -> RGBColor {
    let t = (0.3 * k as f64).min(0.7);
    let l = |x: u8| (x as f64 + (255.0 - x as f64) * t * 0.8).round() as u8;
    RGBColor(l(c.0), l(c.1), l(c.2))
}

const GREY: RGBColor = RGBColor(110, 110, 110);
const NOTE: RGBColor = RGBColor(170, 40, 20);

/// Draw `notes` (missing or partial data) at the bottom of `area`; returns the area above them.
fn with_notes<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    notes: &[String],
    size: u32,
) -> Result<DrawingArea<DB, Shift>, Box<dyn Error>>
where
    DB::ErrorType: 'static,
{
    if notes.is_empty() {
        return Ok(area.clone());
    }
    let line = size as i32 + 5;
    let h = area.dim_in_pixel().1 as i32;
    let (body, foot) = area.split_vertically(h - line * notes.len() as i32 - 6);
    let style = TextStyle::from((FONT, size).into_font()).color(&NOTE);
    for (i, n) in notes.iter().enumerate() {
        foot.draw_text(&format!("note: {n}"), &style, (12, 3 + line * i as i32))?;
    }
    Ok(body)
}

/// "no data" in the middle of an empty panel.
fn empty_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, caption: &str, why: &str) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let (w, h) = area.dim_in_pixel();
    let centred = Pos::new(HPos::Center, VPos::Top);
    area.draw_text(caption, &TextStyle::from((FONT, 17).into_font()).pos(centred), (w as i32 / 2, 10))?;
    let style = TextStyle::from((FONT, 15).into_font()).color(&GREY).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw_text(why, &style, (w as i32 / 2, h as i32 / 2))?;
    Ok(())
}

/// One experiment's curve in a panel.
pub struct CurveSet {
    pub label: String,
    pub color: RGBColor,
    pub points: Vec<Point>,
}

/// What the shaded band around the mean shows.
#[derive(Clone, Copy, PartialEq)]
pub enum Band {
    MinMax,
    Std,
}

/// A horizontal reference line (the full-state SAC result).
pub struct RefLine {
    pub label: String,
    pub value: f64,
    pub color: RGBColor,
}

/// One panel of curves against environment steps: the mean over seeds as a line, the band
/// (min–max or ± one std) shaded, markers where few points were logged.
#[allow(clippy::too_many_arguments)]
pub fn curve_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    y_desc: &str,
    sets: &[CurveSet],
    band: Band,
    refs: &[RefLine],
    y_range: Option<(f64, f64)>,
    font: u32,
    empty: Option<&str>,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    if sets.iter().all(|s| s.points.is_empty()) {
        return empty_panel(area, caption, empty.unwrap_or("no data logged"));
    }
    let lo_hi = |p: &Point| match band {
        Band::MinMax => (p.min, p.max),
        Band::Std => (p.mean - p.std, p.mean + p.std),
    };
    let xmax = sets.iter().flat_map(|s| &s.points).map(|p| p.step).max().unwrap_or(1).max(1) as f64;
    let (y0, y1) = y_range.unwrap_or_else(|| {
        let vals = || {
            sets.iter()
                .flat_map(|s| s.points.iter().flat_map(|p| [lo_hi(p).0, lo_hi(p).1]))
                .chain(refs.iter().map(|r| r.value))
        };
        // a flat curve still gets an axis with distinct labels: at least 2% of its magnitude
        let big = vals().filter(|v| v.is_finite()).fold(0.0f64, |a, v| a.max(v.abs()));
        range_of(vals(), 0.08, if big > 0.0 { 0.02 * big } else { 1.0 })
    });
    let y_fmt = fine_ticks(y1 - y0);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, font + 3))
        .margin(8)
        .x_label_area_size(font * 3)
        .y_label_area_size(font * 5)
        .build_cartesian_2d(0.0..xmax * 1.02, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(y_desc)
        .label_style((FONT, font - 1))
        .axis_desc_style((FONT, font))
        .light_line_style(RGBColor(235, 235, 235))
        .x_label_formatter(&|v| step_label(*v))
        .y_label_formatter(&y_fmt)
        .x_labels(6)
        .draw()?;
    for s in sets {
        let c = s.color;
        if s.points.len() > 1 {
            let mut poly: Vec<(f64, f64)> = s.points.iter().map(|p| (p.step as f64, lo_hi(p).1)).collect();
            poly.extend(s.points.iter().rev().map(|p| (p.step as f64, lo_hi(p).0)));
            chart.draw_series(std::iter::once(Polygon::new(poly, c.mix(0.18).filled())))?;
        }
        let line: Vec<(f64, f64)> = s.points.iter().map(|p| (p.step as f64, p.mean)).collect();
        chart
            .draw_series(LineSeries::new(line.clone(), c.stroke_width(2)))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
        if s.points.len() <= 30 {
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
            // a single point has no band to shade: show its spread as an error bar
            if s.points.len() == 1 {
                let p = s.points[0];
                let (lo, hi) = lo_hi(&p);
                chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                    p.step as f64,
                    lo,
                    p.mean,
                    hi,
                    c.filled(),
                    8,
                )))?;
            }
        }
    }
    for r in refs {
        let c = r.color;
        chart
            .draw_series(DashedLineSeries::new(vec![(0.0, r.value), (xmax * 1.02, r.value)], 8, 5, c.stroke_width(2)))?
            .label(r.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    // the legend goes in the right-hand corner the curves' last third leaves free
    let late: Vec<f64> =
        sets.iter().flat_map(|s| &s.points).filter(|p| p.step as f64 > 0.67 * xmax).map(|p| p.mean).collect();
    let low = !late.is_empty() && late.iter().sum::<f64>() / (late.len() as f64) < 0.5 * (y0 + y1);
    chart
        .configure_series_labels()
        .label_font((FONT, font - 1))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .position(if low { SeriesLabelPosition::UpperRight } else { SeriesLabelPosition::LowerRight })
        .draw()?;
    Ok(())
}

/// Tick labels with as many decimals as an axis spanning `span` needs (envs' `tick` stops at
/// three, which prints small-valued axes, e.g. losses near 1e-4, as a column of zeros).
fn fine_ticks(span: f64) -> impl Fn(&f64) -> String {
    let dec = if span > 0.0 { (-(span / 10.0).log10()).ceil().clamp(0.0, 9.0) as usize } else { 3 };
    move |v: &f64| {
        let mut t = format!("{v:.dec$}");
        if t.contains('.') {
            t = t.trim_end_matches('0').trim_end_matches('.').to_string();
        }
        if t == "-0" {
            t = "0".into();
        }
        t
    }
}

/// `12k`, `1.5M`: steps on the x axis.
fn step_label(v: f64) -> String {
    if v.abs() >= 1e6 {
        format!("{}M", tick(&(v / 1e6)))
    } else if v.abs() >= 1e3 {
        format!("{}k", tick(&(v / 1e3)))
    } else {
        tick(&v)
    }
}

// ---------------------------------------------------------------------------------------------
// Figures.

/// One panel of a [`Curves`] figure.
pub struct Panel {
    pub caption: String,
    pub y_desc: String,
    pub sets: Vec<CurveSet>,
    pub refs: Vec<RefLine>,
    /// A fixed y range (success rates: 0 to 1), else fitted to the data.
    pub y_range: Option<(f64, f64)>,
    /// What the panel says when it has nothing to draw (default: no data logged).
    pub empty: Option<String>,
}

/// Curves against steps in a grid of panels (one per env, or one per statistic).
pub struct Curves {
    pub title: String,
    pub panels: Vec<Panel>,
    pub band: Band,
    pub cols: usize,
    pub panel_size: (u32, u32),
    pub notes: Vec<String>,
}

impl Curves {
    fn grid(&self) -> (usize, usize) {
        let cols = self.cols.clamp(1, self.panels.len().max(1));
        (self.panels.len().div_ceil(cols).max(1), cols)
    }
}

impl Figure for Curves {
    fn size(&self) -> (u32, u32) {
        let (r, c) = self.grid();
        // wide enough for the title and the notes when there are few panels (about 11 and 7
        // pixels per character at their font sizes)
        let chars = |s: &String| s.chars().count() as u32;
        let text = (11 * chars(&self.title)).max(self.notes.iter().map(|n| 7 * chars(n)).max().unwrap_or(0)) + 40;
        let w = (self.panel_size.0 * c as u32).max(text);
        (w, self.panel_size.1 * r as u32 + 40 + 19 * self.notes.len() as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let body = root.titled(&self.title, (FONT, 22))?;
        let body = with_notes(&body, &self.notes, 14)?;
        let (r, c) = self.grid();
        let cells = body.split_evenly((r, c));
        let font = if self.panel_size.0 < 700 { 13 } else { 15 };
        for (cell, p) in cells.iter().zip(&self.panels) {
            curve_panel(cell, &p.caption, &p.y_desc, &p.sets, self.band, &p.refs, p.y_range, font, p.empty.as_deref())?;
        }
        Ok(())
    }
}

/// Cost: ms per update and wall time per 1000 steps, one horizontal bar per experiment with the
/// min–max over seeds as an error bar and the device beside it.
pub struct Cost {
    pub rows: Vec<CostRow>,
    pub colors: Vec<RGBColor>,
    pub notes: Vec<String>,
}

impl Cost {
    /// The distinct devices of all rows, in order of appearance.
    fn devices(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for d in self.rows.iter().flat_map(|r| &r.devices) {
            if !out.contains(d) {
                out.push(d.clone());
            }
        }
        out
    }
}

impl Figure for Cost {
    fn size(&self) -> (u32, u32) {
        let lines = self.notes.len() + self.devices().len();
        (1500, 140 + 34 * self.rows.len().max(1) as u32 + 19 * lines as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let body = root.titled("Cost per algorithm (bars: mean over seeds, whiskers: min–max)", (FONT, 22))?;
        // device descriptions are long: one line each under the plot, tagged D1, D2, ... on
        // the bars' labels when there are several
        let devices = self.devices();
        let tag = |d: &String| format!("D{}", devices.iter().position(|x| x == d).unwrap_or(0) + 1);
        let mut notes: Vec<String> = if devices.len() == 1 {
            vec![format!("device: {}", devices[0])]
        } else {
            devices.iter().map(|d| format!("{}: {d}", tag(d))).collect()
        };
        notes.extend(self.notes.iter().cloned());
        let body = with_notes(&body, &notes, 14)?;
        let cells = body.split_evenly((1, 2));
        let labels: Vec<String> = self
            .rows
            .iter()
            .map(|r| {
                let mut l = format!("{} · {}", r.env, r.label);
                if devices.len() > 1 {
                    l += &format!(" [{}]", r.devices.iter().map(tag).collect::<Vec<_>>().join(", "));
                }
                l
            })
            .collect();
        type Get = fn(&CostRow) -> Option<OverSeeds>;
        let panels: [(&str, Get); 2] = [
            ("ms per gradient update", |r| r.ms_per_update),
            ("wall-clock s per 1000 env steps", |r| r.s_per_1000_steps),
        ];
        for (k, (cell, (desc, get))) in cells.iter().zip(panels).enumerate() {
            let vals: Vec<Option<OverSeeds>> = self.rows.iter().map(get).collect();
            if vals.iter().all(|v| v.is_none()) {
                empty_panel(cell, desc, "no update timings logged")?;
                continue;
            }
            let xmax = vals.iter().flatten().map(|v| v.max).fold(0.0, f64::max).max(1e-9) * 1.25;
            let n = self.rows.len();
            let mut chart = ChartBuilder::on(cell)
                .caption(desc, (FONT, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(if k == 0 { 260 } else { 10 })
                // integer ranges are inclusive: 0..n-1 gives one segment per row (a single row
                // takes two, or the axis has no extent)
                .build_cartesian_2d(0.0..xmax, (0..(n - 1).max(1)).into_segmented())?;
            let lab = labels.clone();
            chart
                .configure_mesh()
                .disable_y_mesh()
                .x_desc(desc)
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 15))
                .light_line_style(RGBColor(235, 235, 235))
                .x_label_formatter(&tick)
                .y_labels(n)
                .y_label_formatter(&move |v: &SegmentValue<usize>| match v {
                    SegmentValue::CenterOf(i) | SegmentValue::Exact(i) if k == 0 => {
                        lab.get(*i).cloned().unwrap_or_default()
                    }
                    _ => String::new(),
                })
                .draw()?;
            for (i, v) in vals.iter().enumerate() {
                let c = self.colors[i];
                let Some(v) = v else { continue };
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(0.0, SegmentValue::Exact(i)), (v.mean, SegmentValue::Exact(i + 1))],
                    c.mix(0.75).filled(),
                )))?;
                if v.n > 1 {
                    chart.draw_series(std::iter::once(ErrorBar::new_horizontal(
                        SegmentValue::CenterOf(i),
                        v.min,
                        v.mean,
                        v.max,
                        BLACK.stroke_width(1),
                        10,
                    )))?;
                }
                let text =
                    format!("{} ({} seed{})", super::stats::fmt_num(v.mean), v.n, if v.n == 1 { "" } else { "s" });
                chart.draw_series(std::iter::once(Text::new(
                    text,
                    (v.max.max(v.mean) + xmax * 0.01, SegmentValue::CenterOf(i)),
                    TextStyle::from((FONT, 12).into_font()).pos(plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Left,
                        plotters::style::text_anchor::VPos::Center,
                    )),
                )))?;
            }
        }
        Ok(())
    }
}

/// The memory picture: states of one summarizer layer along several episodes projected on their
/// first three (3-D view) and two (plane) principal components; one colour per episode, a
/// circle at the start and a cross at the end.
pub struct Memory {
    pub title: String,
    pub pca: Pca,
    pub episodes: Vec<MemoryEpisode>,
    pub notes: Vec<String>,
}

/// One episode's line in a [`Memory`] picture.
pub struct MemoryEpisode {
    /// Legend label.
    pub label: String,
    /// Memory states per step, in the original space.
    pub states: Vec<Vec<f64>>,
    /// Marked steps (index into `states`) and their labels: push-r-bump's first touch of each bump.
    pub events: Vec<(usize, String)>,
}

impl Figure for Memory {
    fn size(&self) -> (u32, u32) {
        (1500, 720 + 19 * self.notes.len() as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let body = root.titled(&self.title, (FONT, 21))?;
        let body = with_notes(&body, &self.notes, 14)?;
        let (left, right) = body.split_horizontally(body.dim_in_pixel().0 / 2);
        let proj: Vec<Vec<Vec<f64>>> = self
            .episodes
            .iter()
            .map(|e| {
                e.states
                    .iter()
                    .map(|x| {
                        let mut p = self.pca.project(x);
                        p.resize(3, 0.0);
                        p
                    })
                    .collect()
            })
            .collect();
        let axis = |k: usize| range_of(proj.iter().flatten().map(|p| p[k]), 0.06, 1e-6);
        let ev = |k: usize| {
            self.pca.explained.get(k).map(|e| format!("PC{} ({:.0}%)", k + 1, 100.0 * e)).unwrap_or_default()
        };
        let color = |i: usize| PALETTE[i % PALETTE.len()];

        let (x, y, z) = (axis(0), axis(1), axis(2));
        let mut c3 = ChartBuilder::on(&left)
            .caption(format!("first three components: {}, {}, {}", ev(0), ev(1), ev(2)), (FONT, 16))
            .margin(20)
            .build_cartesian_3d(x.0..x.1, y.0..y.1, z.0..z.1)?;
        c3.with_projection(|mut p| {
            p.yaw = 0.7;
            p.pitch = 0.35;
            p.scale = 0.85;
            p.into_matrix()
        });
        c3.configure_axes()
            .light_grid_style(RGBColor(230, 230, 230))
            .max_light_lines(3)
            .label_style((FONT, 12))
            .x_formatter(&tick)
            .y_formatter(&tick)
            .z_formatter(&tick)
            .draw()?;
        for (i, ps) in proj.iter().enumerate() {
            let c = color(i);
            let pts: Vec<(f64, f64, f64)> = ps.iter().map(|p| (p[0], p[1], p[2])).collect();
            c3.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?
                .label(self.episodes[i].label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            if let (Some(&a), Some(&b)) = (pts.first(), pts.last()) {
                c3.draw_series([Circle::new(a, 5, c.filled())])?;
                c3.draw_series([Cross::new(b, 6, c.stroke_width(2))])?;
            }
            for (k, text) in &self.episodes[i].events {
                let Some(&p) = pts.get(*k) else { continue };
                // A triangle on the line, its label beside it (offsets in pixels).
                c3.draw_series([EmptyElement::at(p)
                    + TriangleMarker::new((0, 0), 8, c.filled())
                    + Text::new(text.clone(), (7, -16), (FONT, 14).into_font().color(&c))])?;
            }
        }
        c3.configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;

        let marks = if self.episodes.iter().any(|e| !e.events.is_empty()) {
            "circle: start, cross: end, triangle: first touch of a bump"
        } else {
            "circle: start, cross: end"
        };
        let mut c2 = ChartBuilder::on(&right)
            .caption(format!("first two components ({marks})"), (FONT, 16))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
        c2.configure_mesh()
            .x_desc(ev(0))
            .y_desc(ev(1))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(238, 238, 238))
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .draw()?;
        for (i, ps) in proj.iter().enumerate() {
            let c = color(i);
            let pts: Vec<(f64, f64)> = ps.iter().map(|p| (p[0], p[1])).collect();
            c2.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?;
            c2.draw_series(pts.iter().map(|&p| Circle::new(p, 2, c.filled())))?;
            if let (Some(&a), Some(&b)) = (pts.first(), pts.last()) {
                c2.draw_series([Circle::new(a, 6, c.filled())])?;
                c2.draw_series([Cross::new(b, 7, c.stroke_width(3))])?;
            }
            for (k, text) in &self.episodes[i].events {
                let Some(&p) = pts.get(*k) else { continue };
                // A triangle on the line, its label beside it (offsets in pixels).
                c2.draw_series([EmptyElement::at(p)
                    + TriangleMarker::new((0, 0), 8, c.filled())
                    + Text::new(text.clone(), (7, -16), (FONT, 14).into_font().color(&c))])?;
            }
        }
        Ok(())
    }
}
