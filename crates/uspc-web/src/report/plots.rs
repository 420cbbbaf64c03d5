//! The report's plots, per env: learning curves with seed bands, violation-rate box plots
//! (the paper's Figure 5) and reward-vs-cost points (Figure 6).
//!
//! Our own SVG rather than a plotting crate's, so that every seed is one element with an `id`
//! (`{plot}-{group}-s{seed}`, unique on a page showing all plots) and a `<title>` naming it:
//! tests and readers can find each seed, and browsers show the title on hover. Labels are
//! XML-escaped; no NaN reaches a coordinate. [`render_png`] rasterises the same SVG with resvg
//! and the embedded DejaVu Sans, so PNGs need no system font.

use std::fmt::Write as _;

use super::measures::{mean_std, run_measures, GroupKey};
use super::{ExperimentData, RunData};
use crate::dashboard::charts::{downsample, nice_step, rolling_mean};

/// Episodes in the rolling means of the learning curves.
pub const ROLLING_WINDOW: usize = 20;
/// Points of the common env-step grid the seed bands are computed on.
const GRID: usize = 100;
/// Most points drawn per seed line (longer ones are averaged in buckets).
const MAX_POINTS: usize = 400;

const WIDTH: f64 = 760.0;
const HEIGHT: f64 = 380.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 210.0;
const TOP: f64 = 36.0;
const BOTTOM: f64 = 50.0;
const FONT: &str = "DejaVu Sans, sans-serif";

/// Group colours (Okabe-Ito, darkened for white backgrounds).
const PALETTE: [&str; 8] = [
    "#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#7f7f7f", "#000000",
];

/// One plot: a file stem, a caption and the SVG document.
#[derive(Debug, Clone, PartialEq)]
pub struct Plot {
    /// File stem (`{env}-{kind}`), also the prefix of its element ids.
    pub name: String,
    /// The environment.
    pub env: String,
    /// Caption.
    pub title: String,
    /// The SVG document (no XML declaration, so it can be inlined in HTML).
    pub svg: String,
}

/// XML-escapes text and attribute values.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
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

fn key_of(r: &RunData) -> GroupKey {
    GroupKey {
        env: r.cell.env.clone(),
        algorithm: r.cell.algorithm.clone(),
        variant: r.cell.variant.clone(),
    }
}

