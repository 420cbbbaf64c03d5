//! The report's plots, per env: learning curves with seed bands, violation-rate box plots
//! (the paper's Figure 5) and reward-vs-cost points (Figure 6), drawn by the shared chart
//! engine (`crate::svg`) as standalone documents with the legend beside the plot.
//!
//! Every seed is one element with an `id` (`{plot}-{group}-s{seed}`, unique on a page showing
//! all plots) and a `<title>` naming it: tests and readers can find each seed, and browsers
//! show the title on hover. [`render_png`] rasterises the same SVG with resvg and the
//! embedded DejaVu Sans, so PNGs need no system font.

use maud::{html, Markup};

use super::measures::{mean_std, run_measures, GroupKey};
use super::{ExperimentData, RunData};
use crate::svg::{self, tick_label, Axis, Canvas, Frame, Legend, Mark, LIMIT_COLOUR};

/// Episodes in the rolling means of the learning curves.
pub const ROLLING_WINDOW: usize = 20;
/// Points of the common env-step grid the seed bands are computed on.
const GRID: usize = 100;
/// Most points drawn per seed line (longer ones are averaged in buckets).
const MAX_POINTS: usize = 400;

/// Every report plot: 760 x 380, the legend column in the right margin.
const CANVAS: Canvas = Canvas {
    size: (760.0, 380.0),
    margins: [70.0, 210.0, 36.0, 50.0],
};

/// One plot: a file stem, a caption and the SVG document.
#[derive(Debug, Clone, PartialEq)]
pub struct Plot {
    /// File stem (`{env}-{kind}`), also the prefix of its element ids.
    pub name: String,
    /// The environment.
    pub env: String,
    /// Caption, also the document's title.
    pub title: String,
    /// The SVG document (no XML declaration, so it can be inlined in HTML).
    pub svg: String,
}

/// An id-safe form of `s`: ASCII letters, digits and `-`, everything else `_`.
pub(crate) fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The id of a seed's element in plot `plot`.
pub fn seed_id(plot: &str, group: &GroupKey, seed: u64) -> String {
    format!("{}-{}-s{seed}", slug(plot), slug(&group.label()))
}

/// The id of a group's element in plot `plot`.
fn group_id(plot: &str, group: &GroupKey) -> String {
    format!("{}-{}", slug(plot), slug(&group.label()))
}

fn key_of(r: &RunData) -> GroupKey {
    GroupKey {
        env: r.cell.env.clone(),
        algorithm: r.cell.algorithm.clone(),
        variant: r.cell.variant.clone(),
    }
}

/// The plot area of every report plot.
fn plot_frame(x_axis: Axis, y_axis: Axis) -> Frame {
    CANVAS.frame(x_axis, y_axis)
}

/// Grid, tick labels, the plot's border and the axis titles.
fn axes(f: &Frame, x_ticks: bool, x_title: &str, y_title: &str) -> Markup {
    html! {
        (f.grid(x_ticks))
        rect x=(f.left) y=(f.top) width=(f.width) height=(f.height) fill="none" stroke="#9aa1b2" {}
        (f.axis_titles(x_title, y_title, CANVAS.height() - 10.0, 16.0))
    }
}

/// The document: `body`, the legend beside the plot and, if any, the runs it could not draw.
fn finish(
    name: String,
    env: &str,
    title: String,
    body: Markup,
    legend: &Legend,
    missing: &[String],
) -> Plot {
    let body = html! {
        (body)
        (legend.column(CANVAS.right_edge() + 14.0, CANVAS.top() + 6.0))
        @if !missing.is_empty() {
            text.missing x=(CANVAS.left()) y=(CANVAS.top() - 4.0) font-size="10" fill="#a61b1b" {
                "no training episodes: " (missing.join(", "))
            }
        }
    };
    Plot {
        svg: svg::document(CANVAS.width(), CANVAS.height(), &title, CANVAS.left(), body),
        name,
        env: env.to_string(),
        title,
    }
}

/// Rolling mean over the last `window` training episodes of `value`, at each episode's step.
pub fn rolling(
    run: &RunData,
    window: usize,
    value: impl Fn(&super::Episode) -> f64,
) -> Vec<(f64, f64)> {
    let xs: Vec<f64> = run.train.iter().map(|e| e.env_step as f64).collect();
    let vals: Vec<f64> = run.train.iter().map(value).collect();
    svg::rolling_mean(&xs, &vals, window)
}

