//! PNG figures of a bench folder (plotters, bitmap backend): bar charts like the paper's (failure
//! episodes per method per task; normalised return before and after fine-tuning) and, per task,
//! learning curves of return and cumulative failure episodes against env steps, with a mean ± std
//! band over seeds.
//!
//! Text is drawn with plotters' pure-Rust `ab_glyph` renderer, so no native font library is
//! linked; the font file is found at run time ([`FONT_ENV`], then common system locations).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::report::{method_order, task_order};
use super::results::{
    band, sample_curve, sample_points, step_grid, MethodResults, Results, RunResult, Stats,
    UpdateDiagnostics,
};
use super::{method_label, task_label, BenchError};

/// Environment variable naming a `.ttf`/`.otf` file to draw text with.
pub const FONT_ENV: &str = "FARL_FONT";

/// Folder of the figures inside a bench folder.
pub const FIGURES_DIR: &str = "figures";

/// Size of the bar charts, pixels.
pub const BAR_SIZE: (u32, u32) = (1200, 600);

/// Size of each task's learning-curve figure (two panels side by side), pixels.
pub const CURVE_SIZE: (u32, u32) = (1400, 550);

/// Size of each task's fine-tuning figure (five panels side by side), pixels.
pub const FINETUNE_SIZE: (u32, u32) = (2200, 480);

/// Learner updates averaged into each point of a diagnostics curve.
const UPDATE_WINDOW: usize = 5;

/// Width of the legend column of the bar charts, pixels.
const LEGEND_WIDTH: u32 = 150;

/// Points of the common step grid learning curves are resampled on.
const CURVE_POINTS: usize = 100;

/// Episodes averaged into each point of a return curve.
const RETURN_WINDOW: usize = 10;

const FONT: &str = "sans-serif";

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers a font with plotters once per process; the error says where it looked.
fn ensure_font() -> Result<(), String> {
    static FONT_STATE: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    FONT_STATE
        .get_or_init(|| {
            let mut candidates: Vec<PathBuf> = Vec::new();
            if let Some(p) = std::env::var_os(FONT_ENV) {
                candidates.push(PathBuf::from(p));
            }
            candidates.extend(FONT_CANDIDATES.iter().map(PathBuf::from));
            for path in &candidates {
                let Ok(bytes) = std::fs::read(path) else {
                    continue;
                };
                // plotters keeps fonts for the life of the process; leaking one file once is that.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                    return Ok(path.clone());
                }
            }
            Err(format!(
                "no usable TrueType font found (looked at ${FONT_ENV} and {}); set {FONT_ENV} to a .ttf file",
                FONT_CANDIDATES.join(", ")
            ))
        })
        .as_ref()
        .map(|_| ())
        .map_err(Clone::clone)
}

/// The colour of a method: the paper's red for FARL and blue for Uni-O4, distinct hues otherwise.
pub fn method_color(method: &str) -> RGBColor {
    match method {
        "farl" => RGBColor(214, 39, 40),
        "uni-o4" => RGBColor(31, 119, 180),
        "ppo-lag" => RGBColor(44, 160, 44),
        "p3o" => RGBColor(255, 127, 14),
        "cpo" => RGBColor(148, 103, 189),
        "rec-rl" => RGBColor(140, 86, 75),
        "mppi" => RGBColor(23, 190, 207),
        other => {
            // Stable colour for unknown methods, from their name.
            let h = other
                .bytes()
                .fold(7u32, |h, b| h.wrapping_mul(31).wrapping_add(b as u32));
            RGBColor(
                60 + (h % 140) as u8,
                60 + (h / 140 % 140) as u8,
                60 + (h / 19600 % 140) as u8,
            )
        }
    }
}

fn plot_err(path: &Path) -> impl Fn(String) -> BenchError + '_ {
    move |message| BenchError::Plot {
        path: path.to_path_buf(),
        message,
    }
}

