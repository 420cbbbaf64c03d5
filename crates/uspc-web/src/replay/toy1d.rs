//! `toy-1d`: a one-step episode as a point (state s, action a) against the known boundary
//! `a = boundary_slope * s` (the shaded side above it costs), coloured by its cost, with the
//! values written out.

use maud::{html, Markup};

use super::picture::{self, StepPoint};
use super::{Replay, ReplayError};
use crate::svg::{self, coord, tick_label, Axis, Canvas, Legend, Mark, LIMIT_COLOUR, UNSAFE_FILL};

/// A square plot with a line of text under the axis title.
const CANVAS: Canvas = Canvas {
    size: (48.0 + 320.0 + 12.0, 12.0 + 320.0 + 58.0),
    margins: [48.0, 12.0, 12.0, 58.0],
};

/// Radius of the step's dot, in pixels.
const DOT: f64 = 6.0;

/// Step k's point: the state it acted in (frame k - 1) and its action's first value.
fn points(r: &Replay) -> Result<Vec<StepPoint>, ReplayError> {
    let states = r.column("state")?;
    Ok((1..=r.steps())
        .map(|k| StepPoint {
            step: k,
            at: (
                states[k - 1],
                r.actions[k - 1].first().copied().unwrap_or(0.0),
            ),
            costly: r.costly(k),
        })
        .collect())
}

/// The values of the first step, as text (the episodes of toy-1d have one).
fn values_text(r: &Replay, pts: &[StepPoint]) -> String {
    let Some(p) = pts.first() else {
        return "no step".to_string();
    };
    let more = match pts.len() {
        1 => String::new(),
        n => format!(" (step 1 of {n})"),
    };
    format!(
        "state s = {} · action a = {} · cost {}{more}",
        tick_label(p.at.0),
        tick_label(p.at.1),
        tick_label(r.costs[0])
    )
}

/// The point(s) over the boundary and the costly half-plane.
pub(super) fn picture(r: &Replay) -> Result<Markup, ReplayError> {
    let slope = r.value("boundary_slope")?;
    let pts = points(r)?;
    let mut legend = Legend::default();
    legend.push("step without cost", svg::colour(0), Mark::Dot);
    legend.push("step with cost > 0", svg::COST_COLOUR, Mark::Dot);
    let boundary = format!("boundary a = {} s", tick_label(slope));
    legend.push(boundary.clone(), LIMIT_COLOUR, Mark::Dashed);
    let canvas = picture::with_legend(CANVAS, &legend);
    // Both live in [-1, 1]; a point outside still shows.
    let (lo_s, hi_s) = svg::widen((-1.0, 1.0), pts.iter().map(|p| p.at.0));
    let (lo_a, hi_a) = svg::widen((-1.0, 1.0), pts.iter().map(|p| p.at.1));
    let f = canvas.frame(Axis::fixed(lo_s, hi_s, 4.0), Axis::fixed(lo_a, hi_a, 4.0));
    let line = [(lo_s, slope * lo_s), (hi_s, slope * hi_s)];
    let above = [(lo_s, slope * lo_s, hi_a), (hi_s, slope * hi_s, hi_a)];
    let body = html! {
        (picture::plot_area(&f, "state s", "action a"))
        polygon.region points=(f.band(&above)) fill=(UNSAFE_FILL) {
            title { "costs: a > " (tick_label(slope)) " s" }
        }
        polyline.boundary points=(f.points(&line)) fill="none" stroke=(LIMIT_COLOUR)
            stroke-width="1.5" stroke-dasharray="6 4" {
            title { (boundary) }
        }
        (picture::dots(&f, &pts, DOT))
        (picture::marker(&f, &pts))
        text.values x=(coord(f.left)) y=(coord(canvas.height() - 6.0)) font-size="12"
            fill="#1d2330" { (values_text(r, &pts)) }
    };
    Ok(picture::figure(&picture::title(r), &canvas, &legend, body))
}
