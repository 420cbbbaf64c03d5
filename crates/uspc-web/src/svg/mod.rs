//! The one chart engine: SVG through maud (every label escaped), for the dashboard's charts
//! and the report's plots alike. Callers describe a chart (its data, [`Axis`] ranges and
//! [`Legend`]); this module owns the colours, the tick rule, the mapping from data to pixels
//! ([`Scale`], [`Frame`]) and the drawing of grids, legends, lines and bands. No NaN reaches
//! an attribute: non-finite values are dropped or drawn as 0, and bands are clipped to the
//! plot area.

mod legend;
mod series;

use maud::{html, Markup};

pub use legend::{Legend, LegendEntry, Mark, ROW as LEGEND_ROW};
pub use series::{downsample, rolling_mean};

/// Series colours (colour-blind-friendly Okabe-Ito order, darkened for white backgrounds).
pub const PALETTE: [&str; 8] = [
    "#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#7f7f7f", "#000000",
];

/// Reference lines (cost limits), dashed.
pub const LIMIT_COLOUR: &str = "#c62828";

/// Replay pictures: a step that cost something (the path and its points), in red.
pub const COST_COLOUR: &str = "#d62728";

/// Replay pictures: hazard discs.
pub const HAZARD_COLOUR: &str = "#cc79a7";

/// Replay pictures: goal discs.
pub const GOAL_COLOUR: &str = "#009e73";

/// Replay pictures: the current-step marker (a ring, so the point under it stays visible).
pub const MARKER_COLOUR: &str = "#e69f00";

/// Replay pictures: regions where any step costs (walls, the half-plane above a boundary).
pub const UNSAFE_FILL: &str = "#f6d5d5";

/// The font the report's files name, which the PNG renderer embeds.
pub const FONT: &str = "DejaVu Sans, sans-serif";

/// The colour of series `i`.
pub fn colour(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()]
}

/// A coordinate with at most two decimals (keeps the SVG small); non-finite values are 0.
pub fn coord(v: f64) -> String {
    let v = if v.is_finite() { v } else { 0.0 };
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// A tick or value label: short, without float noise (0.30000000000000004) or "-0":
/// `1.5k`, `25k`, `1.2M`, `0.35`, `1.0e-4`.
pub fn tick_label(v: f64) -> String {
    let a = v.abs();
    if !v.is_finite() {
        return "—".into();
    }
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
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// A range holding nothing, for [`widen`] to start from.
pub const EMPTY: (f64, f64) = (f64::INFINITY, f64::NEG_INFINITY);

/// The smallest range holding `range` and every one of `values`.
pub fn widen(range: (f64, f64), values: impl IntoIterator<Item = f64>) -> (f64, f64) {
    values
        .into_iter()
        .fold(range, |(lo, hi), v| (lo.min(v), hi.max(v)))
}

/// A "nice" step (1, 2 or 5 times a power of ten) giving about `target` ticks over `span`.
pub fn nice_step(span: f64, target: f64) -> f64 {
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

/// An axis: its data range and the ticks inside it. Never empty, never NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// The range's low end.
    pub lo: f64,
    /// The range's high end (> `lo`).
    pub hi: f64,
    /// Tick values, ascending, inside `[lo, hi]`.
    pub ticks: Vec<f64>,
}

impl Axis {
    /// The data range `[lo, hi]` widened to whole "nice" steps (about `target` ticks). A
    /// single value is centred in a small range; no data gives `[0, 1]`.
    pub fn fit(lo: f64, hi: f64, target: f64) -> Axis {
        let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() && lo <= hi {
            (lo, hi)
        } else {
            (0.0, 1.0)
        };
        if hi - lo <= f64::EPSILON * lo.abs().max(1.0) {
            let pad = if lo.abs() > 1e-12 {
                lo.abs() * 0.1
            } else {
                1.0
            };
            lo -= pad;
            hi += pad;
        }
        let step = nice_step(hi - lo, target);
        Axis::stepped((lo / step).floor() * step, (hi / step).ceil() * step, step)
    }

    /// Exactly `[lo, hi]` (e.g. `[0, 1]` for a rate), ticks every "nice" step from `lo`.
    pub fn fixed(lo: f64, hi: f64, target: f64) -> Axis {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Axis::fit(lo, hi, target);
        }
        Axis::stepped(lo, hi, nice_step(hi - lo, target))
    }

    fn stepped(lo: f64, hi: f64, step: f64) -> Axis {
        let ticks = (0..=50)
            .map(|i| lo + f64::from(i) * step)
            .take_while(|t| *t <= hi + step * 1e-9)
            .map(|t| if t.abs() < step * 1e-9 { 0.0 } else { t })
            .collect();
        Axis { lo, hi, ticks }
    }
}

/// Maps an axis's data range onto a pixel interval (`from` is where `lo` lands; for a y
/// axis that is the bottom).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    lo: f64,
    hi: f64,
    from: f64,
    to: f64,
}

