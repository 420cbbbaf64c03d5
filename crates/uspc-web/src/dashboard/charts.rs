//! The dashboard's line charts: what a chart shows ([`Chart`]: series, reference lines such as
//! cost limits, an optional fixed y range), drawn by the shared chart engine (`crate::svg`)
//! with the legend in wrapped rows above the plot. Non-finite points are dropped.

use maud::{html, Markup};

use crate::svg::{self, Axis, Canvas, Frame, Legend, Mark, LIMIT_COLOUR};

pub use crate::svg::tick_label;

/// Most points drawn per series; longer series are averaged down to this many buckets.
pub const MAX_POINTS: usize = 500;

/// Every dashboard chart: 640 x 260. Its top margin is that without legend rows; each legend
/// row adds one legend row's height.
const CANVAS: Canvas = Canvas {
    size: (640.0, 260.0),
    margins: [64.0, 16.0, 12.0, 40.0],
};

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

/// The data's x and y ranges (reference lines and a fixed range included); `None` without
/// finite data.
fn data_ranges(chart: &Chart, series: &[Vec<(f64, f64)>]) -> (Option<(f64, f64)>, (f64, f64)) {
    let x = svg::widen(svg::EMPTY, series.iter().flatten().map(|p| p.0));
    let y = svg::widen(svg::EMPTY, series.iter().flatten().map(|p| p.1));
    let y = svg::widen(
        y,
        chart.hlines.iter().map(|h| h.y).filter(|v| v.is_finite()),
    );
    let y = svg::widen(y, chart.y_range.into_iter().flat_map(|(lo, hi)| [lo, hi]));
    let x = x.0.is_finite().then_some(x);
    let y = if y.0.is_finite() && y.1.is_finite() {
        y
    } else {
        (0.0, 1.0)
    };
    (x, y)
}

/// The plot area under the legend, with its axes.
fn frame(chart: &Chart, series: &[Vec<(f64, f64)>], legend_rows: usize) -> Frame {
    let (x, (y_lo, y_hi)) = data_ranges(chart, series);
    let (x_lo, x_hi) = x.unwrap_or((0.0, 1.0));
    let y_axis = if chart.y_range.is_some() && y_hi > y_lo {
        Axis::fixed(y_lo, y_hi, 5.0)
    } else {
        Axis::fit(y_lo, y_hi, 5.0)
    };
    let top = CANVAS.top() + legend_rows as f64 * svg::LEGEND_ROW;
    CANVAS
        .with_top(top)
        .frame(Axis::fit(x_lo, x_hi, 6.0), y_axis)
}

/// One entry per series, then one per reference line.
fn legend(chart: &Chart) -> Legend {
    let mut legend = Legend::default();
    for (i, s) in chart.series.iter().enumerate() {
        legend.push(s.label.clone(), svg::colour(i), Mark::Line);
    }
    for h in &chart.hlines {
        legend.push(h.label.clone(), LIMIT_COLOUR, Mark::Dashed);
    }
    legend
}

/// A series: a dot when it has one point, else a line.
fn series_mark(f: &Frame, i: usize, pts: &[(f64, f64)]) -> Markup {
    html! {
        @if let [(x, y)] = pts {
            circle cx=(svg::coord(f.x().px(*x))) cy=(svg::coord(f.y().px(*y))) r="3"
                fill=(svg::colour(i)) {}
        } @else if pts.len() > 1 {
            polyline fill="none" stroke=(svg::colour(i)) stroke-width="1.6"
                stroke-linejoin="round" points=(f.points(pts)) {}
        }
    }
}

/// Renders the chart as an inline `<svg>` in a captioned figure (responsive width, fixed
/// aspect ratio); the caption is its one title.
pub fn render(chart: &Chart) -> Markup {
    let series: Vec<Vec<(f64, f64)>> = chart
        .series
        .iter()
        .map(|s| svg::downsample(&s.points, MAX_POINTS))
        .collect();
    let legend = legend(chart);
    let f = frame(
        chart,
        &series,
        legend.row_count(CANVAS.left(), CANVAS.right_edge()),
    );
    let has_data = series.iter().any(|s| !s.is_empty());
    html! {
        figure.chart {
            figcaption { (chart.title) }
            svg xmlns="http://www.w3.org/2000/svg" viewBox={"0 0 " (CANVAS.width()) " " (CANVAS.height())}
                role="img" aria-label=(chart.title) preserveAspectRatio="xMidYMid meet" {
                rect x=(f.left) y=(f.top) width=(f.width) height=(f.height) fill="#fbfbfd" stroke="#d0d4dc" {}
                (f.grid(true))
                (f.axis_titles(&chart.x_label, &chart.y_label, CANVAS.height() - 6.0, 14.0))
                @for h in chart.hlines.iter().filter(|h| h.y.is_finite()) {
                    (f.hline(h.y, &h.label))
                }
                @for (i, pts) in series.iter().enumerate() {
                    (series_mark(&f, i, pts))
                }
                @if !has_data {
                    (f.empty("No data yet"))
                }
                (legend.rows(CANVAS.left(), CANVAS.right_edge(), 8.0))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn a_fixed_range_is_kept_and_the_caption_is_the_one_title() {
        let c = Chart {
            title: "violation rate".into(),
            series: vec![Series::new("s", vec![(0.0, 0.2), (10.0, 0.4)])],
            y_range: Some((0.0, 1.0)),
            ..Chart::default()
        };
        let f = frame(&c, &[c.series[0].points.clone()], 1);
        assert_eq!((f.y_axis.lo, f.y_axis.hi), (0.0, 1.0));
        let svg = render(&c).into_string();
        assert_eq!(
            svg.matches("violation rate").count(),
            2,
            "caption and aria-label: {svg}"
        );
    }
}
