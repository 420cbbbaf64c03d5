//! Server-side SVG line charts: axes with "nice" ticks, a legend, optional horizontal reference
//! lines (cost limits). Rendered through maud so every label is escaped; coordinates are plain
//! numbers formatted here. Non-finite points are dropped, so no NaN ever reaches the SVG.

use maud::{html, Markup};

/// Most points drawn per series; longer series are averaged down to this many buckets.
pub const MAX_POINTS: usize = 500;

/// Series colours (colour-blind-friendly Okabe-Ito order, darkened for white backgrounds).
const PALETTE: [&str; 8] = [
    "#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#7f7f7f", "#000000",
];

const WIDTH: f64 = 640.0;
const HEIGHT: f64 = 260.0;
const LEFT: f64 = 64.0;
const RIGHT: f64 = 16.0;
/// Plot top without legend rows; each legend row adds [`LEGEND_ROW`].
const TOP_BASE: f64 = 12.0;
const LEGEND_ROW: f64 = 16.0;
/// Approximate width of one legend character at 11 px (labels are measured, not rendered).
const LEGEND_CHAR: f64 = 6.4;
const BOTTOM: f64 = 40.0;

/// One line of a chart.
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// (x, y) points in x order; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series with this label and points.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
        }
    }
}

/// A horizontal reference line, e.g. a cost limit.
#[derive(Debug, Clone)]
pub struct HLine {
    /// Legend text.
    pub label: String,
    /// Its y value.
    pub y: f64,
}

/// A line chart description.
#[derive(Debug, Clone, Default)]
pub struct Chart {
    /// Title above the plot.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Lines, each in its own colour.
    pub series: Vec<Series>,
    /// Dashed red reference lines.
    pub hlines: Vec<HLine>,
    /// Fixed y range (e.g. [0, 1] for rates); otherwise fitted to the data.
    pub y_range: Option<(f64, f64)>,
}

/// Averages consecutive buckets so at most `max` points remain (the first and last buckets
/// keep the ends of the curve); non-finite points are dropped first.
pub fn downsample(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    let finite: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if max == 0 || finite.len() <= max {
        return finite;
    }
    let n = finite.len();
    (0..max)
        .filter_map(|b| {
            let lo = b * n / max;
            let hi = ((b + 1) * n / max).max(lo + 1).min(n);
            let bucket = finite.get(lo..hi)?;
            let k = bucket.len() as f64;
            let (sx, sy) = bucket
                .iter()
                .fold((0.0, 0.0), |(sx, sy), (x, y)| (sx + x, sy + y));
            Some((sx / k, sy / k))
        })
        .collect()
}

/// Rolling mean of `values` over the last `window` entries, paired with `xs`.
pub fn rolling_mean(xs: &[f64], values: &[f64], window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    let mut out = Vec::with_capacity(values.len());
    let mut sum = 0.0;
    for (i, (x, v)) in xs.iter().zip(values).enumerate() {
        sum += v;
        if i >= window {
            if let Some(old) = values.get(i - window) {
                sum -= old;
            }
        }
        let k = (i + 1).min(window) as f64;
        out.push((*x, sum / k));
    }
    out
}

