//! The Replays section of a run's page (the kept evaluation episodes, by round) and the replay
//! view: the picture, a slider over the steps with a readout of the current one, and a table of
//! every step, so the page is whole without its script (`static/replay.js`), which only moves
//! the marker and copies step k's table row into the readout.

use std::collections::BTreeMap;

use maud::{html, Markup};

use super::super::data::{format_count, format_num, format_time, ReplayInfo};
use super::{layout, stat};
use crate::replay::{self, Replay};

/// The id of the slider the script drives.
pub const SLIDER_ID: &str = "replay-step";

/// The id of the readout: one row of the step table's cells, for the current step.
pub const READOUT_ID: &str = "replay-now";

/// The id of the table of every step (rows carry `data-step`, cells `data-col`).
pub const STEPS_ID: &str = "replay-steps";

/// One evaluation round's replays, in the store's order within it.
struct Round<'a> {
    env_step: u64,
    model_version: u64,
    replays: Vec<&'a ReplayInfo>,
}

/// The rounds of `replays`, newest first: the latest policy is what one looks at first.
fn rounds(replays: &[ReplayInfo]) -> Vec<Round<'_>> {
    let mut by_key: BTreeMap<(u64, u64), Vec<&ReplayInfo>> = BTreeMap::new();
    for r in replays {
        by_key
            .entry((r.round_env_step, r.model_version))
            .or_default()
            .push(r);
    }
    by_key
        .into_iter()
        .rev()
        .map(|((env_step, model_version), replays)| Round {
            env_step,
            model_version,
            replays,
        })
        .collect()
}

/// The run page's Replays section: a collapsible table per round (the newest open), or one
/// line when the run has none.
pub fn section(replays: &[ReplayInfo]) -> Markup {
    let rounds = rounds(replays);
    html! {
        h2 id="replays" { "Replays" }
        @if rounds.is_empty() {
            div.card.empty-note { "No replays yet: each evaluation round keeps its costliest and median episode." }
        } @else {
            @for (i, r) in rounds.iter().enumerate() {
                details.replay-round open[i == 0] data-round=(r.env_step) {
                    summary {
                        "Evaluation at env step " (format_count(r.env_step))
                        " · policy version " (r.model_version)
                        " · " (r.replays.len()) " episodes"
                    }
                    (round_table(&r.replays))
                }
            }
        }
    }
}

/// One round's replays: which episode, what it got, and its two links.
fn round_table(replays: &[&ReplayInfo]) -> Markup {
    html! {
        table.data.replays {
            thead { tr {
                th { "Pick" } th { "Shield" } th.num { "Episode" } th.num { "Steps" }
                th.num { "Reward" } th.num { "Cost" } th { "Replay" }
            } }
            tbody {
                @for r in replays {
                    tr data-replay-id=(r.id) {
                        td.pick { (r.pick) }
                        td { (shield_text(r.shielded)) }
                        td.num { (r.episode) }
                        td.num { (format_count(r.steps)) }
                        td.num { (format_num(Some(r.reward))) }
                        td.num { (format_num(Some(r.cost))) }
                        td.links { a href=(r.page) { "view" } a href=(r.json) download { "JSON" } }
                    }
                }
            }
        }
    }
}

fn shield_text(shielded: bool) -> &'static str {
    if shielded {
        "shielded"
    } else {
        "no shield"
    }
}

/// What the replay view shows of its run and file.
pub struct ReplayPage<'a> {
    /// The run's id.
    pub run_id: i64,
    /// The run's name.
    pub run_name: &'a str,
    /// The replay's row.
    pub info: &'a ReplayInfo,
    /// The file, or why it cannot be shown (a message for the user, no internals).
    pub file: Result<&'a Replay, String>,
}

/// `/runs/{id}/replays/{rid}`: the picture (or the reason there is none), the slider and
/// readout, and the table of every step. `script` is the script's URL.
pub fn replay_page(p: &ReplayPage<'_>, script: &str) -> Markup {
    let i = p.info;
    let title = format!(
        "{}: episode {} ({}) at env step {}",
        p.run_name,
        i.episode,
        i.pick,
        format_count(i.round_env_step)
    );
    let body = html! {
        div.sub { a href={"/runs/" (p.run_id) "#replays"} { "← " (p.run_name) } }
        h1 { "Replay: episode " (i.episode) " (" (i.pick) ", " (shield_text(i.shielded)) ")" }
        div.sub {
            "evaluation at env step " (format_count(i.round_env_step)) " · policy version "
            (i.model_version) " · recorded " (format_time(i.created_ms)) " · "
            a href=(i.json) download { "download JSON" }
        }
        (facts(i, p.file.as_ref().ok().copied()))
        @match &p.file {
            Ok(r) => { (shown(r)) script src=(script) defer {} }
            Err(message) => { div.card.error.replay-error { p { (message) } } }
        }
    };
    layout(&title, false, body)
}