/// Linear interpolation of `curve` (x ascending) at `x`; `None` outside its x range.
fn interp(curve: &[(f64, f64)], x: f64) -> Option<f64> {
    let (first, last) = (curve.first()?, curve.last()?);
    if x < first.0 || x > last.0 {
        return None;
    }
    let i = curve.partition_point(|p| p.0 < x);
    let b = curve.get(i)?;
    if i == 0 || b.0 == x {
        return Some(b.1);
    }
    let a = curve[i - 1];
    let t = if b.0 > a.0 {
        (x - a.0) / (b.0 - a.0)
    } else {
        1.0
    };
    Some(a.1 + (b.1 - a.1) * t)
}

/// Mean ± std across seeds on a common env-step grid, over the steps every seed's curve spans
/// (so the band never jumps where a seed ends; each seed's own line shows the rest). Empty when
/// the seeds' step ranges do not overlap.
pub fn band(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64, f64)> {
    if curves.iter().any(Vec::is_empty) {
        return Vec::new();
    }
    let lo = curves
        .iter()
        .filter_map(|c| c.first())
        .map(|p| p.0)
        .fold(f64::NEG_INFINITY, f64::max);
    let hi = curves
        .iter()
        .filter_map(|c| c.last())
        .map(|p| p.0)
        .fold(f64::INFINITY, f64::min);
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Vec::new();
    }
    let steps = if hi > lo { GRID } else { 1 };
    (0..steps)
        .filter_map(|i| {
            let x = if steps == 1 {
                lo
            } else {
                lo + (hi - lo) * i as f64 / (steps - 1) as f64
            };
            let ys: Vec<f64> = curves.iter().filter_map(|c| interp(c, x)).collect();
            let s = mean_std(&ys);
            s.mean.map(|m| (x, m, s.std.unwrap_or(0.0)))
        })
        .collect()
}

/// The env's groups in grid order with their colours.
fn env_groups(runs: &[&RunData]) -> Vec<(GroupKey, &'static str)> {
    let mut keys: Vec<GroupKey> = runs.iter().map(|r| key_of(r)).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .enumerate()
        .map(|(i, k)| (k, svg::colour(i)))
        .collect()
}

/// Each group's legend entry (`label (n=…)`) and the reference lines after them.
fn group_legend(
    runs: &[&RunData],
    groups: &[(GroupKey, &'static str)],
    suffix: &str,
    limits: &[f64],
) -> Legend {
    let mut legend = Legend::default();
    for (k, colour) in groups {
        let n = runs.iter().filter(|r| &key_of(r) == k).count();
        legend.push(format!("{} (n={n}{suffix})", k.label()), colour, Mark::Line);
    }
    for l in limits {
        legend.push(
            format!("cost limit {}", tick_label(*l)),
            LIMIT_COLOUR,
            Mark::Dashed,
        );
    }
    legend
}

/// Which learning curve a plot shows.
#[derive(Clone, Copy)]
enum Curve {
    Reward,
    Cost,
    Violation,
}

impl Curve {
    /// File-name kind, caption text and y-axis title.
    fn names(self) -> (&'static str, &'static str, &'static str) {
        match self {
            Curve::Reward => ("reward", "training reward", "reward return"),
            Curve::Cost => ("cost", "training cost", "total cost return"),
            Curve::Violation => (
                "violation-rate",
                "training violation rate",
                "violation rate",
            ),
        }
    }

    /// The run's rolling-mean curve of this measure.
    fn of(self, r: &RunData) -> Vec<(f64, f64)> {
        match self {
            Curve::Reward => rolling(r, ROLLING_WINDOW, |e| e.reward),
            Curve::Cost => rolling(r, ROLLING_WINDOW, |e| e.cost),
            Curve::Violation => rolling(r, ROLLING_WINDOW, |e| f64::from(u8::from(e.violated))),
        }
    }

    /// Costs and violation rates cannot be negative, so neither can their bands.
    fn floor(self) -> f64 {
        match self {
            Curve::Reward => f64::NEG_INFINITY,
            Curve::Cost | Curve::Violation => 0.0,
        }
    }
}

/// A group in a learning plot: its key, colour, per-seed curves, the seeds' mean and their
/// band (x, low, high: mean ± std, floored where the measure cannot be negative).
struct GroupCurves<'a> {
    key: GroupKey,
    colour: &'static str,
    seeds: Vec<(&'a RunData, Vec<(f64, f64)>)>,
    mean: Vec<(f64, f64)>,
    band: Vec<(f64, f64, f64)>,
}

fn group_curves<'a>(runs: &[&'a RunData], which: Curve) -> Vec<GroupCurves<'a>> {
    env_groups(runs)
        .into_iter()
        .map(|(key, colour)| {
            let seeds: Vec<(&RunData, Vec<(f64, f64)>)> = runs
                .iter()
                .filter(|r| key_of(r) == key)
                .map(|r| (*r, which.of(r)))
                .collect();
            let curves: Vec<Vec<(f64, f64)>> = seeds.iter().map(|(_, c)| c.clone()).collect();
            let stats = band(&curves);
            let mean = stats.iter().map(|&(x, m, _)| (x, m)).collect();
            let band = stats
                .iter()
                .map(|&(x, m, s)| (x, (m - s).max(which.floor()), m + s))
                .collect();
            GroupCurves {
                key,
                colour,
                seeds,
                mean,
                band,
            }
        })
        .collect()
}