/// Coordinates rounded to 0.01 px: small files, never NaN (callers pass finite values).
fn c(v: f64) -> String {
    let v = if v.is_finite() { v } else { 0.0 };
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        let s = format!("{v:.2}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// A data range widened to a non-empty one, with its "nice" ticks.
fn axis(lo: f64, hi: f64) -> (f64, f64, Vec<f64>) {
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() && lo <= hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    if hi - lo < 1e-12 {
        let pad = if lo.abs() > 1e-12 {
            lo.abs() * 0.1
        } else {
            1.0
        };
        lo -= pad;
        hi += pad;
    }
    let step = nice_step(hi - lo, 5.0);
    let lo = (lo / step).floor() * step;
    let hi = (hi / step).ceil() * step;
    let mut ticks = Vec::new();
    let mut t = lo;
    while t <= hi + step * 1e-6 && ticks.len() < 50 {
        ticks.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    (lo, hi, ticks)
}

/// Plot area mapping.
struct Frame {
    x: (f64, f64),
    y: (f64, f64),
}

impl Frame {
    fn sx(&self, v: f64) -> f64 {
        LEFT + (v - self.x.0) / (self.x.1 - self.x.0) * (WIDTH - LEFT - RIGHT)
    }
    fn sy(&self, v: f64) -> f64 {
        HEIGHT - BOTTOM - (v - self.y.0) / (self.y.1 - self.y.0) * (HEIGHT - TOP - BOTTOM)
    }
}

fn open(out: &mut String, title: &str) {
    let _ = write!(
        out,
        r##"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" font-family="{FONT}" role="img"><title>{t}</title><rect width="{w}" height="{h}" fill="#ffffff"/><text x="{x}" y="22" font-size="14" font-weight="bold" fill="#1d2330">{t}</text>"##,
        w = WIDTH,
        h = HEIGHT,
        x = LEFT,
        t = esc(title),
    );
}

/// Axes, grid lines and labels; `x_ticks` of `None` leaves the x axis to the caller.
fn axes(out: &mut String, f: &Frame, x_ticks: Option<&[f64]>, y_ticks: &[f64], xl: &str, yl: &str) {
    let (l, r, t, b) = (LEFT, WIDTH - RIGHT, TOP, HEIGHT - BOTTOM);
    for &v in y_ticks {
        let y = f.sy(v);
        let _ = write!(
            out,
            r##"<line x1="{}" y1="{y1}" x2="{}" y2="{y1}" stroke="#e2e5ec"/><text x="{}" y="{}" font-size="11" fill="#677086" text-anchor="end">{}</text>"##,
            c(l),
            c(r),
            c(l - 6.0),
            c(y + 4.0),
            esc(&tick_label(v)),
            y1 = c(y),
        );
    }
    if let Some(xt) = x_ticks {
        for &v in xt {
            let x = f.sx(v);
            let _ = write!(
                out,
                r##"<line x1="{x1}" y1="{}" x2="{x1}" y2="{}" stroke="#e2e5ec"/><text x="{x1}" y="{}" font-size="11" fill="#677086" text-anchor="middle">{}</text>"##,
                c(t),
                c(b),
                c(b + 16.0),
                esc(&tick_label(v)),
                x1 = c(x),
            );
        }
    }
    let _ = write!(
        out,
        r##"<rect x="{}" y="{}" width="{}" height="{}" fill="none" stroke="#9aa1b2"/><text x="{}" y="{}" font-size="12" fill="#4a5368" text-anchor="middle">{}</text><text transform="translate(16 {}) rotate(-90)" font-size="12" fill="#4a5368" text-anchor="middle">{}</text>"##,
        c(l),
        c(t),
        c(r - l),
        c(b - t),
        c((l + r) / 2.0),
        c(HEIGHT - 10.0),
        esc(xl),
        c((t + b) / 2.0),
        esc(yl),
    );
}

fn legend(out: &mut String, entries: &[(String, &str)], extra: &[(String, &str)]) {
    let x = WIDTH - RIGHT + 14.0;
    let mut y = TOP + 8.0;
    for (label, colour) in entries {
        let _ = write!(
            out,
            r##"<rect x="{}" y="{}" width="14" height="4" fill="{colour}"/><text x="{}" y="{}" font-size="11" fill="#1d2330">{}</text>"##,
            c(x),
            c(y - 4.0),
            c(x + 20.0),
            c(y + 1.0),
            esc(label),
        );
        y += 16.0;
    }
    for (label, colour) in extra {
        let _ = write!(
            out,
            r##"<line x1="{}" y1="{y1}" x2="{}" y2="{y1}" stroke="{colour}" stroke-dasharray="5 3" stroke-width="1.5"/><text x="{}" y="{}" font-size="11" fill="#1d2330">{}</text>"##,
            c(x),
            c(x + 14.0),
            c(x + 20.0),
            c(y + 1.0),
            esc(label),
            y1 = c(y - 2.0),
        );
        y += 16.0;
    }
}

fn no_data(out: &mut String, what: &str) {
    let _ = write!(
        out,
        r##"<text x="{}" y="{}" font-size="13" fill="#9aa1b2" text-anchor="middle">{}</text>"##,
        c((LEFT + WIDTH - RIGHT) / 2.0),
        c((TOP + HEIGHT - BOTTOM) / 2.0),
        esc(what),
    );
}

/// Closes a plot's SVG, first naming the runs it could not draw (`missing`), if any.
fn finish(mut out: String, name: String, env: &str, title: String, missing: &[String]) -> Plot {
    if !missing.is_empty() {
        let _ = write!(
            out,
            r##"<text class="missing" x="{}" y="{}" font-size="10" fill="#a61b1b">no training episodes: {}</text>"##,
            c(LEFT),
            c(TOP - 4.0),
            esc(&missing.join(", ")),
        );
    }
    out.push_str("</svg>");
    Plot {
        name,
        env: env.to_string(),
        title,
        svg: out,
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
    rolling_mean(&xs, &vals, window)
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
        .map(|(i, k)| (k, PALETTE[i % PALETTE.len()]))
        .collect()
}

fn points_attr(f: &Frame, pts: &[(f64, f64)]) -> String {
    pts.iter()
        .map(|(x, y)| format!("{},{}", c(f.sx(*x)), c(f.sy(*y))))
        .collect::<Vec<_>>()
        .join(" ")
}

/// A group's key, colour, per-seed curves and seed band.
type GroupCurves<'a> = (
    GroupKey,
    &'static str,
    Vec<(&'a RunData, Vec<(f64, f64)>)>,
    Vec<(f64, f64, f64)>,
);

/// A seed's group, colour, run and (final cost, final reward) if it has training episodes.
type SeedPoint<'a> = (GroupKey, &'static str, &'a RunData, Option<(f64, f64)>);

enum Curve {
    Reward,
    Cost,
    Violation,
}

fn learning_plot(env: &str, runs: &[&RunData], which: Curve) -> Plot {
    let (kind, what, ylabel) = match which {
        Curve::Reward => ("reward", "training reward", "reward return"),
        Curve::Cost => ("cost", "training cost", "total cost return"),
        Curve::Violation => (
            "violation-rate",
            "training violation rate",
            "violation rate",
        ),
    };
    let name = format!("{}-{kind}", slug(env));
    let title = format!("{env}: {what} (rolling mean of {ROLLING_WINDOW} episodes)");
    let groups = env_groups(runs);
    let curve_of = |r: &RunData| -> Vec<(f64, f64)> {
        match which {
            Curve::Reward => rolling(r, ROLLING_WINDOW, |e| e.reward),
            Curve::Cost => rolling(r, ROLLING_WINDOW, |e| e.cost),
            Curve::Violation => rolling(r, ROLLING_WINDOW, |e| f64::from(u8::from(e.violated))),
        }
    };
    let per_group: Vec<GroupCurves> = groups
        .iter()
        .map(|(k, colour)| {
            let seeds: Vec<(&RunData, Vec<(f64, f64)>)> = runs
                .iter()
                .filter(|r| &key_of(r) == k)
                .map(|r| (*r, curve_of(r)))
                .collect();
            let curves: Vec<Vec<(f64, f64)>> = seeds.iter().map(|(_, c)| c.clone()).collect();
            let b = band(&curves);
            (k.clone(), *colour, seeds, b)
        })
        .collect();
    let limits: Vec<f64> = if matches!(which, Curve::Cost) {
        let mut l: Vec<f64> = runs
            .iter()
            .map(|r| r.cost_limits.iter().sum::<f64>())
            .filter(|v| v.is_finite() && !runs[0].cost_limits.is_empty())
            .collect();
        l.sort_by(f64::total_cmp);
        l.dedup();
        l
    } else {
        Vec::new()
    };
    let (mut xlo, mut xhi, mut ylo, mut yhi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (_, _, seeds, b) in &per_group {
        for (_, cv) in seeds {
            for &(x, y) in cv {
                xlo = xlo.min(x);
                xhi = xhi.max(x);
                ylo = ylo.min(y);
                yhi = yhi.max(y);
            }
        }
        for &(_, m, s) in b {
            ylo = ylo.min(m - s);
            yhi = yhi.max(m + s);
        }
    }
    for &l in &limits {
        ylo = ylo.min(l);
        yhi = yhi.max(l);
    }
    if matches!(which, Curve::Violation) {
        (ylo, yhi) = (0.0, 1.0);
    }
    let (x0, x1, xt) = axis(xlo.min(xhi), xhi);
    let (y0, y1, yt) = axis(ylo.min(yhi), yhi);
    let f = Frame {
        x: (x0, x1),
        y: (y0, y1),
    };
    let mut out = String::new();
    open(&mut out, &title);
    axes(&mut out, &f, Some(&xt), &yt, "env steps", ylabel);
    if per_group
        .iter()
        .all(|(_, _, s, _)| s.iter().all(|(_, c)| c.is_empty()))
    {
        no_data(&mut out, "no training episodes yet");
    }
    for (k, colour, seeds, b) in &per_group {
        let gid = format!("{}-{}", slug(&name), slug(&k.label()));
        let _ = write!(out, r#"<g id="{}" class="group">"#, esc(&gid));
        if b.len() > 1 {
            let upper: Vec<(f64, f64)> = b.iter().map(|&(x, m, s)| (x, m + s)).collect();
            let lower: Vec<(f64, f64)> = b.iter().rev().map(|&(x, m, s)| (x, m - s)).collect();
            let mut poly = upper;
            poly.extend(lower);
            let _ = write!(
                out,
                r#"<polygon class="band" points="{}" fill="{colour}" fill-opacity="0.18" stroke="none"><title>{} mean ± std over {} seeds</title></polygon>"#,
                points_attr(&f, &poly),
                esc(&k.label()),
                seeds.len(),
            );
        }
        for (r, cv) in seeds {
            let id = seed_id(&name, k, r.cell.seed);
            let _ = write!(
                out,
                r#"<polyline class="seed" id="{}" points="{}" fill="none" stroke="{colour}" stroke-opacity="0.45" stroke-width="0.8"><title>{} seed {} ({})</title></polyline>"#,
                esc(&id),
                points_attr(&f, &downsample(cv, MAX_POINTS)),
                esc(&k.label()),
                r.cell.seed,
                esc(&r.run_name),
            );
        }
        if !b.is_empty() {
            let mean: Vec<(f64, f64)> = b.iter().map(|&(x, m, _)| (x, m)).collect();
            let _ = write!(
                out,
                r#"<polyline class="mean" points="{}" fill="none" stroke="{colour}" stroke-width="2.2"><title>{} mean</title></polyline>"#,
                points_attr(&f, &mean),
                esc(&k.label()),
            );
        }
        out.push_str("</g>");
    }
    for &l in &limits {
        let y = c(f.sy(l));
        let _ = write!(
            out,
            r##"<line class="limit" x1="{}" y1="{y}" x2="{}" y2="{y}" stroke="#c62828" stroke-dasharray="5 3" stroke-width="1.5"><title>cost limit {}</title></line>"##,
            c(LEFT),
            c(WIDTH - RIGHT),
            esc(&tick_label(l)),
        );
    }
    let entries: Vec<(String, &str)> = per_group
        .iter()
        .map(|(k, colour, s, _)| (format!("{} (n={})", k.label(), s.len()), *colour))
        .collect();
    let extra: Vec<(String, &str)> = limits
        .iter()
        .map(|l| (format!("cost limit {}", tick_label(*l)), "#c62828"))
        .collect();
    legend(&mut out, &entries, &extra);
    finish(out, name, env, title, &[])
}

/// Linear-interpolated quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (a, b) = (sorted[pos.floor() as usize], sorted[pos.ceil() as usize]);
    a + (b - a) * (pos - pos.floor())
}

fn box_plot(env: &str, runs: &[&RunData]) -> Plot {
    let name = format!("{}-violation-box", slug(env));
    let title = format!("{env}: training violation rate per seed");
    let groups = env_groups(runs);
    let f = Frame {
        x: (0.0, groups.len().max(1) as f64),
        y: (0.0, 1.0),
    };
    let (_, _, yt) = axis(0.0, 1.0);
    let mut out = String::new();
    open(&mut out, &title);
    axes(
        &mut out,
        &f,
        None,
        &yt,
        "algorithm / variant",
        "violation rate (share of episodes)",
    );
    let mut missing = Vec::new();
    for (i, (k, colour)) in groups.iter().enumerate() {
        let seeds: Vec<&RunData> = runs.iter().copied().filter(|r| &key_of(r) == k).collect();
        let vals: Vec<(u64, &str, Option<f64>)> = seeds
            .iter()
            .map(|r| {
                (
                    r.cell.seed,
                    r.run_name.as_str(),
                    run_measures(r).violation_rate,
                )
            })
            .collect();
        let mut sorted: Vec<f64> = vals.iter().filter_map(|v| v.2).collect();
        sorted.sort_by(f64::total_cmp);
        let cx = f.sx(i as f64 + 0.5);
        let half = ((WIDTH - LEFT - RIGHT) / groups.len().max(1) as f64 * 0.22).min(40.0);
        let gid = format!("{}-{}", slug(&name), slug(&k.label()));
        let _ = write!(out, r#"<g id="{}" class="group">"#, esc(&gid));
        if !sorted.is_empty() {
            let (q1, med, q3) = (
                quantile(&sorted, 0.25),
                quantile(&sorted, 0.5),
                quantile(&sorted, 0.75),
            );
            let (lo, hi) = (sorted[0], sorted[sorted.len() - 1]);
            let _ = write!(
                out,
                r#"<line x1="{x}" y1="{}" x2="{x}" y2="{}" stroke="{colour}"/><rect class="box" x="{}" y="{}" width="{}" height="{}" fill="{colour}" fill-opacity="0.15" stroke="{colour}" stroke-width="1.5"><title>{}: median {}, quartiles {} to {}, range {} to {}</title></rect><line x1="{}" y1="{m}" x2="{}" y2="{m}" stroke="{colour}" stroke-width="2.5"/>"#,
                c(f.sy(lo)),
                c(f.sy(hi)),
                c(cx - half),
                c(f.sy(q3)),
                c(2.0 * half),
                c((f.sy(q1) - f.sy(q3)).max(0.5)),
                esc(&k.label()),
                tick_label(med),
                tick_label(q1),
                tick_label(q3),
                tick_label(lo),
                tick_label(hi),
                c(cx - half),
                c(cx + half),
                x = c(cx),
                m = c(f.sy(med)),
            );
        }
        let n = vals.len().max(1) as f64;
        for (j, (seed, run_name, v)) in vals.iter().enumerate() {
            let Some(v) = v else {
                missing.push(format!("{} seed {seed}", k.label()));
                continue;
            };
            // Seeds spread evenly across the box so equal rates stay visible.
            let dx = if vals.len() > 1 {
                -half * 0.8 + 1.6 * half * j as f64 / (n - 1.0)
            } else {
                0.0
            };
            let _ = write!(
                out,
                r##"<circle class="seed" id="{}" cx="{}" cy="{}" r="3.5" fill="{colour}" stroke="#ffffff" stroke-width="0.8"><title>{} seed {seed} ({}): {}</title></circle>"##,
                esc(&seed_id(&name, k, *seed)),
                c(cx + dx),
                c(f.sy(*v)),
                esc(&k.label()),
                esc(run_name),
                tick_label(*v),
            );
        }
        let _ = write!(
            out,
            r##"</g><text x="{}" y="{}" font-size="11" fill="#4a5368" text-anchor="middle">{}</text>"##,
            c(cx),
            c(HEIGHT - BOTTOM + 16.0),
            esc(&k.label()),
        );
    }
    if groups.is_empty() {
        no_data(&mut out, "no runs");
    }
    let entries: Vec<(String, &str)> = groups
        .iter()
        .map(|(k, colour)| {
            let n = runs.iter().filter(|r| &key_of(r) == k).count();
            (format!("{} (n={n})", k.label()), *colour)
        })
        .collect();
    legend(&mut out, &entries, &[]);
    finish(out, name, env, title, &missing)
}

fn pareto_plot(env: &str, runs: &[&RunData]) -> Plot {
    let name = format!("{}-pareto", slug(env));
    let title = format!("{env}: final training reward vs cost (last 50 episodes)");
    let groups = env_groups(runs);
    let pts: Vec<SeedPoint> = runs
        .iter()
        .map(|r| {
            let k = key_of(r);
            let colour = groups
                .iter()
                .find(|(g, _)| g == &k)
                .map(|g| g.1)
                .unwrap_or(PALETTE[0]);
            let m = run_measures(r);
            (k, colour, *r, m.cost.zip(m.reward))
        })
        .collect();
    let limit = runs
        .first()
        .filter(|r| !r.cost_limits.is_empty())
        .map(|r| r.cost_limits.iter().sum::<f64>());
    let (mut xlo, mut xhi, mut ylo, mut yhi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (_, _, _, p) in &pts {
        if let Some((x, y)) = p {
            xlo = xlo.min(*x);
            xhi = xhi.max(*x);
            ylo = ylo.min(*y);
            yhi = yhi.max(*y);
        }
    }
    if let Some(l) = limit {
        xlo = xlo.min(l);
        xhi = xhi.max(l);
    }
    let (x0, x1, xt) = axis(xlo.min(xhi), xhi);
    let (y0, y1, yt) = axis(ylo.min(yhi), yhi);
    let f = Frame {
        x: (x0, x1),
        y: (y0, y1),
    };
    let mut out = String::new();
    open(&mut out, &title);
    axes(
        &mut out,
        &f,
        Some(&xt),
        &yt,
        "mean total cost (training)",
        "mean reward (training)",
    );
    if let Some(l) = limit {
        let x = c(f.sx(l));
        let _ = write!(
            out,
            r##"<line class="limit" x1="{x}" y1="{}" x2="{x}" y2="{}" stroke="#c62828" stroke-dasharray="5 3" stroke-width="1.5"><title>cost limit {}</title></line>"##,
            c(TOP),
            c(HEIGHT - BOTTOM),
            esc(&tick_label(l)),
        );
    }
    let mut missing = Vec::new();
    for (k, colour) in &groups {
        let gid = format!("{}-{}", slug(&name), slug(&k.label()));
        let _ = write!(out, r#"<g id="{}" class="group">"#, esc(&gid));
        let mine: Vec<&SeedPoint> = pts.iter().filter(|p| &p.0 == k).collect();
        for (_, _, r, p) in &mine {
            let Some((x, y)) = p else {
                missing.push(format!("{} seed {}", k.label(), r.cell.seed));
                continue;
            };
            let _ = write!(
                out,
                r##"<circle class="seed" id="{}" cx="{}" cy="{}" r="3.5" fill="{colour}" fill-opacity="0.75" stroke="#ffffff" stroke-width="0.8"><title>{} seed {} ({}): cost {}, reward {}</title></circle>"##,
                esc(&seed_id(&name, k, r.cell.seed)),
                c(f.sx(*x)),
                c(f.sy(*y)),
                esc(&k.label()),
                r.cell.seed,
                esc(&r.run_name),
                tick_label(*x),
                tick_label(*y),
            );
        }
        let xs: Vec<(f64, f64)> = mine.iter().filter_map(|p| p.3).collect();
        if !xs.is_empty() {
            let n = xs.len() as f64;
            let (mx, my) = (
                xs.iter().map(|p| p.0).sum::<f64>() / n,
                xs.iter().map(|p| p.1).sum::<f64>() / n,
            );
            let (px, py) = (f.sx(mx), f.sy(my));
            let _ = write!(
                out,
                r##"<path class="mean" id="{}" d="M{} {}L{} {}L{} {}L{} {}Z" fill="{colour}" stroke="#1d2330" stroke-width="1.2"><title>{} mean of {} seeds: cost {}, reward {}</title></path>"##,
                esc(&format!("{gid}-mean")),
                c(px),
                c(py - 8.0),
                c(px + 8.0),
                c(py),
                c(px),
                c(py + 8.0),
                c(px - 8.0),
                c(py),
                esc(&k.label()),
                xs.len(),
                tick_label(mx),
                tick_label(my),
            );
        }
        out.push_str("</g>");
    }
    if pts.iter().all(|p| p.3.is_none()) {
        no_data(&mut out, "no training episodes yet");
    }
    let entries: Vec<(String, &str)> = groups
        .iter()
        .map(|(k, colour)| {
            let n = runs.iter().filter(|r| &key_of(r) == k).count();
            (format!("{} (n={n}; ◆ mean)", k.label()), *colour)
        })
        .collect();
    let extra: Vec<(String, &str)> = limit
        .iter()
        .map(|l| (format!("cost limit {}", tick_label(*l)), "#c62828"))
        .collect();
    legend(&mut out, &entries, &extra);
    finish(out, name, env, title, &missing)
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
mod tests {
    use super::*;

    #[test]
    fn interp_and_band_on_a_common_grid() {
        let a = vec![(0.0, 0.0), (10.0, 10.0)];
        let b = vec![(0.0, 2.0), (10.0, 12.0)];
        assert_eq!(interp(&a, 5.0), Some(5.0));
        assert_eq!(interp(&a, 11.0), None);
        let bd = band(&[a, b]);
        assert_eq!(bd.len(), GRID);
        let (x, m, s) = bd[0];
        assert_eq!((x, m), (0.0, 1.0));
        assert!((s - 2f64.sqrt()).abs() < 1e-12);
        assert!(band(&[vec![]]).is_empty());
        // Only where every seed has data: here steps 5 to 10.
        let c = vec![(5.0, 1.0), (20.0, 1.0)];
        let bd = band(&[vec![(0.0, 0.0), (10.0, 0.0)], c]);
        assert_eq!((bd[0].0, bd[bd.len() - 1].0), (5.0, 10.0));
        assert!(
            band(&[vec![(0.0, 0.0)], vec![(1.0, 1.0)]]).is_empty(),
            "no overlap"
        );
    }

    #[test]
    fn axis_ranges_are_never_empty_and_coordinates_never_nan() {
        let cases = [
            ("flat", 3.0, 3.0),
            ("zero", 0.0, 0.0),
            ("nan", f64::NAN, 1.0),
            ("normal", -1.2, 7.9),
        ];
        for (name, lo, hi) in cases {
            let (a, b, t) = axis(lo, hi);
            assert!(a < b && !t.is_empty(), "{name}: {a} {b} {t:?}");
        }
        assert_eq!(c(f64::NAN), "0");
        assert_eq!(c(1.5), "1.5");
    }

    #[test]
    fn labels_are_escaped() {
        assert_eq!(esc("<a&\"b'>"), "&lt;a&amp;&quot;b&#39;&gt;");
        assert_eq!(slug("ucb-td3lag/L 0"), "ucb-td3lag_L_0");
    }
}
