//! `velocity`: the body's velocity against time, the speed limit as a dashed line, the steps
//! over it (those that cost) in red, and the current-step marker.

use maud::{html, Markup};

use super::picture::{self, StepPoint};
use super::{Replay, ReplayError};
use crate::svg::{self, tick_label, Axis, Canvas, Legend, Mark, LIMIT_COLOUR};

/// A dashboard chart's size, before legend rows.
const CANVAS: Canvas = Canvas {
    size: (640.0, 260.0),
    margins: [64.0, 16.0, 12.0, 40.0],
};

/// Radius of a step's dot, in pixels.
const DOT: f64 = 2.2;

/// Velocity (y) at each frame's time `k * dt` (x).
pub(super) fn picture(r: &Replay) -> Result<Markup, ReplayError> {
    let limit = r.value("speed_limit")?;
    let dt = r.value("dt")?;
    let vs = r.column("velocity")?;
    let ts: Vec<f64> = (0..vs.len()).map(|k| k as f64 * dt).collect();
    let pts: Vec<StepPoint> = picture::step_points(r, &ts, &vs);
    let mut legend = Legend::default();
    picture::path_legend(&mut legend, "velocity");
    let label = format!("speed limit {}", tick_label(limit));
    legend.push(label.clone(), LIMIT_COLOUR, Mark::Dashed);
    let canvas = picture::with_legend(CANVAS, &legend);
    // The limit and zero stay in view even for an episode that never came near them.
    let (lo, hi) = svg::widen((0.0, limit), vs.iter().copied());
    let t_end = ts.last().copied().unwrap_or(0.0);
    let f = canvas.frame(Axis::fit(0.0, t_end, 6.0), Axis::fit(lo, hi, 5.0));
    let body = html! {
        (picture::plot_area(&f, "time (s)", "velocity"))
        (f.hline(limit, &label))
        (picture::path(&f, &pts))
        (picture::dots(&f, &pts, DOT))
        (picture::marker(&f, &pts))
    };
    Ok(picture::figure(&picture::title(r), &canvas, &legend, body))
}