/// The distinct summed cost limits of the runs (cost plots only).
fn cost_limits(runs: &[&RunData], which: Curve) -> Vec<f64> {
    if !matches!(which, Curve::Cost) || runs.first().is_none_or(|r| r.cost_limits.is_empty()) {
        return Vec::new();
    }
    let mut l: Vec<f64> = runs
        .iter()
        .map(|r| r.cost_limits.iter().sum::<f64>())
        .filter(|v| v.is_finite())
        .collect();
    l.sort_by(f64::total_cmp);
    l.dedup();
    l
}

/// Axes fitted to every seed's curve, the bands and the limits; a rate's is `[0, 1]`.
fn learning_frame(groups: &[GroupCurves], limits: &[f64], which: Curve) -> Frame {
    let points = || {
        groups
            .iter()
            .flat_map(|g| g.seeds.iter().flat_map(|(_, c)| c.iter()))
    };
    let x = svg::widen(svg::EMPTY, points().map(|p| p.0));
    let y = svg::widen(svg::EMPTY, points().map(|p| p.1));
    let y = svg::widen(
        y,
        groups.iter().flat_map(|g| &g.band).flat_map(|b| [b.1, b.2]),
    );
    let y = svg::widen(y, limits.iter().copied());
    let y_axis = match which {
        Curve::Violation => Axis::fixed(0.0, 1.0, 5.0),
        _ => Axis::fit(y.0.min(y.1), y.1, 5.0),
    };
    plot_frame(Axis::fit(x.0.min(x.1), x.1, 5.0), y_axis)
}

/// A group's band, its seeds' lines and its mean line.
fn draw_curves(f: &Frame, plot: &str, g: &GroupCurves) -> Markup {
    let label = g.key.label();
    let colour = g.colour;
    html! {
        g.group id=(group_id(plot, &g.key)) {
            @if g.band.len() > 1 {
                polygon.band points=(f.band(&g.band)) fill=(colour) fill-opacity="0.18" stroke="none" {
                    title { (label) " mean ± std over " (g.seeds.len()) " seeds" }
                }
            }
            @for (r, cv) in &g.seeds {
                polyline.seed id=(seed_id(plot, &g.key, r.cell.seed))
                    points=(f.points(&svg::downsample(cv, MAX_POINTS))) fill="none" stroke=(colour)
                    stroke-opacity="0.45" stroke-width="0.8" {
                    title { (label) " seed " (r.cell.seed) " (" (r.run_name) ")" }
                }
            }
            @if !g.band.is_empty() {
                polyline.mean points=(f.points(&g.mean)) fill="none" stroke=(colour) stroke-width="2.2" {
                    title { (label) " mean" }
                }
            }
        }
    }
}