impl Scale {
    /// `axis`'s range onto `from..to` pixels.
    pub fn new(axis: &Axis, from: f64, to: f64) -> Scale {
        Scale {
            lo: axis.lo,
            hi: axis.hi,
            from,
            to,
        }
    }

    /// The pixel of `v` (outside the range, outside the interval).
    pub fn px(&self, v: f64) -> f64 {
        self.from + (v - self.lo) / (self.hi - self.lo) * (self.to - self.from)
    }

    /// The pixel of `v` clamped into the range: what bands use, so they stay in the plot.
    pub fn clamped(&self, v: f64) -> f64 {
        self.px(v.clamp(self.lo, self.hi))
    }

    /// How many pixels a data distance `d` spans on this axis (a radius, never negative).
    pub fn length(&self, d: f64) -> f64 {
        (d / (self.hi - self.lo) * (self.to - self.from)).abs()
    }
}

/// A document's size and the margins around its plot area, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Canvas {
    /// Document width and height.
    pub size: (f64, f64),
    /// Margins: left, right, top, bottom.
    pub margins: [f64; 4],
}

impl Canvas {
    /// The document's width.
    pub const fn width(&self) -> f64 {
        self.size.0
    }

    /// The document's height.
    pub const fn height(&self) -> f64 {
        self.size.1
    }

    /// Left margin (where the plot area starts).
    pub const fn left(&self) -> f64 {
        self.margins[0]
    }

    /// Right edge of the plot area.
    pub fn right_edge(&self) -> f64 {
        self.size.0 - self.margins[1]
    }

    /// Top margin.
    pub const fn top(&self) -> f64 {
        self.margins[2]
    }

    /// The same canvas with another top margin (room for legend rows above the plot).
    pub const fn with_top(self, top: f64) -> Self {
        let [left, right, _, bottom] = self.margins;
        Self {
            size: self.size,
            margins: [left, right, top, bottom],
        }
    }

    /// The plot area inside the margins, with these axes.
    pub fn frame(&self, x_axis: Axis, y_axis: Axis) -> Frame {
        let [left, right, top, bottom] = self.margins;
        Frame {
            x_axis,
            y_axis,
            left,
            top,
            width: self.size.0 - left - right,
            height: self.size.1 - top - bottom,
        }
    }
}

/// A plot area in pixels and its two scales.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The x axis.
    pub x_axis: Axis,
    /// The y axis.
    pub y_axis: Axis,
    /// Left edge of the plot area.
    pub left: f64,
    /// Top edge.
    pub top: f64,
    /// Width.
    pub width: f64,
    /// Height.
    pub height: f64,
}

impl Frame {
    /// The x scale.
    pub fn x(&self) -> Scale {
        Scale::new(&self.x_axis, self.left, self.left + self.width)
    }

    /// The y scale (data grows upwards).
    pub fn y(&self) -> Scale {
        Scale::new(&self.y_axis, self.top + self.height, self.top)
    }

    /// The right edge.
    pub fn right(&self) -> f64 {
        self.left + self.width
    }

    /// The bottom edge.
    pub fn bottom(&self) -> f64 {
        self.top + self.height
    }

    /// A `points` attribute for a polyline through `pts` (finite points only).
    pub fn points(&self, pts: &[(f64, f64)]) -> String {
        let (sx, sy) = (self.x(), self.y());
        pts.iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|&(x, y)| format!("{},{}", coord(sx.px(x)), coord(sy.px(y))))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// A `points` attribute for the band between `lower` and `upper` at each x, clipped to the
    /// plot area: a band never leaves the axes, whatever its spread.
    pub fn band(&self, band: &[(f64, f64, f64)]) -> String {
        let (sx, sy) = (self.x(), self.y());
        let edge = |x: f64, y: f64| format!("{},{}", coord(sx.px(x)), coord(sy.clamped(y)));
        let finite =
            |&&(x, lo, hi): &&(f64, f64, f64)| x.is_finite() && lo.is_finite() && hi.is_finite();
        let upper = band.iter().filter(finite).map(|&(x, _, hi)| edge(x, hi));
        let lower = band
            .iter()
            .rev()
            .filter(finite)
            .map(|&(x, lo, _)| edge(x, lo));
        upper.chain(lower).collect::<Vec<_>>().join(" ")
    }