/// The episode's numbers as stat cards.
fn facts(i: &ReplayInfo, file: Option<&Replay>) -> Markup {
    html! {
        div.stats {
            (stat("Steps", html!{ (format_count(i.steps)) }))
            (stat("Reward return", html!{ (format_num(Some(i.reward))) }))
            (stat("Cost return", html!{ (format_num(Some(i.cost))) }))
            @if let Some(r) = file {
                (stat("Cost limit", html!{ (format_num(Some(r.cost_limit))) }))
            }
        }
    }
}

/// A readable file: the picture (or why there is none), the player, the step table.
fn shown(r: &Replay) -> Markup {
    let picture = replay::picture(r);
    html! {
        div.replay {
            @match &picture {
                Ok(svg) => { (svg) }
                Err(e) => { div.card.empty-note.replay-error { "No picture: " (e) ". The table and the JSON download have every step." } }
            }
            (player(r))
        }
        details.replay-table {
            summary { "Every step (" (r.steps() + 1) " rows: the reset, then each step)" }
            (steps_table(r))
        }
    }
}

/// The slider over steps 0..=T and the readout of the current one (step 0 until the script
/// reads `#step=K`); without the script the slider stays disabled.
fn player(r: &Replay) -> Markup {
    let t = r.steps();
    html! {
        div.card.replay-player {
            label for=(SLIDER_ID) { "Step" }
            input type="range" id=(SLIDER_ID) min="0" max=(t) step="1" value="0" disabled
                aria-describedby=(READOUT_ID);
            table.data id=(READOUT_ID) aria-live="polite" {
                (head())
                tbody { tr { (step_cells(r, 0, 0.0)) } }
            }
            noscript { div.sub { "The slider needs JavaScript; the picture numbers the steps and the table below lists them all." } }
        }
    }
}

fn head() -> Markup {
    html! {
        thead { tr {
            th.num { "Step" } th { "Action" } th.num { "Reward" } th.num { "Cost" }
            th.num { "Cumulative cost" }
        } }
    }
}

/// Every step's row: 0 for the reset, then step k's action, reward, cost and the cost so far.
fn steps_table(r: &Replay) -> Markup {
    let totals = cumulative_costs(r);
    html! {
        table.data id=(STEPS_ID) {
            (head())
            tbody {
                @for (k, total) in totals.iter().enumerate() {
                    tr data-step=(k) class=[r.costly(k).then_some("costly")] { (step_cells(r, k, *total)) }
                }
            }
        }
    }
}

/// The cost summed over steps 1..=k, for k in 0..=T.
fn cumulative_costs(r: &Replay) -> Vec<f64> {
    std::iter::once(0.0)
        .chain(r.costs.iter().scan(0.0, |sum, c| {
            *sum += c;
            Some(*sum)
        }))
        .collect()
}

/// The cells of step `k` (whose cumulative cost is `total`), named by `data-col` for the
/// script.
fn step_cells(r: &Replay, k: usize, total: f64) -> Markup {
    let did = k.checked_sub(1).filter(|&i| i < r.steps());
    let action = did.map_or_else(|| "reset".to_string(), |i| action_text(&r.actions[i]));
    let value = |xs: &[f64]| did.map_or_else(|| "—".to_string(), |i| format_num(Some(xs[i])));
    html! {
        td.num data-col="step" { (k) }
        td.mono data-col="action" { (action) }
        td.num data-col="reward" { (value(&r.rewards)) }
        td.num data-col="cost" { (value(&r.costs)) }
        td.num data-col="cumulative" { (format_num(Some(total))) }
    }
}

/// An action's values, comma-separated.
fn action_text(a: &[f64]) -> String {
    let parts: Vec<String> = a.iter().map(|x| format_num(Some(*x))).collect();
    format!("[{}]", parts.join(", "))
}

#[cfg(test)]
mod tests;
