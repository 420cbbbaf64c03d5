//! The charts of one run's page: which series each chart shows and what it is titled.

use maud::{html, Markup};

use crate::dashboard::charts::{self, Chart, HLine, Series};
use crate::dashboard::data::Curves;

/// The charts of one run.
pub fn run_charts(c: &Curves, cost_limits: &[f64]) -> Markup {
    let x = "env steps".to_string();
    let shield = shield_chart(c, &x);
    let anchors = anchors_chart(c, &x);
    let charts = curve_charts(c, cost_limits, x);
    html! { div.charts {
        @for c in charts.iter().take(2) { (charts::render(c)) }
        @if let Some(s) = &shield { (charts::render(s)) }
        @for c in charts.iter().skip(2) { (charts::render(c)) }
        @if let Some(a) = &anchors { (charts::render(a)) }
    } }
}

/// The charts every run has: reward, cost, rolling violation rate, multipliers, losses.
fn curve_charts(c: &Curves, cost_limits: &[f64], x: String) -> [Chart; 5] {
    let mut reward = vec![Series::new("train", c.reward.clone())];
    if !c.eval_reward.is_empty() {
        reward.push(Series::new("eval", c.eval_reward.clone()));
    }
    let lambdas: Vec<Series> = c
        .lambdas
        .iter()
        .enumerate()
        .map(|(i, p)| Series::new(format!("λ[{i}]"), p.clone()))
        .collect();
    let losses: Vec<Series> = c
        .losses
        .iter()
        .map(|(n, p)| Series::new(n.clone(), p.clone()))
        .collect();
    [
        Chart {
            title: "Episode reward".into(),
            x_label: x.clone(),
            y_label: "reward return".into(),
            series: reward,
            ..Chart::default()
        },
        Chart {
            title: "Episode cost".into(),
            x_label: x.clone(),
            y_label: "cost return".into(),
            series: cost_series(c),
            hlines: limit_lines(cost_limits),
            ..Chart::default()
        },
        Chart {
            title: format!(
                "Rolling violation rate (last {} episodes)",
                crate::dashboard::data::ROLLING_WINDOW
            ),
            x_label: x.clone(),
            y_label: "violation rate".into(),
            series: vec![Series::new("train", c.rolling_violation.clone())],
            y_range: Some((0.0, 1.0)),
            ..Chart::default()
        },
        Chart {
            title: "Lagrange multipliers".into(),
            x_label: x.clone(),
            y_label: "λ".into(),
            series: lambdas,
            ..Chart::default()
        },
        Chart {
            title: "Losses".into(),
            x_label: x,
            y_label: "loss".into(),
            series: losses,
            ..Chart::default()
        },
    ]
}

/// Episode costs: one series per constraint (a single one unnumbered), plus the shielded and
/// unshielded evaluation costs when a shield is on.
fn cost_series(c: &Curves) -> Vec<Series> {
    let mut costs: Vec<Series> = if c.costs.len() <= 1 {
        vec![Series::new(
            "episode cost",
            c.costs.first().cloned().unwrap_or_default(),
        )]
    } else {
        c.costs
            .iter()
            .enumerate()
            .map(|(i, p)| Series::new(format!("cost[{i}]"), p.clone()))
            .collect()
    };
    if c.shielded() {
        // Next to the training costs: evaluation with and without the shield.
        costs.push(Series::new("eval, no shield", c.eval_cost.clone()));
        costs.push(Series::new("eval, shielded", c.eval_cost_shielded.clone()));
    }
    costs
}

/// A line per cost limit (numbered only when there are several).
fn limit_lines(cost_limits: &[f64]) -> Vec<HLine> {
    cost_limits
        .iter()
        .enumerate()
        .map(|(i, y)| HLine {
            label: if cost_limits.len() == 1 {
                format!("limit {}", charts::tick_label(*y))
            } else {
                format!("limit[{i}] {}", charts::tick_label(*y))
            },
            y: *y,
        })
        .collect()
}

/// The shield's intervention rates, for a shielded run only.
fn shield_chart(c: &Curves, x: &str) -> Option<Chart> {
    c.shielded().then(|| Chart {
        title: "Shield interventions".into(),
        x_label: x.to_string(),
        y_label: "share of actions changed".into(),
        series: vec![
            Series::new("train", c.shield_train.clone()),
            Series::new("eval", c.shield_eval.clone()),
        ],
        y_range: Some((0.0, 1.0)),
        ..Chart::default()
    })
}

/// The SSN target anchor shares, for runs that report them (USPC heads).
fn anchors_chart(c: &Curves, x: &str) -> Option<Chart> {
    (!c.anchors.is_empty()).then(|| Chart {
        title: "SSN target anchors".into(),
        x_label: x.to_string(),
        y_label: "share of anchors".into(),
        series: c
            .anchors
            .iter()
            .map(|(n, p)| Series::new(n.clone(), p.clone()))
            .collect(),
        y_range: Some((0.0, 1.0)),
        ..Chart::default()
    })
}
