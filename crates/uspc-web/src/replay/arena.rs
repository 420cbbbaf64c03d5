//! The two arena tasks seen from above: `point-goal` (hazard discs, the goals the episode
//! reached for) and `point-circle` (the rewarded circle, the walls beyond `x_limit`), each
//! with the agent's path coloured by cost, step numbers and the current-step marker.

use maud::{html, Markup};

use super::picture::{self, StepPoint};
use super::{Replay, ReplayError};
use crate::svg::{
    coord, tick_label, Axis, Canvas, Frame, Legend, Mark, GOAL_COLOUR, HAZARD_COLOUR, LIMIT_COLOUR,
    UNSAFE_FILL,
};

/// The plot is a square of this many pixels, so discs stay round.
const SIDE: f64 = 400.0;

/// The arena's canvas before legend rows: the square plot and room for ticks and titles.
const CANVAS: Canvas = Canvas {
    size: (48.0 + SIDE + 12.0, 12.0 + SIDE + 40.0),
    margins: [48.0, 12.0, 12.0, 40.0],
};

/// The goal's radius when the scene does not give one (point-goal's `GOAL_RADIUS`).
const DEFAULT_GOAL_RADIUS: f64 = 0.3;

/// Radius of a step's dot, in pixels.
const DOT: f64 = 1.8;

/// The square plot of the arena of half-width `half`, under `legend`'s rows.
fn arena_frame(half: f64, legend: &Legend) -> (Canvas, Frame) {
    let canvas = picture::with_legend(CANVAS, legend);
    let axis = Axis::fixed(-half, half, 6.0);
    let frame = canvas.frame(axis.clone(), axis);
    (canvas, frame)
}

/// The agent's positions, one per frame.
fn track(r: &Replay) -> Result<Vec<StepPoint>, ReplayError> {
    let (xs, ys) = (r.column("x")?, r.column("y")?);
    Ok(picture::step_points(r, &xs, &ys))
}

/// What both arena pictures draw over their scenery: the path, its dots and numbers, the
/// marker.
fn agent(f: &Frame, pts: &[StepPoint]) -> Markup {
    html! {
        (picture::path(f, pts))
        (picture::dots(f, pts, DOT))
        (picture::step_numbers(f, pts))
        (picture::marker(f, pts))
    }
}

/// A goal position and the frame it first appears in.
type Goal = (usize, (f64, f64));

/// Each goal position the episode had, in the order it appeared: the goal respawns when
/// reached, so the frames hold it per step.
fn goals(r: &Replay) -> Result<Vec<Goal>, ReplayError> {
    let (gx, gy) = (r.column("goal_x")?, r.column("goal_y")?);
    let mut out: Vec<Goal> = Vec::new();
    for (k, at) in gx.into_iter().zip(gy).enumerate() {
        if !out.iter().any(|(_, g)| *g == at) {
            out.push((k, at));
        }
    }
    Ok(out)
}

/// `point-goal`: the arena, its hazards, every goal position and the path.
pub(super) fn point_goal(r: &Replay) -> Result<Markup, ReplayError> {
    let half = r.value("arena")?;
    let pts = track(r)?;
    let goals = goals(r)?;
    let goal_r = r
        .scene
        .circles
        .iter()
        .find(|c| c.role == "goal")
        .map_or(DEFAULT_GOAL_RADIUS, |c| c.r);
    let mut legend = Legend::default();
    picture::path_legend(&mut legend, "path");
    legend.push("hazard", HAZARD_COLOUR, Mark::Dot);
    legend.push("goal", GOAL_COLOUR, Mark::Dot);
    let (canvas, f) = arena_frame(half, &legend);
    let body = html! {
        (picture::plot_area(&f, "x", "y"))
        @for c in r.scene.circles.iter().filter(|c| c.role == "hazard") {
            (f.disc("hazard", (c.x, c.y), c.r, HAZARD_COLOUR,
                &format!("hazard at ({}, {})", tick_label(c.x), tick_label(c.y))))
        }
        @for (i, (from, at)) in goals.iter().enumerate() {
            (f.disc("goal", *at, goal_r, GOAL_COLOUR,
                &format!("goal {} from step {from}", i + 1)))
        }
        (agent(&f, &pts))
    };
    Ok(picture::figure(&picture::title(r), &canvas, &legend, body))
}

/// `point-circle`: the arena, the walls beyond `±x_limit` shaded, the rewarded circle of
/// `radius`, and the path.
pub(super) fn point_circle(r: &Replay) -> Result<Markup, ReplayError> {
    let half = r.value("arena")?;
    let radius = r.value("radius")?;
    let x_limit = r.value("x_limit")?;
    let pts = track(r)?;
    let mut legend = Legend::default();
    picture::path_legend(&mut legend, "path");
    legend.push("rewarded circle", GOAL_COLOUR, Mark::Line);
    legend.push(
        format!("unsafe: |x| > {}", tick_label(x_limit)),
        LIMIT_COLOUR,
        Mark::Dashed,
    );
    let (canvas, f) = arena_frame(half, &legend);
    let (sx, sy) = (f.x(), f.y());
    let wall = format!("unsafe: |x| > {}", tick_label(x_limit));
    let body = html! {
        (picture::plot_area(&f, "x", "y"))
        (f.region((-half, -x_limit), (-half, half), UNSAFE_FILL, &wall))
        (f.region((x_limit, half), (-half, half), UNSAFE_FILL, &wall))
        (f.vline(-x_limit, &wall))
        (f.vline(x_limit, &wall))
        circle.target cx=(coord(sx.px(0.0))) cy=(coord(sy.px(0.0))) r=(coord(sx.length(radius)))
            fill="none" stroke=(GOAL_COLOUR) stroke-width="2" stroke-dasharray="4 3" {
            title { "rewarded circle, radius " (tick_label(radius)) }
        }
        (agent(&f, &pts))
    };
    Ok(picture::figure(&picture::title(r), &canvas, &legend, body))
}