/// A "nice" step (1, 2 or 5 times a power of ten) giving about `target` ticks over `span`
/// (the report's plots use it too).
pub(crate) fn nice_step(span: f64, target: f64) -> f64 {
    if !(span.is_finite() && span > 0.0) {
        return 1.0;
    }
    let raw = span / target;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.0 {
        2.0
    } else if norm < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// Axis range widened to whole steps, and the ticks inside it.
fn nice_axis(lo: f64, hi: f64, target: f64) -> (f64, f64, Vec<f64>) {
    let (mut lo, mut hi) = (lo, hi);
    if !(lo.is_finite() && hi.is_finite()) {
        lo = 0.0;
        hi = 1.0;
    }
    if hi - lo <= f64::EPSILON * lo.abs().max(1.0) {
        // One value (or a single point): centre it in a small range.
        let pad = if lo.abs() > 0.0 { lo.abs() * 0.1 } else { 1.0 };
        lo -= pad;
        hi += pad;
    }
    let step = nice_step(hi - lo, target);
    let lo = (lo / step).floor() * step;
    let hi = (hi / step).ceil() * step;
    let mut ticks = Vec::new();
    let mut i = 0.0;
    loop {
        let t = lo + i * step;
        if t > hi + step * 1e-9 || ticks.len() > 20 {
            break;
        }
        ticks.push(t);
        i += 1.0;
    }
    (lo, hi, ticks)
}

/// A tick label: short, without float noise (0.30000000000000004) or "-0".
pub fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a < 1e-12 {
        return "0".into();
    }
    if a >= 1e6 {
        return format!("{:.1}M", v / 1e6).replace(".0M", "M");
    }
    if a >= 1e4 {
        return format!("{:.0}k", v / 1e3);
    }
    if a >= 1e3 {
        return format!("{:.1}k", v / 1e3).replace(".0k", "k");
    }
    if a < 1e-3 {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

/// Renders the chart as an inline `<svg>` (responsive width, fixed aspect ratio).
pub fn render(chart: &Chart) -> Markup {
    // Downsampled points of each series, in series (colour) order.
    let series: Vec<Vec<(f64, f64)>> = chart
        .series
        .iter()
        .map(|s| downsample(&s.points, MAX_POINTS))
        .collect();
    let all = series.iter().flatten();
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in all {
        x_lo = x_lo.min(*x);
        x_hi = x_hi.max(*x);
        y_lo = y_lo.min(*y);
        y_hi = y_hi.max(*y);
    }
    let has_data = x_lo.is_finite();
    for h in chart.hlines.iter().filter(|h| h.y.is_finite()) {
        y_lo = y_lo.min(h.y);
        y_hi = y_hi.max(h.y);
    }
    if let Some((lo, hi)) = chart.y_range {
        y_lo = lo.min(if y_lo.is_finite() { y_lo } else { lo });
        y_hi = hi.max(if y_hi.is_finite() { y_hi } else { hi });
    }
    if !has_data {
        x_lo = 0.0;
        x_hi = 1.0;
    }
    if !(y_lo.is_finite() && y_hi.is_finite()) {
        y_lo = 0.0;
        y_hi = 1.0;
    }
    let (x_lo, x_hi, x_ticks) = nice_axis(x_lo, x_hi, 6.0);
    let (y_lo, y_hi, y_ticks) = if chart.y_range.is_some() && y_hi > y_lo {
        let step = nice_step(y_hi - y_lo, 5.0);
        let ticks = (0..=20)
            .map(|i| y_lo + f64::from(i) * step)
            .take_while(|t| *t <= y_hi + step * 1e-9)
            .collect();
        (y_lo, y_hi, ticks)
    } else {
        nice_axis(y_lo, y_hi, 5.0)
    };
    let plot_w = WIDTH - LEFT - RIGHT;
    let legend = legend_layout(&legend_items(chart), LEFT, LEFT + plot_w);
    let rows = legend.iter().map(|l| l.row + 1).max().unwrap_or(0);
    let top = TOP_BASE + rows as f64 * LEGEND_ROW;
    let plot_h = HEIGHT - top - BOTTOM;
    let sx = move |x: f64| LEFT + (x - x_lo) / (x_hi - x_lo) * plot_w;
    let sy = move |y: f64| top + plot_h - (y - y_lo) / (y_hi - y_lo) * plot_h;
    html! {
        figure.chart {
            figcaption { (chart.title) }
            svg xmlns="http://www.w3.org/2000/svg" viewBox={"0 0 " (WIDTH) " " (HEIGHT)}
                role="img" aria-label=(chart.title) preserveAspectRatio="xMidYMid meet" {
                rect x=(LEFT) y=(top) width=(plot_w) height=(plot_h) fill="#fbfbfd" stroke="#d0d4dc" {}
                @for t in &y_ticks {
                    line x1=(LEFT) x2=(LEFT + plot_w) y1=(fmt(sy(*t))) y2=(fmt(sy(*t))) stroke="#e6e8ee" {}
                    text x=(LEFT - 6.0) y=(fmt(sy(*t) + 4.0)) text-anchor="end" class="tick" { (tick_label(*t)) }
                }
                @for t in &x_ticks {
                    line x1=(fmt(sx(*t))) x2=(fmt(sx(*t))) y1=(top) y2=(top + plot_h) stroke="#eef0f4" {}
                    text x=(fmt(sx(*t))) y=(top + plot_h + 16.0) text-anchor="middle" class="tick" { (tick_label(*t)) }
                }
                text x=(LEFT + plot_w / 2.0) y=(HEIGHT - 6.0) text-anchor="middle" class="axis" { (chart.x_label) }
                text x="14" y=(top + plot_h / 2.0) text-anchor="middle" class="axis"
                    transform={"rotate(-90 14 " (fmt(top + plot_h / 2.0)) ")"} { (chart.y_label) }
                @for h in chart.hlines.iter().filter(|h| h.y.is_finite()) {
                    line x1=(LEFT) x2=(LEFT + plot_w) y1=(fmt(sy(h.y))) y2=(fmt(sy(h.y)))
                        stroke="#c62828" stroke-width="1.5" stroke-dasharray="6 4" {}
                }
                @for (i, pts) in series.iter().enumerate() {
                    @if pts.len() == 1 {
                        @if let Some((x, y)) = pts.first() {
                            circle cx=(fmt(sx(*x))) cy=(fmt(sy(*y))) r="3" fill=(color(i)) {}
                        }
                    } @else if pts.len() > 1 {
                        polyline fill="none" stroke=(color(i)) stroke-width="1.6" stroke-linejoin="round"
                            points=(polyline(pts, sx, sy)) {}
                    }
                }
                @if !has_data {
                    text x=(LEFT + plot_w / 2.0) y=(top + plot_h / 2.0) text-anchor="middle" class="empty" { "No data yet" }
                }
                // Legend above the plot, wrapped into rows that fit its width.
                @for l in &legend {
                    @let y = 8.0 + l.row as f64 * LEGEND_ROW;
                    @if l.dashed {
                        line x1=(fmt(l.x)) x2=(fmt(l.x + 18.0)) y1=(fmt(y)) y2=(fmt(y)) stroke=(l.color) stroke-width="2" stroke-dasharray="5 3" {}
                    } @else {
                        line x1=(fmt(l.x)) x2=(fmt(l.x + 18.0)) y1=(fmt(y)) y2=(fmt(y)) stroke=(l.color) stroke-width="3" {}
                    }
                    text x=(fmt(l.x + 22.0)) y=(fmt(y + 4.0)) class="legend" { (l.label) }
                }
            }
        }
    }
}

/// One legend entry and where it goes.
struct LegendItem {
    label: String,
    color: &'static str,
    dashed: bool,
    x: f64,
    row: usize,
}

/// Legend entries: one per series, then one per reference line.
fn legend_items(chart: &Chart) -> Vec<LegendItem> {
    let item = |label: &str, color, dashed| LegendItem {
        label: truncate(label, 40),
        color,
        dashed,
        x: 0.0,
        row: 0,
    };
    chart
        .series
        .iter()
        .enumerate()
        .map(|(i, s)| item(&s.label, color(i), false))
        .chain(chart.hlines.iter().map(|h| item(&h.label, "#c62828", true)))
        .collect()
}

/// Places entries left to right from `left`, starting a new row where one would pass `right`.
fn legend_layout(items: &[LegendItem], left: f64, right: f64) -> Vec<LegendItem> {
    let (mut x, mut row) = (left, 0usize);
    items
        .iter()
        .map(|it| {
            let w = 22.0 + it.label.chars().count() as f64 * LEGEND_CHAR + 16.0;
            if x > left && x + w > right {
                x = left;
                row += 1;
            }
            let placed = LegendItem {
                label: it.label.clone(),
                color: it.color,
                dashed: it.dashed,
                x,
                row,
            };
            x += w;
            placed
        })
        .collect()
}

/// The colour of series `i`.
fn color(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()]
}

/// A coordinate with two decimals (keeps the SVG small).
fn fmt(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "0".into()
    }
}

