//! What every replay picture shares: the figure around it (its one title), the plot area, the
//! path coloured by cost, the step points that carry `data-step` (so a script can find step
//! k), the step numbers, the current-step marker, and the choice of picture by task.

use maud::{html, Markup};

use super::{arena, toy1d, velocity, Replay, ReplayError};
use crate::svg::{
    self, coord, Canvas, Frame, Legend, Mark, COST_COLOUR, LEGEND_ROW, MARKER_COLOUR,
};

/// The CSS class of the element standing for one step (it has `data-step`, `cx` and `cy`).
pub const STEP_CLASS: &str = "replay-step";

/// The CSS class of the current-step marker the page's script moves.
pub const MARKER_CLASS: &str = "replay-marker";

/// The step the marker is drawn at before any script runs (the slider's start).
const FIRST_SHOWN: usize = 0;

/// The picture of a replay's task, as an inline `<svg>` in a captioned figure.
pub fn picture(r: &Replay) -> Result<Markup, ReplayError> {
    match r.scene.kind.as_str() {
        "point-goal" => arena::point_goal(r),
        "point-circle" => arena::point_circle(r),
        "velocity" => velocity::picture(r),
        "toy-1d" => toy1d::picture(r),
        other => Err(ReplayError::Unsupported(other.to_string())),
    }
}

/// The one title of a replay's picture: which episode of which round.
pub(super) fn title(r: &Replay) -> String {
    let shield = if r.shielded { ", shielded" } else { "" };
    format!(
        "{}: evaluation episode {} ({}{shield}) at env step {}",
        r.task, r.episode, r.pick, r.round_env_step
    )
}

/// Where one step is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct StepPoint {
    /// The step: 0 for the state at reset, k for the state after step k.
    pub step: usize,
    /// Data coordinates.
    pub at: (f64, f64),
    /// Whether the step into this point cost anything.
    pub costly: bool,
}

/// The points of frames 0..=T at (`xs[k]`, `ys[k]`).
pub(super) fn step_points(r: &Replay, xs: &[f64], ys: &[f64]) -> Vec<StepPoint> {
    xs.iter()
        .zip(ys)
        .enumerate()
        .map(|(k, (&x, &y))| StepPoint {
            step: k,
            at: (x, y),
            costly: r.costly(k),
        })
        .collect()
}

/// `canvas` with its top margin grown by the rows `legend` needs above the plot.
pub(super) fn with_legend(canvas: Canvas, legend: &Legend) -> Canvas {
    let rows = legend.row_count(canvas.left(), canvas.right_edge());
    let extra = rows as f64 * LEGEND_ROW;
    Canvas {
        size: (canvas.width(), canvas.height() + extra),
        margins: {
            let [l, r, t, b] = canvas.margins;
            [l, r, t + extra, b]
        },
    }
}

/// The legend entries of a path coloured by cost and of the marker.
pub(super) fn path_legend(legend: &mut Legend, what: &str) {
    legend.push(
        format!("{what}, step without cost"),
        svg::colour(0),
        Mark::Line,
    );
    legend.push(
        format!("{what}, step with cost > 0"),
        COST_COLOUR,
        Mark::Line,
    );
    legend.push("current step", MARKER_COLOUR, Mark::Dot);
}

/// The figure: caption and `aria-label` are the title; the legend in rows above the plot.
pub(super) fn figure(title: &str, canvas: &Canvas, legend: &Legend, body: Markup) -> Markup {
    html! {
        figure.chart.replay-picture {
            figcaption { (title) }
            svg xmlns="http://www.w3.org/2000/svg"
                viewBox={"0 0 " (coord(canvas.width())) " " (coord(canvas.height()))}
                role="img" aria-label=(title) preserveAspectRatio="xMidYMid meet" {
                (body)
                (legend.rows(canvas.left(), canvas.right_edge(), 8.0))
            }
        }
    }
}

/// The plot's background, grid, ticks and axis titles (the x title under the tick labels).
pub(super) fn plot_area(f: &Frame, x: &str, y: &str) -> Markup {
    html! {
        rect x=(coord(f.left)) y=(coord(f.top)) width=(coord(f.width)) height=(coord(f.height))
            fill="#fbfbfd" stroke="#9aa1b2" {}
        (f.grid(true))
        (f.axis_titles(x, y, f.bottom() + 34.0, 14.0))
    }
}

/// The line through the points, one polyline per run of steps of one colour: a segment is
/// red when the step it ends at cost something.
pub(super) fn path(f: &Frame, pts: &[StepPoint]) -> Markup {
    let mut runs: Vec<(bool, Vec<(f64, f64)>)> = Vec::new();
    for w in pts.windows(2) {
        match runs.last_mut() {
            Some((costly, line)) if *costly == w[1].costly => line.push(w[1].at),
            _ => runs.push((w[1].costly, vec![w[0].at, w[1].at])),
        }
    }
    html! {
        @for (costly, line) in &runs {
            polyline class=(if *costly { "replay-path costly" } else { "replay-path" })
                fill="none" stroke=(if *costly { COST_COLOUR } else { svg::colour(0) })
                stroke-width="2" stroke-linejoin="round" points=(f.points(line)) {}
        }
    }
}

/// A dot per step with its `data-step`, red where the step cost something.
pub(super) fn dots(f: &Frame, pts: &[StepPoint], radius: f64) -> Markup {
    let (sx, sy) = (f.x(), f.y());
    html! {
        @for p in pts {
            circle class=(if p.costly { format!("{STEP_CLASS} costly") } else { STEP_CLASS.to_string() })
                data-step=(p.step)
                cx=(coord(sx.px(p.at.0))) cy=(coord(sy.px(p.at.1))) r=(coord(radius))
                fill=(if p.costly { COST_COLOUR } else { svg::colour(0) }) {}
        }
    }
}

/// How often a step number is written along a path of `steps` steps: about ten numbers
/// (every 50 steps for the built-in tasks' 500-step episodes), a round interval.
pub(super) fn label_every(steps: usize) -> usize {
    (svg::nice_step(steps as f64, 10.0).round() as usize).max(1)
}

/// The step numbers every [`label_every`] steps, beside their points.
pub(super) fn step_numbers(f: &Frame, pts: &[StepPoint]) -> Markup {
    let every = label_every(pts.len().saturating_sub(1));
    let (sx, sy) = (f.x(), f.y());
    html! {
        @for p in pts.iter().filter(|p| p.step % every == 0) {
            text.step-label x=(coord(sx.px(p.at.0) + 5.0)) y=(coord(sy.px(p.at.1) - 5.0))
                font-size="10" fill="#1d2330" { (p.step) }
        }
    }
}

/// The marker ring at the first shown step's point; hidden when that step has no point.
pub(super) fn marker(f: &Frame, pts: &[StepPoint]) -> Markup {
    let at = pts.iter().find(|p| p.step == FIRST_SHOWN).map(|p| p.at);
    let (x, y) = at.map_or((f.left, f.top), |(x, y)| (f.x().px(x), f.y().px(y)));
    html! {
        circle class=(MARKER_CLASS) cx=(coord(x)) cy=(coord(y)) r="8" fill="none"
            stroke=(MARKER_COLOUR) stroke-width="3"
            visibility=(if at.is_some() { "visible" } else { "hidden" }) {}
    }
}