fn learning_plot(env: &str, runs: &[&RunData], which: Curve) -> Plot {
    let (kind, what, y_title) = which.names();
    let name = format!("{}-{kind}", slug(env));
    let title = format!("{env}: {what} (rolling mean of {ROLLING_WINDOW} episodes)");
    let groups = group_curves(runs, which);
    let limits = cost_limits(runs, which);
    let f = learning_frame(&groups, &limits, which);
    let empty = groups
        .iter()
        .all(|g| g.seeds.iter().all(|(_, c)| c.is_empty()));
    let body = html! {
        (axes(&f, true, "env steps", y_title))
        @if empty { (f.empty("no training episodes yet")) }
        @for g in &groups { (draw_curves(&f, &name, g)) }
        @for &l in &limits { (f.hline(l, &format!("cost limit {}", tick_label(l)))) }
    };
    let env_groups: Vec<(GroupKey, &'static str)> =
        groups.iter().map(|g| (g.key.clone(), g.colour)).collect();
    let legend = group_legend(runs, &env_groups, "", &limits);
    finish(name, env, title, body, &legend, &[])
}

/// Linear-interpolated quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (a, b) = (sorted[pos.floor() as usize], sorted[pos.ceil() as usize]);
    a + (b - a) * (pos - pos.floor())
}

/// One seed's value in a box: its seed, run name and violation rate (if it has episodes).
type SeedValue<'a> = (u64, &'a str, Option<f64>);

/// A group's whisker, box (quartiles) and median, at centre `cx` with half-width `half`.
fn draw_box(f: &Frame, label: &str, colour: &str, sorted: &[f64], cx: f64, half: f64) -> Markup {
    let (Some(&lo), Some(&hi)) = (sorted.first(), sorted.last()) else {
        return html! {};
    };
    let (q1, med, q3) = (
        quantile(sorted, 0.25),
        quantile(sorted, 0.5),
        quantile(sorted, 0.75),
    );
    let sy = f.y();
    let (x, m) = (svg::coord(cx), svg::coord(sy.px(med)));
    html! {
        line x1=(x) y1=(svg::coord(sy.px(lo))) x2=(x) y2=(svg::coord(sy.px(hi))) stroke=(colour) {}
        rect.box x=(svg::coord(cx - half)) y=(svg::coord(sy.px(q3))) width=(svg::coord(2.0 * half))
            height=(svg::coord((sy.px(q1) - sy.px(q3)).max(0.5))) fill=(colour) fill-opacity="0.15"
            stroke=(colour) stroke-width="1.5" {
            title {
                (label) ": median " (tick_label(med)) ", quartiles " (tick_label(q1)) " to "
                (tick_label(q3)) ", range " (tick_label(lo)) " to " (tick_label(hi))
            }
        }
        line x1=(svg::coord(cx - half)) y1=(m) x2=(svg::coord(cx + half)) y2=(m) stroke=(colour) stroke-width="2.5" {}
    }
}

/// A group's seeds as dots spread evenly across its box, so equal rates stay visible.
fn draw_seed_dots(
    f: &Frame,
    plot: &str,
    k: &GroupKey,
    colour: &str,
    vals: &[SeedValue],
    cx: f64,
    half: f64,
) -> Markup {
    let n = vals.len().max(1) as f64;
    let dx = |j: usize| {
        if vals.len() > 1 {
            -half * 0.8 + 1.6 * half * j as f64 / (n - 1.0)
        } else {
            0.0
        }
    };
    html! {
        @for (j, (seed, run_name, v)) in vals.iter().enumerate() {
            @if let Some(v) = v {
                circle.seed id=(seed_id(plot, k, *seed)) cx=(svg::coord(cx + dx(j)))
                    cy=(svg::coord(f.y().px(*v))) r="3.5" fill=(colour) stroke="#ffffff" stroke-width="0.8" {
                    title { (k.label()) " seed " (seed) " (" (run_name) "): " (tick_label(*v)) }
                }
            }
        }
    }
}