    /// Horizontal grid lines with y tick labels, and vertical ones with x tick labels unless
    /// `x_ticks` is false (a categorical x axis labels itself).
    pub fn grid(&self, x_ticks: bool) -> Markup {
        let (sx, sy) = (self.x(), self.y());
        html! {
            @for &t in &self.y_axis.ticks {
                line x1=(coord(self.left)) x2=(coord(self.right())) y1=(coord(sy.px(t)))
                    y2=(coord(sy.px(t))) stroke="#e6e8ee" {}
                text x=(coord(self.left - 6.0)) y=(coord(sy.px(t) + 4.0)) text-anchor="end"
                    class="tick" font-size="11" fill="#677086" { (tick_label(t)) }
            }
            @if x_ticks {
                @for &t in &self.x_axis.ticks {
                    line x1=(coord(sx.px(t))) x2=(coord(sx.px(t))) y1=(coord(self.top))
                        y2=(coord(self.bottom())) stroke="#eef0f4" {}
                    text x=(coord(sx.px(t))) y=(coord(self.bottom() + 16.0)) text-anchor="middle"
                        class="tick" font-size="11" fill="#677086" { (tick_label(t)) }
                }
            }
        }
    }

    /// The axis titles: `x` centred under the plot at `x_at`, `y` rotated at `y_at` from the
    /// left edge of the drawing.
    pub fn axis_titles(&self, x: &str, y: &str, x_at: f64, y_at: f64) -> Markup {
        let mid = self.top + self.height / 2.0;
        html! {
            text x=(coord(self.left + self.width / 2.0)) y=(coord(x_at)) text-anchor="middle"
                class="axis" font-size="12" fill="#4a5368" { (x) }
            text x=(coord(y_at)) y=(coord(mid)) text-anchor="middle" class="axis" font-size="12"
                fill="#4a5368" transform={"rotate(-90 " (coord(y_at)) " " (coord(mid)) ")"} { (y) }
        }
    }

    /// A horizontal dashed reference line at `y` (a cost limit), with `title` on hover.
    pub fn hline(&self, y: f64, title: &str) -> Markup {
        let py = coord(self.y().px(y));
        html! {
            line.limit x1=(coord(self.left)) x2=(coord(self.right())) y1=(py) y2=(py)
                stroke=(LIMIT_COLOUR) stroke-width="1.5" stroke-dasharray="6 4" {
                title { (title) }
            }
        }
    }

    /// A vertical dashed reference line at `x`.
    pub fn vline(&self, x: f64, title: &str) -> Markup {
        let px = coord(self.x().px(x));
        html! {
            line.limit x1=(px) x2=(px) y1=(coord(self.top)) y2=(coord(self.bottom()))
                stroke=(LIMIT_COLOUR) stroke-width="1.5" stroke-dasharray="6 4" {
                title { (title) }
            }
        }
    }

    /// The data rectangle `x.0..x.1` by `y.0..y.1` filled with `fill`, clipped to the plot area
    /// as bands are (a region reaching past the axes ends at them), with `title` on hover.
    pub fn region(&self, x: (f64, f64), y: (f64, f64), fill: &str, title: &str) -> Markup {
        let (sx, sy) = (self.x(), self.y());
        let (x0, x1) = (sx.clamped(x.0.min(x.1)), sx.clamped(x.0.max(x.1)));
        // Pixels grow downwards: the high y end is the rectangle's top.
        let (y0, y1) = (sy.clamped(y.0.max(y.1)), sy.clamped(y.0.min(y.1)));
        html! {
            rect.region x=(coord(x0)) y=(coord(y0)) width=(coord(x1 - x0)) height=(coord(y1 - y0))
                fill=(fill) {
                title { (title) }
            }
        }
    }

    /// A disc of data radius `r` at `centre`, translucent `fill` with a solid edge, of CSS
    /// class `class`. The radius is measured on the x axis, so the disc is round only on a
    /// frame whose axes have equal scales (an arena seen from above).
    pub fn disc(&self, class: &str, centre: (f64, f64), r: f64, fill: &str, title: &str) -> Markup {
        html! {
            circle class=(class) cx=(coord(self.x().px(centre.0))) cy=(coord(self.y().px(centre.1)))
                r=(coord(self.x().length(r))) fill=(fill) fill-opacity="0.35" stroke=(fill)
                stroke-width="1.2" {
                title { (title) }
            }
        }
    }

    /// `what` in the middle of the plot, for a chart with nothing to draw.
    pub fn empty(&self, what: &str) -> Markup {
        html! {
            text.empty x=(coord(self.left + self.width / 2.0)) y=(coord(self.top + self.height / 2.0))
                text-anchor="middle" font-size="13" fill="#9aa1b2" { (what) }
        }
    }
}

/// A standalone SVG document (no XML declaration, so it can be inlined in HTML too): a white
/// background, `title` as its `<title>` and, bold, above the plot at (`title_x`, 22).
pub fn document(width: f64, height: f64, title: &str, title_x: f64, body: Markup) -> String {
    html! {
        svg xmlns="http://www.w3.org/2000/svg" viewBox={"0 0 " (width) " " (height)}
            width=(width) height=(height) font-family=(FONT) role="img" {
            title { (title) }
            rect width=(width) height=(height) fill="#ffffff" {}
            text x=(coord(title_x)) y="22" font-size="14" font-weight="bold" fill="#1d2330" { (title) }
            (body)
        }
    }
    .into_string()
}

#[cfg(test)]
mod tests;
