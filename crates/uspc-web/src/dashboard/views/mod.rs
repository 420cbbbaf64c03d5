//! The HTML pages, as maud templates: every interpolated value is HTML-escaped by maud, so run
//! names, config strings and error messages can never inject markup.

use maud::{html, Markup, PreEscaped, DOCTYPE};
use serde_json::Value;

use super::charts::{self, Chart, HLine, Series};

mod experiments;
pub mod media;
pub mod replays;
mod run_charts;

use super::data::{
    format_count, format_num, format_rate, format_time, Curves, ListQuery, RunDetail, RunSummary,
    SortKey,
};
pub use experiments::{experiment_page, experiments_page};
use run_charts::run_charts;
use uspc_store::RunStatus;

/// Seconds between reloads of a page showing a live run.
pub const REFRESH_SECS: u32 = 5;

/// The stylesheet, inline so the dashboard needs no assets and no network.
const CSS: &str = include_str!("style.css");

/// The page frame: head, top bar, and `body`; `refresh` adds a meta refresh for live runs.
pub fn layout(title: &str, refresh: bool, body: Markup) -> Markup {
    html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                @if refresh {
                    meta http-equiv="refresh" content=(REFRESH_SECS);
                }
                title { (title) " · uspc dashboard" }
                style { (PreEscaped(CSS)) }
            }
            body {
                header.top {
                    div.brand { "uspc " span { "safe-RL dashboard" } }
                    nav {
                        a href="/runs" { "Runs" }
                        a href="/experiments" { "Experiments" }
                        a href="/api/runs" { "JSON" }
                        a href="/metrics" { "Prometheus" }
                    }
                    @if refresh {
                        div.live { "● live — refreshing every " (REFRESH_SECS) " s" }
                    }
                }
                main { (body) }
            }
        }
    }
}

/// A status badge.
fn status_badge(status: &str) -> Markup {
    html! { span class={"badge st-" (status)} { (status) } }
}

/// A violation rate, coloured by how far above zero it is.
pub fn rate_cell(r: Option<f64>) -> Markup {
    let class = match r {
        None => "rate rate-none",
        Some(v) if v <= 0.05 => "rate rate-ok",
        Some(v) if v <= 0.2 => "rate rate-warn",
        Some(_) => "rate rate-bad",
    };
    html! { span class=(class) { (format_rate(r)) } }
}