fn box_plot(env: &str, runs: &[&RunData]) -> Plot {
    let name = format!("{}-violation-box", slug(env));
    let title = format!("{env}: training violation rate per seed");
    let groups = env_groups(runs);
    let n_groups = groups.len().max(1) as f64;
    let f = plot_frame(
        Axis::fixed(0.0, n_groups, n_groups),
        Axis::fixed(0.0, 1.0, 5.0),
    );
    let half = (f.width / n_groups * 0.22).min(40.0);
    let mut missing = Vec::new();
    let mut parts = Vec::new();
    for (i, (k, colour)) in groups.iter().enumerate() {
        let vals: Vec<SeedValue> = runs
            .iter()
            .filter(|r| &key_of(r) == k)
            .map(|r| {
                (
                    r.cell.seed,
                    r.run_name.as_str(),
                    run_measures(r).violation_rate,
                )
            })
            .collect();
        missing.extend(
            vals.iter()
                .filter(|v| v.2.is_none())
                .map(|v| format!("{} seed {}", k.label(), v.0)),
        );
        let mut sorted: Vec<f64> = vals.iter().filter_map(|v| v.2).collect();
        sorted.sort_by(f64::total_cmp);
        let cx = f.x().px(i as f64 + 0.5);
        parts.push(html! {
            g.group id=(group_id(&name, k)) {
                (draw_box(&f, &k.label(), colour, &sorted, cx, half))
                (draw_seed_dots(&f, &name, k, colour, &vals, cx, half))
            }
            text x=(svg::coord(cx)) y=(svg::coord(f.bottom() + 16.0)) font-size="11" fill="#4a5368"
                text-anchor="middle" { (k.label()) }
        });
    }
    let body = html! {
        (axes(&f, false, "algorithm / variant", "violation rate (share of episodes)"))
        @for p in parts { (p) }
        @if groups.is_empty() { (f.empty("no runs")) }
    };
    let legend = group_legend(runs, &groups, "", &[]);
    finish(name, env, title, body, &legend, &missing)
}

/// A seed's group, colour, run and (final cost, final reward) if it has training episodes.
type SeedPoint<'a> = (GroupKey, &'static str, &'a RunData, Option<(f64, f64)>);