/// Writes every figure into `dir/figures/` and returns their paths.
pub fn write_figures(
    dir: &Path,
    res: &Results,
    runs: &[RunResult],
) -> Result<Vec<PathBuf>, BenchError> {
    let fig_dir = dir.join(FIGURES_DIR);
    ensure_font().map_err(plot_err(&fig_dir))?;
    std::fs::create_dir_all(&fig_dir).map_err(|e| farl_core::Error::io(&fig_dir, e))?;
    let mut out = Vec::new();

    let p = fig_dir.join("failure-episodes.png");
    grouped_bars(
        &p,
        res,
        "Failure episodes during online fine-tuning (mean ± std over seeds)",
        "failure episodes",
        |m| m.failure_stats(),
        None,
    )?;
    out.push(p);

    let p = fig_dir.join("normalized-return.png");
    grouped_bars(
        &p,
        res,
        "Normalised return before (light) and after (solid) fine-tuning; expert = 100",
        "normalised return",
        |m| m.normalized_stats(),
        Some(&|m: &MethodResults| m.initial_normalized_stats()),
    )?;
    out.push(p);

    for task in task_order(res) {
        let p = fig_dir.join(format!("curves-{task}.png"));
        let task_runs: Vec<&RunResult> = runs.iter().filter(|r| r.task == task).collect();
        learning_curves(&p, task, &task_runs)?;
        out.push(p);
        let traced = task_runs
            .iter()
            .any(|r| !r.evaluations.is_empty() || !r.diagnostics.is_empty());
        if traced {
            let p = fig_dir.join(format!("finetuning-{task}.png"));
            finetuning_curves(&p, task, &task_runs)?;
            out.push(p);
        }
    }
    Ok(out)
}

type StatFn<'a> = &'a dyn Fn(&MethodResults) -> Option<Stats>;