fn polyline(pts: &[(f64, f64)], sx: impl Fn(f64) -> f64, sy: impl Fn(f64) -> f64) -> String {
    let mut s = String::with_capacity(pts.len() * 14);
    for (x, y) in pts {
        if !s.is_empty() {
            s.push(' ');
        }
        s.push_str(&fmt(sx(*x)));
        s.push(',');
        s.push_str(&fmt(sy(*y)));
    }
    s
}

/// At most `max` characters, with an ellipsis when cut (legend space is fixed).
fn truncate(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(max.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsample_bounds_points_and_drops_nan() {
        let pts: Vec<(f64, f64)> = (0..2000)
            .map(|i| (f64::from(i), f64::from(i % 7)))
            .collect();
        let d = downsample(&pts, 500);
        assert_eq!(d.len(), 500);
        assert!(d.iter().all(|(x, y)| x.is_finite() && y.is_finite()));
        let with_nan = vec![(0.0, f64::NAN), (1.0, 2.0)];
        assert_eq!(downsample(&with_nan, 500), vec![(1.0, 2.0)]);
    }

    #[test]
    fn rolling_mean_uses_the_window() {
        let xs = [1.0, 2.0, 3.0, 4.0];
        let vs = [1.0, 0.0, 1.0, 1.0];
        let r = rolling_mean(&xs, &vs, 2);
        assert_eq!(r, vec![(1.0, 1.0), (2.0, 0.5), (3.0, 0.5), (4.0, 1.0)]);
    }

    #[test]
    fn charts_with_zero_or_one_point_render_without_nan() {
        for pts in [vec![], vec![(5.0, 0.25)]] {
            let c = Chart {
                title: "t".into(),
                series: vec![Series::new("s", pts)],
                hlines: vec![HLine {
                    label: "limit".into(),
                    y: 0.1,
                }],
                ..Chart::default()
            };
            let svg = render(&c).into_string();
            assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
        }
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick_label(0.30000000000000004), "0.3");
        assert_eq!(tick_label(-0.0), "0");
        assert_eq!(tick_label(2000.0), "2k");
        assert_eq!(tick_label(25000.0), "25k");
    }
}