fn lambdas_text(l: &[f64]) -> String {
    if l.is_empty() {
        return "—".to_string();
    }
    l.iter()
        .map(|x| format!("{x:.3}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The query string of the runs list with `sort`/`dir`/`status` replaced.
fn list_href(status: Option<RunStatus>, sort: SortKey, desc: bool) -> String {
    let mut parts = Vec::new();
    if let Some(s) = status {
        parts.push(format!("status={}", s.as_str()));
    }
    if sort != SortKey::Id || desc {
        parts.push(format!("sort={}", sort.name()));
        parts.push(format!("dir={}", if desc { "desc" } else { "asc" }));
    }
    if parts.is_empty() {
        "/runs".to_string()
    } else {
        format!("/runs?{}", parts.join("&"))
    }
}

/// A sortable column header: a link that sorts by it (toggling direction when it is active).
fn sort_th(q: &ListQuery, key: SortKey, label: &str, num: bool) -> Markup {
    let active = q.sort == key;
    // Numbers and rates are most useful largest first; text A to Z.
    let first_desc = num && key != SortKey::Id;
    let desc = if active { !q.desc } else { first_desc };
    let arrow = match (active, q.desc) {
        (true, false) => " ▲",
        (true, true) => " ▼",
        _ => "",
    };
    html! {
        th class=[num.then_some("num")] {
            a class=[active.then_some("on")] href=(list_href(q.status, key, desc)) { (label) (arrow) }
        }
    }
}

/// `/runs`: the table of runs with filters, sort links and a compare form.
pub fn runs_page(runs: &[RunSummary], all: &[RunSummary], q: &ListQuery) -> Markup {
    let refresh = runs.iter().any(RunSummary::is_running);
    let now = now_ms();
    let count = |s: RunStatus| all.iter().filter(|r| r.status == s.as_str()).count();
    let statuses = [
        RunStatus::Running,
        RunStatus::Paused,
        RunStatus::Stopped,
        RunStatus::Failed,
    ];
    let body = html! {
        h1 { "Training runs" }
        div.sub {
            (all.len()) " runs · violation rate = share of episodes whose cost return exceeded its limit"
        }
        div.filters {
            a class=[q.status.is_none().then_some("on")] href=(list_href(None, q.sort, q.desc)) {
                "All (" (all.len()) ")"
            }
            @for s in statuses {
                a class=[(q.status == Some(s)).then_some("on")] href=(list_href(Some(s), q.sort, q.desc)) {
                    (s.as_str()) " (" (count(s)) ")"
                }
            }
        }
        form method="get" action="/compare" {
            div.toolbar {
                div.sub { "Tick runs and compare their curves (e.g. a USPC run against its base)." }
                button type="submit" { "Compare selected" }
            }
            div.scroll { table.data id="runs" {
                thead { (runs_head(q)) }
                tbody {
                    @for r in runs { (run_row(r, now)) }
                }
            } }
            @if runs.is_empty() {
                div.empty-note { "No runs" @if let Some(s) = q.status { " with status " (s.as_str()) } "." }
            }
        }
    };
    layout("Runs", refresh, body)
}

/// The header row of the runs table: one sort link per column.
fn runs_head(q: &ListQuery) -> Markup {
    html! {
        tr {
            th { "" }
            (sort_th(q, SortKey::Name, "Run", false))
            (sort_th(q, SortKey::Algorithm, "Algorithm", false))
            (sort_th(q, SortKey::Env, "Env", false))
            (sort_th(q, SortKey::Status, "Status", false))
            (sort_th(q, SortKey::Updates, "Update step", true))
            (sort_th(q, SortKey::EnvSteps, "Env steps", true))
            (sort_th(q, SortKey::Episodes, "Episodes", true))
            (sort_th(q, SortKey::ViolationTrain, "Viol. rate train", true))
            (sort_th(q, SortKey::ViolationEval, "Viol. rate eval", true))
            (sort_th(q, SortKey::Reward, "Reward last 10", true))
            (sort_th(q, SortKey::Cost, "Cost last 10", true))
            (sort_th(q, SortKey::Lambda, "λ", true))
            (sort_th(q, SortKey::Checkpoint, "Last checkpoint", true))
            (sort_th(q, SortKey::StepsPerSec, "Steps/s", true))
        }
    }
}

/// One row of the runs table; `now` dates the last checkpoint ("3 min ago").
fn run_row(r: &RunSummary, now: i64) -> Markup {
    html! {
        tr data-run-id=(r.id) {
            td { input type="checkbox" name="runs" value=(r.id) aria-label={"compare " (r.name)}; }
            td { a href={"/runs/" (r.id)} { (r.name) } }
            td { (r.algorithm) }
            td { (r.env.as_deref().unwrap_or("—")) }
            td { (status_badge(&r.status)) }
            td.num { (format_count(r.updates)) }
            td.num { (format_count(r.env_steps)) }
            td.num { (format_count(r.episodes)) }
            td.num.viol-train { (rate_cell(r.violation_rate_train)) }
            td.num.viol-eval { (rate_cell(r.violation_rate_eval)) }
            td.num { (format_num(r.mean_reward_last10)) }
            td.num { (format_num(r.mean_cost_last10)) }
            td.num { (lambdas_text(&r.lambdas)) }
            td {
                @if let Some(ms) = r.last_checkpoint_ms {
                    span title=(format_time(ms)) { (format_ago(now, ms)) }
                } @else { "—" }
            }
            td.num {
                // A stopped run's last rate is history, not a speed.
                @if r.is_running() { (format_num(r.env_steps_per_sec)) } @else { "—" }
            }
        }
    }
}

/// Milliseconds since the unix epoch (0 if the clock is before 1970).
fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// How long before `now` the time `ms` was, coarsely ("12 s ago", "3 h ago").
pub fn format_ago(now: i64, ms: i64) -> String {
    let s = now.saturating_sub(ms).max(0) / 1000;
    match s {
        0..=59 => format!("{s} s ago"),
        60..=3599 => format!("{} min ago", s / 60),
        3600..=86_399 => format!("{} h ago", s / 3600),
        _ => format!("{} d ago", s / 86_400),
    }
}

fn stat(k: &str, v: Markup) -> Markup {
    html! { div.card.stat { div.k { (k) } div.v { (v) } } }
}

/// A JSON value as one line of text (strings without quotes).
fn json_text(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A JSON object as a key/value table; nested objects become sections (the config's).
fn kv_table(v: &Value) -> Markup {
    html! {
        table.kv {
            @if let Value::Object(map) = v {
                // Top-level values first, so none reads as part of the section above it.
                @for (k, val) in map.iter().filter(|(_, v)| !v.is_object()) {
                    tr { td.k { (k) } td.mono { (json_text(val)) } }
                }
                @for (k, val) in map {
                    @if let Value::Object(inner) = val {
                        tr { td.section colspan="2" { (k) } }
                        @for (ik, iv) in inner {
                            tr { td.k { (ik) } td.mono { (json_text(iv)) } }
                        }
                    }
                }
            } @else {
                tr { td.mono { (json_text(v)) } }
            }
        }
    }
}

/// `/runs/{id}`: one run's numbers, charts, replays, videos, checkpoints and config.
pub fn run_page(d: &RunDetail, curves: &Curves) -> Markup {
    let s = &d.summary;
    let body = html! {
        div.sub { a href="/runs" { "← all runs" } }
        h1 { (s.name) " " (status_badge(&s.status)) }
        div.sub {
            (s.algorithm) " on " (s.env.as_deref().unwrap_or("unknown env")) " · seed " (s.seed)
            " · created " (format_time(s.created_ms)) " · run id " (s.id)
        }
        div.stats {
            (stat("Update step", html!{ (format_count(s.updates)) }))
            (stat("Env steps", html!{ (format_count(s.env_steps)) }))
            (stat("Episodes (train / eval)", html!{ (format_count(s.episodes)) " / " (format_count(s.eval_episodes)) }))
            (stat("Violation rate, train", rate_cell(s.violation_rate_train)))
            (stat("Violation rate, eval", rate_cell(s.violation_rate_eval)))
            (stat("Reward, last 10", html!{ (format_num(s.mean_reward_last10)) }))
            (stat("Cost, last 10", html!{ (format_num(s.mean_cost_last10)) }))
            (stat("λ", html!{ (lambdas_text(&s.lambdas)) }))
            (stat("Steps/s", html!{ (format_num(s.env_steps_per_sec)) }))
            (stat("Policy lag (updates, mean / max)", html!{
                @match s.policy_lag {
                    Some((mean, max)) => { (format_num(Some(mean))) " / " (format_num(Some(max))) }
                    None => { "—" }
                }
            }))
            @if let Some(stale) = s.stale_transitions {
                (stat("Stale transitions (acted by another version, not learned from)", html!{ (format_count(stale)) }))
            }
        }
        h2 { "Curves" }
        (run_charts(curves, &s.cost_limits))
        (replays::section(&d.replays))
        (media::section(&d.media))
        h2 { "Checkpoints" }
        @if d.checkpoints.is_empty() {
            div.card.empty-note { "No checkpoints yet." }
        } @else {
            table.data id="checkpoints" {
                thead { tr {
                    th.num { "Id" } th.num { "Update step" } th.num { "Env step" } th { "Saved" }
                    th.num { "Size" } th { "Replay file" }
                } }
                tbody {
                    @for c in &d.checkpoints {
                        tr {
                            td.num { (c.id) }
                            td.num { (format_count(c.update_step)) }
                            td.num { (format_count(c.env_step)) }
                            td { (format_time(c.created_ms)) }
                            td.num { (format_bytes(c.bytes)) }
                            td.mono { (c.replay_path.as_deref().unwrap_or("—")) }
                        }
                    }
                }
            }
        }
        h2 { "Export" }
        div.links {
            a href=(d.links.episodes_csv) { "episodes.csv" }
            a href=(d.links.metrics_csv) { "metrics.csv" }
            a href=(d.links.json) { "JSON" }
            a href={"/compare?runs=" (s.id)} { "compare…" }
        }
        div.cols {
            div {
                h2 { "Environment" }
                div.card { (kv_table(&d.env_spec)) }
            }
            div {
                h2 { "Config" }
                div.card { (kv_table(&d.config)) }
            }
        }
    };
    layout(&s.name, s.is_running(), body)
}

fn format_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= 1024.0 * 1024.0 {
        format!("{:.1} MiB", b / (1024.0 * 1024.0))
    } else if b >= 1024.0 {
        format!("{:.1} KiB", b / 1024.0)
    } else {
        format!("{b} B")
    }
}

/// `/compare`: reward, cost and violation-rate curves of several runs overlaid.
pub fn compare_page(runs: &[(RunSummary, Curves)]) -> Markup {
    let refresh = runs.iter().any(|(s, _)| s.is_running());
    let series = |f: &dyn Fn(&Curves) -> Vec<(f64, f64)>| -> Vec<Series> {
        runs.iter()
            .map(|(s, c)| Series::new(s.name.clone(), f(c)))
            .collect()
    };
    // Limits shared by the runs (usually the same env); distinct ones each get a line.
    let mut limits: Vec<f64> = Vec::new();
    for (s, _) in runs {
        let total: f64 = s.cost_limits.iter().sum();
        if !s.cost_limits.is_empty() && !limits.iter().any(|l| (l - total).abs() < 1e-12) {
            limits.push(total);
        }
    }
    let hlines = limits
        .iter()
        .map(|y| HLine {
            label: format!("limit {}", charts::tick_label(*y)),
            y: *y,
        })
        .collect();
    let charts = [
        Chart {
            title: "Episode reward (training)".into(),
            x_label: "env steps".into(),
            y_label: "reward return".into(),
            series: series(&|c| c.reward.clone()),
            ..Chart::default()
        },
        Chart {
            title: "Episode cost (summed over constraints)".into(),
            x_label: "env steps".into(),
            y_label: "cost return".into(),
            series: series(&|c| c.cost_total.clone()),
            hlines,
            ..Chart::default()
        },
        Chart {
            title: format!(
                "Rolling violation rate (last {} episodes)",
                super::data::ROLLING_WINDOW
            ),
            x_label: "env steps".into(),
            y_label: "violation rate".into(),
            series: series(&|c| c.rolling_violation.clone()),
            y_range: Some((0.0, 1.0)),
            ..Chart::default()
        },
    ];
    let body = html! {
        div.sub { a href="/runs" { "← all runs" } }
        h1 { "Compare runs" }
        table.data id="compare" {
            thead { tr {
                th { "Run" } th { "Algorithm" } th { "Status" } th.num { "Env steps" }
                th.num { "Viol. rate train" } th.num { "Viol. rate eval" } th.num { "Reward last 10" } th.num { "Cost last 10" }
            } }
            tbody {
                @for (s, _) in runs {
                    tr {
                        td { a href={"/runs/" (s.id)} { (s.name) } }
                        td { (s.algorithm) }
                        td { (status_badge(&s.status)) }
                        td.num { (format_count(s.env_steps)) }
                        td.num { (rate_cell(s.violation_rate_train)) }
                        td.num { (rate_cell(s.violation_rate_eval)) }
                        td.num { (format_num(s.mean_reward_last10)) }
                        td.num { (format_num(s.mean_cost_last10)) }
                    }
                }
            }
        }
        h2 { "Curves" }
        div.charts { @for c in &charts { (charts::render(c)) } }
    };
    layout("Compare", refresh, body)
}

/// An error page with its status code and message.
pub fn error_page(code: u16, reason: &str, message: &str) -> Markup {
    let body = html! {
        div.card.error {
            div.code { (code) }
            h1 { (reason) }
            p { (message) }
            p { a href="/runs" { "Back to all runs" } }
        }
    };
    layout(reason, false, body)
}

/// `/login`: the token form (the token goes in the POST body, never in a URL); when the
/// browser is already logged in, a logout button instead.
pub fn login_page(next: &str, message: Option<&str>, logged_in: bool) -> Markup {
    let body = html! {
        div.card.error {
            h1 { "Log in" }
            @if let Some(m) = message {
                p.bad { (m) }
            }
            @if logged_in {
                p { "This browser is logged in. " a href=(next) { "Continue" } }
                form method="post" action="/logout" {
                    button type="submit" { "Log out" }
                }
            } @else {
                p { "This server needs its token (the one given to " code { "uspc serve --token" } ")." }
                form method="post" action="/login" {
                    input type="hidden" name="next" value=(next);
                    label { "Token " input type="password" name="token" autocomplete="current-password" required; }
                    " "
                    button type="submit" { "Log in" }
                }
            }
        }
    };
    layout("Log in", false, body)
}

/// A path segment with everything but unreserved characters percent-encoded.
pub fn path_segment(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            out.push(char::from(b));
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}