/// Bars per task (groups) and method (bars in a group), with std error bars. With `before`, each
/// method gets a light "before" bar left of its solid "after" bar.
fn grouped_bars(
    path: &Path,
    res: &Results,
    title: &str,
    y_desc: &str,
    after: impl Fn(&MethodResults) -> Option<Stats>,
    before: Option<StatFn<'_>>,
) -> Result<(), BenchError> {
    let err = plot_err(path);
    let tasks = task_order(res);
    let methods = method_order(res);
    let per_method = if before.is_some() { 2 } else { 1 };
    let slots = (methods.len() * per_method).max(1) as f64;
    let bar_w = 0.8 / slots;

    let bars = collect_bars(res, &tasks, &methods, &after, before);
    let (lo, hi) = bar_range(&bars);

    let root = BitMapBackend::new(path, BAR_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let root = root
        .titled(title, (FONT, 22))
        .map_err(|e| err(e.to_string()))?;
    // The legend gets its own column so it never covers a bar.
    let (plot_area, legend_area) = root.split_horizontally(BAR_SIZE.0 - LEGEND_WIDTH);
    let n = tasks.len().max(1) as f64;
    let mut chart = ChartBuilder::on(&plot_area)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5f64..n - 0.5, lo..hi)
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_desc(y_desc)
        .label_style((FONT, 16))
        .draw()
        .map_err(|e| err(e.to_string()))?;

    let x_of = |ti: usize, slot: usize| ti as f64 - 0.4 + bar_w * (slot as f64 + 0.5);
    for (mi, m) in methods.iter().enumerate() {
        let c = method_color(m);
        let mine: Vec<&Bar> = bars.iter().filter(|b| b.method == mi).collect();
        let rects = mine.iter().map(|b| {
            let (x, s) = (x_of(b.task, b.slot), b.stats);
            let style = if b.light {
                c.mix(0.35).filled()
            } else {
                c.filled()
            };
            Rectangle::new([(x - bar_w * 0.45, 0.0), (x + bar_w * 0.45, s.mean)], style)
        });
        chart.draw_series(rects).map_err(|e| err(e.to_string()))?;
        // Error bars: a vertical line and two caps per bar.
        for b in &mine {
            let (x, s) = (x_of(b.task, b.slot), b.stats);
            if s.std <= 0.0 {
                continue;
            }
            let cap = bar_w * 0.2;
            let (a, b) = (s.mean - s.std, s.mean + s.std);
            chart
                .draw_series([
                    PathElement::new(vec![(x, a), (x, b)], BLACK.stroke_width(1)),
                    PathElement::new(vec![(x - cap, a), (x + cap, a)], BLACK.stroke_width(1)),
                    PathElement::new(vec![(x - cap, b), (x + cap, b)], BLACK.stroke_width(1)),
                ])
                .map_err(|e| err(e.to_string()))?;
        }
    }
    draw_legend(&legend_area, &methods, &err)?;

    // Task names under each group, placed in pixel space because the x axis is numeric.
    let label_style =
        TextStyle::from((FONT, 17).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
    // backend_coord is in image pixels; plot_area.draw wants pixels relative to its corner.
    let (bx, by) = plot_area.get_base_pixel();
    let (_, y_bottom) = chart.backend_coord(&(0.0, lo));
    let y_bottom = y_bottom - by;
    for (ti, t) in tasks.iter().enumerate() {
        let (x, _) = chart.backend_coord(&(ti as f64, lo));
        let x = x - bx;
        root.draw(&Text::new(
            task_label(t).to_string(),
            (x, y_bottom + 10),
            label_style.clone(),
        ))
        .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// One bar of [`grouped_bars`].
struct Bar {
    /// Task index (the group).
    task: usize,
    /// Method index.
    method: usize,
    /// Slot in the group.
    slot: usize,
    stats: Stats,
    /// The light "before" bar.
    light: bool,
}

/// The bars of every task × method, a light "before" bar left of each "after" one with `before`.
fn collect_bars(
    res: &Results,
    tasks: &[&str],
    methods: &[&str],
    after: &dyn Fn(&MethodResults) -> Option<Stats>,
    before: Option<StatFn<'_>>,
) -> Vec<Bar> {
    let per_method = if before.is_some() { 2 } else { 1 };
    let mut bars = Vec::new();
    for (ti, t) in tasks.iter().enumerate() {
        for (mi, m) in methods.iter().enumerate() {
            let Some(r) = res.get(t, m) else { continue };
            let mut bar = |slot, stats, light| {
                bars.push(Bar {
                    task: ti,
                    method: mi,
                    slot,
                    stats,
                    light,
                })
            };
            if let Some(s) = before.and_then(|b| b(r)) {
                bar(mi * 2, s, true);
            }
            if let Some(s) = after(r) {
                bar(mi * per_method + per_method - 1, s, false);
            }
        }
    }
    bars
}

/// The y range that shows every bar with its error bar, with some headroom.
fn bar_range(bars: &[Bar]) -> (f64, f64) {
    let hi = bars
        .iter()
        .map(|b| b.stats.mean + b.stats.std)
        .fold(0.0f64, f64::max);
    let lo = bars
        .iter()
        .map(|b| b.stats.mean - b.stats.std)
        .fold(0.0f64, f64::min);
    if hi - lo <= 0.0 {
        (0.0, 1.0)
    } else {
        (lo * 1.1, hi * 1.15)
    }
}

/// A colour swatch and the label of each method, one per line.
fn draw_legend(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    methods: &[&str],
    err: &dyn Fn(String) -> BenchError,
) -> Result<(), BenchError> {
    for (mi, m) in methods.iter().enumerate() {
        let y = 30 + 26 * mi as i32;
        let c = method_color(m);
        area.draw(&Rectangle::new([(10, y - 7), (26, y + 7)], c.filled()))
            .map_err(|e| err(e.to_string()))?;
        area.draw(&Text::new(
            method_label(m).to_string(),
            (34, y),
            TextStyle::from((FONT, 16).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
        ))
        .map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}

/// One method's curves on the common grid: mean ± std of return and of cumulative failures.
struct MethodCurves {
    method: String,
    ret: Vec<(f64, f64)>,
    fail: Vec<(f64, f64)>,
}

/// One method's line in a panel: mean ± std over seeds at each grid point.
type Line<'a> = (&'a str, &'a [(f64, f64)]);

/// A panel's y-axis description and each method's band (owned [`Line`]s).
type Panel = (String, Vec<(String, Vec<(f64, f64)>)>);

/// Methods of `runs` in the paper's order.
fn methods_of<'a>(runs: &[&'a RunResult]) -> Vec<&'a str> {
    let mut methods: Vec<&str> = runs.iter().map(|r| r.method.as_str()).collect();
    methods.sort_by_key(|m| {
        super::METHODS
            .iter()
            .position(|(n, _)| n == m)
            .unwrap_or(usize::MAX)
    });
    methods.dedup();
    methods
}

fn learning_curves(path: &Path, task: &str, runs: &[&RunResult]) -> Result<(), BenchError> {
    let err = plot_err(path);
    let max_steps = runs.iter().map(|r| r.env_steps).max().unwrap_or(0).max(1);
    let grid = step_grid(max_steps, CURVE_POINTS);
    let methods = methods_of(runs);
    let curves: Vec<MethodCurves> = methods
        .iter()
        .map(|m| {
            let sampled: Vec<_> = runs
                .iter()
                .filter(|r| r.method == *m)
                .map(|r| sample_curve(&r.curve, &grid, RETURN_WINDOW))
                .collect();
            let rets: Vec<&[f64]> = sampled
                .iter()
                .map(|s| s.episode_return.as_slice())
                .collect();
            let fails: Vec<&[f64]> = sampled
                .iter()
                .map(|s| s.cumulative_failures.as_slice())
                .collect();
            MethodCurves {
                method: m.to_string(),
                ret: band(&rets),
                fail: band(&fails),
            }
        })
        .collect();

    let root = titled_canvas(
        path,
        CURVE_SIZE,
        &format!(
            "{}: learning curves (mean ± std over seeds)",
            task_label(task)
        ),
    )?;
    let (left, right) = root.split_horizontally(CURVE_SIZE.0 / 2);
    let lines = |pick: fn(&MethodCurves) -> &Vec<(f64, f64)>| -> Vec<Line<'_>> {
        curves
            .iter()
            .map(|c| (c.method.as_str(), pick(c).as_slice()))
            .collect()
    };
    panel(
        &left,
        &grid,
        &lines(|c| &c.ret),
        &format!("episode return (mean of last {RETURN_WINDOW})"),
    )
    .map_err(&err)?;
    panel(
        &right,
        &grid,
        &lines(|c| &c.fail),
        "cumulative failure episodes",
    )
    .map_err(&err)?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// A task's fine-tuning figure: the periodic mean-action evaluations (normalised return) and the
/// PPO diagnostics of every update (approx. KL, clip fraction, policy σ, the value head's
/// explained variance), each as mean ± std over seeds against env steps.
fn finetuning_curves(path: &Path, task: &str, runs: &[&RunResult]) -> Result<(), BenchError> {
    let err = plot_err(path);
    let max_steps = runs.iter().map(|r| r.env_steps).max().unwrap_or(0).max(1);
    let grid = step_grid(max_steps, CURVE_POINTS);
    let methods = methods_of(runs);
    let over_seeds = |method: &str, series: &dyn Fn(&RunResult) -> Vec<f64>| {
        let sampled: Vec<Vec<f64>> = runs
            .iter()
            .filter(|r| r.method == method)
            .map(|r| series(r))
            .collect();
        band(&sampled.iter().map(Vec::as_slice).collect::<Vec<_>>())
    };
    let evaluation = |r: &RunResult| {
        let pts: Vec<(u64, f64)> = r
            .evaluations
            .iter()
            .filter_map(|e| Some((e.env_steps as u64, e.normalized_return?)))
            .collect();
        sample_points(&pts, &grid, 1)
    };
    let grid_ref = grid.as_slice();
    let diagnostic = |k: usize| {
        move |r: &RunResult| {
            let pts: Vec<(u64, f64)> = r
                .diagnostics
                .iter()
                .filter_map(|d| Some((d.env_steps, d.values()[k]?)))
                .collect();
            sample_points(&pts, grid_ref, UPDATE_WINDOW)
        }
    };
    let mut panels: Vec<Panel> = vec![(
        "normalised return, mean action".into(),
        methods
            .iter()
            .map(|m| (m.to_string(), over_seeds(m, &evaluation)))
            .collect(),
    )];
    let names = [
        "approx. KL",
        "clip fraction",
        "policy σ",
        "explained variance",
    ];
    for (k, name) in names.iter().enumerate() {
        let f = diagnostic(k);
        panels.push((
            format!(
                "{name} ({}, mean of {UPDATE_WINDOW} updates)",
                UpdateDiagnostics::METRICS[k]
            ),
            methods
                .iter()
                .map(|m| (m.to_string(), over_seeds(m, &f)))
                .collect(),
        ));
    }

    let root = titled_canvas(
        path,
        FINETUNE_SIZE,
        &format!(
            "{}: fine-tuning, evaluations and PPO diagnostics (mean ± std over seeds)",
            task_label(task)
        ),
    )?;
    for (area, (y_desc, lines)) in root.split_evenly((1, panels.len())).iter().zip(&panels) {
        let lines: Vec<Line<'_>> = lines
            .iter()
            .map(|(m, b)| (m.as_str(), b.as_slice()))
            .collect();
        panel(area, &grid, &lines, y_desc).map_err(&err)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// A white canvas of `size` pixels drawn to `path`, with `title` on top; the area below it.
fn titled_canvas<'a>(
    path: &'a Path,
    size: (u32, u32),
    title: &str,
) -> Result<DrawingArea<BitMapBackend<'a>, Shift>, BenchError> {
    let err = plot_err(path);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    root.titled(title, (FONT, 22))
        .map_err(|e| err(e.to_string()))
}

fn panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    grid: &[f64],
    lines: &[Line<'_>],
    y_desc: &str,
) -> Result<(), String> {
    let finite = lines
        .iter()
        .flat_map(|(_, band)| band.iter())
        .filter(|(m, _)| m.is_finite());
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(m, s) in finite {
        lo = lo.min(m - s);
        hi = hi.max(m + s);
    }
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        hi = lo + 1.0;
    }
    let pad = 0.05 * (hi - lo);
    let x_max = grid.last().copied().unwrap_or(1.0);
    let mut chart = ChartBuilder::on(area)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .y_desc(y_desc)
        .x_label_formatter(&|x| format_steps(*x))
        .label_style((FONT, 15))
        .draw()
        .map_err(|e| e.to_string())?;
    // FARL is the method of interest: drawn last so it stays on top.
    for &(method, band) in lines.iter().rev() {
        let col = method_color(method);
        let pts: Vec<(f64, f64, f64)> = grid
            .iter()
            .zip(band)
            .filter(|(_, (m, _))| m.is_finite())
            .map(|(&x, &(m, s))| (x, m, s))
            .collect();
        if pts.is_empty() {
            continue;
        }
        let mut poly: Vec<(f64, f64)> = pts.iter().map(|&(x, m, s)| (x, m + s)).collect();
        poly.extend(pts.iter().rev().map(|&(x, m, s)| (x, m - s)));
        chart
            .draw_series(std::iter::once(Polygon::new(poly, col.mix(0.18).filled())))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|&(x, m, _)| (x, m)),
                col.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?
            .label(method_label(method))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// `1500` → `1.5k`, `2000000` → `2M`: axis labels that fit.
fn format_steps(x: f64) -> String {
    let a = x.abs();
    if a >= 1e6 {
        format!("{}M", trim(x / 1e6))
    } else if a >= 1e3 {
        format!("{}k", trim(x / 1e3))
    } else {
        trim(x)
    }
}

fn trim(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::results::tests::run;

    fn png_size(path: &Path) -> (u32, u32) {
        let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        // A figure is not blank: some pixels are neither white nor the same colour.
        let distinct: std::collections::BTreeSet<&[u8]> = buf[..info.buffer_size()]
            .chunks(info.color_type.samples())
            .collect();
        assert!(distinct.len() > 8, "{} looks blank", path.display());
        (info.width, info.height)
    }

    #[test]
    fn figures_are_written_and_decode_with_their_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let mut runs = vec![
            run("bounded-push", "farl", 0, 20, 400.0),
            run("bounded-push", "farl", 1, 30, 420.0),
            run("bounded-push", "uni-o4", 0, 50, 380.0),
            run("bounded-push", "uni-o4", 1, 60, 300.0),
            run("obstructed-push", "farl", 0, 5, 100.0),
            run("obstructed-push", "my-variant", 0, 7, 80.0),
        ];
        // Bounded-push's runs were traced: periodic evaluations and update diagnostics.
        for r in runs.iter_mut().filter(|r| r.task == "bounded-push") {
            let seed = r.seed as f64;
            r.evaluations = (0..4)
                .map(|i| farl_algos::runner::EvalPoint {
                    env_steps: i * 800,
                    episodes: 50,
                    mean_return: 300.0 + 10.0 * i as f64,
                    normalized_return: Some(60.0 + 2.0 * i as f64 + seed),
                    normalized_ci95: Some(3.0),
                    success_rate: 0.5,
                    failure_episodes: 1,
                    failures_by_kind: [(farl_core::FailureKind::OFF_TABLE, 1)].into(),
                })
                .collect();
            r.diagnostics = (1..=6)
                .map(|i| UpdateDiagnostics {
                    env_steps: i * 500,
                    approx_kl: Some(0.01 * i as f64),
                    clip_frac: Some(0.1),
                    policy_std: Some(0.5 - 0.01 * i as f64 + 0.01 * seed),
                    explained_variance: Some(0.2 * i as f64 / 6.0),
                })
                .collect();
        }
        let res = Results::aggregate(&runs).unwrap();
        let figs = write_figures(dir.path(), &res, &runs).unwrap();
        let names: Vec<String> = figs
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "failure-episodes.png",
                "normalized-return.png",
                "curves-bounded-push.png",
                "finetuning-bounded-push.png",
                "curves-obstructed-push.png"
            ]
        );
        assert_eq!(png_size(&figs[0]), BAR_SIZE);
        assert_eq!(png_size(&figs[1]), BAR_SIZE);
        assert_eq!(png_size(&figs[2]), CURVE_SIZE);
        assert_eq!(png_size(&figs[3]), FINETUNE_SIZE);
    }

    #[test]
    fn step_labels_are_short() {
        assert_eq!(format_steps(1500.0), "1.5k");
        assert_eq!(format_steps(2_000_000.0), "2M");
        assert_eq!(format_steps(0.0), "0");
    }
}