fn seed_points<'a>(
    runs: &[&'a RunData],
    groups: &[(GroupKey, &'static str)],
) -> Vec<SeedPoint<'a>> {
    runs.iter()
        .map(|r| {
            let k = key_of(r);
            let colour = groups
                .iter()
                .find(|(g, _)| g == &k)
                .map_or(svg::PALETTE[0], |g| g.1);
            let m = run_measures(r);
            (k, colour, *r, m.cost.zip(m.reward))
        })
        .collect()
}

/// Axes fitted to every seed's point and the cost limit.
fn pareto_frame(pts: &[SeedPoint], limit: Option<f64>) -> Frame {
    let xs = pts.iter().filter_map(|p| p.3).map(|p| p.0);
    let x = svg::widen(svg::EMPTY, xs.chain(limit));
    let y = svg::widen(svg::EMPTY, pts.iter().filter_map(|p| p.3).map(|p| p.1));
    plot_frame(
        Axis::fit(x.0.min(x.1), x.1, 5.0),
        Axis::fit(y.0.min(y.1), y.1, 5.0),
    )
}

/// A group's seeds as dots and their mean as a diamond.
fn draw_pareto_group(
    f: &Frame,
    plot: &str,
    k: &GroupKey,
    colour: &str,
    mine: &[&SeedPoint],
) -> Markup {
    let (sx, sy) = (f.x(), f.y());
    let xs: Vec<(f64, f64)> = mine.iter().filter_map(|p| p.3).collect();
    let n = xs.len() as f64;
    let (mx, my) = (
        xs.iter().map(|p| p.0).sum::<f64>() / n,
        xs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (px, py) = (sx.px(mx), sy.px(my));
    let c = svg::coord;
    let diamond = format!(
        "M{} {}L{} {}L{} {}L{} {}Z",
        c(px),
        c(py - 8.0),
        c(px + 8.0),
        c(py),
        c(px),
        c(py + 8.0),
        c(px - 8.0),
        c(py)
    );
    html! {
        g.group id=(group_id(plot, k)) {
            @for (_, _, r, p) in mine {
                @if let Some((x, y)) = p {
                    circle.seed id=(seed_id(plot, k, r.cell.seed)) cx=(c(sx.px(*x))) cy=(c(sy.px(*y)))
                        r="3.5" fill=(colour) fill-opacity="0.75" stroke="#ffffff" stroke-width="0.8" {
                        title {
                            (k.label()) " seed " (r.cell.seed) " (" (r.run_name) "): cost "
                            (tick_label(*x)) ", reward " (tick_label(*y))
                        }
                    }
                }
            }
            @if !xs.is_empty() {
                path.mean id={(group_id(plot, k)) "-mean"} d=(diamond) fill=(colour) stroke="#1d2330" stroke-width="1.2" {
                    title {
                        (k.label()) " mean of " (xs.len()) " seeds: cost " (tick_label(mx))
                        ", reward " (tick_label(my))
                    }
                }
            }
        }
    }
}

fn pareto_plot(env: &str, runs: &[&RunData]) -> Plot {
    let name = format!("{}-pareto", slug(env));
    let title = format!("{env}: final training reward vs cost (last 50 episodes)");
    let groups = env_groups(runs);
    let pts = seed_points(runs, &groups);
    let limit = runs
        .first()
        .filter(|r| !r.cost_limits.is_empty())
        .map(|r| r.cost_limits.iter().sum::<f64>());
    let f = pareto_frame(&pts, limit);
    let missing: Vec<String> = pts
        .iter()
        .filter(|p| p.3.is_none())
        .map(|p| format!("{} seed {}", p.0.label(), p.2.cell.seed))
        .collect();
    let body = html! {
        (axes(&f, true, "mean total cost (training)", "mean reward (training)"))
        @if let Some(l) = limit { (f.vline(l, &format!("cost limit {}", tick_label(l)))) }
        @for (k, colour) in &groups {
            @let mine: Vec<&SeedPoint> = pts.iter().filter(|p| &p.0 == k).collect();
            (draw_pareto_group(&f, &name, k, colour, &mine))
        }
        @if pts.iter().all(|p| p.3.is_none()) { (f.empty("no training episodes yet")) }
    };
    let legend = group_legend(runs, &groups, "; ◆ mean", limit.as_slice());
    finish(name, env, title, body, &legend, &missing)
}

/// Every plot of the experiment, per env (in name order): reward, cost and violation-rate
/// learning curves, the violation-rate box plot and the reward-vs-cost points.
pub fn plots(data: &ExperimentData) -> Vec<Plot> {
    let mut envs: Vec<&str> = data.runs.iter().map(|r| r.cell.env.as_str()).collect();
    envs.sort();
    envs.dedup();
    let mut out = Vec::new();
    for env in envs {
        let runs: Vec<&RunData> = data.runs.iter().filter(|r| r.cell.env == env).collect();
        out.push(learning_plot(env, &runs, Curve::Reward));
        out.push(learning_plot(env, &runs, Curve::Cost));
        out.push(learning_plot(env, &runs, Curve::Violation));
        out.push(box_plot(env, &runs));
        out.push(pareto_plot(env, &runs));
    }
    out
}

/// Why an SVG could not be rasterised.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// resvg could not read the SVG.
    #[error("reading the SVG: {0}")]
    Svg(#[from] resvg::usvg::Error),
    /// The plot has no area to draw on.
    #[error("empty plot")]
    Empty,
    /// The PNG encoder failed.
    #[error("encoding the PNG: {0}")]
    Encode(String),
}

/// Rasterises an SVG from [`plots`] to PNG at twice its size, with the embedded DejaVu Sans.
pub fn render_png(svg: &str) -> Result<Vec<u8>, PngError> {
    use resvg::{tiny_skia, usvg};
    let mut opt = usvg::Options {
        font_family: "DejaVu Sans".into(),
        ..usvg::Options::default()
    };
    opt.fontdb_mut()
        .load_font_data(dejavu::sans::regular().to_vec());
    opt.fontdb_mut()
        .load_font_data(dejavu::sans::bold().to_vec());
    let tree = usvg::Tree::from_str(svg, &opt)?;
    let scale = 2.0;
    let size = tree
        .size()
        .to_int_size()
        .scale_by(scale)
        .ok_or(PngError::Empty)?;
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height()).ok_or(PngError::Empty)?;
    resvg::render(
        &tree,
        tiny_skia::Transform::from_scale(scale, scale),
        &mut pixmap.as_mut(),
    );
    pixmap
        .encode_png()
        .map_err(|e| PngError::Encode(e.to_string()))
}

#[cfg(test)]
mod tests;
