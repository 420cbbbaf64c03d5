//! `/experiments` and `/experiments/{name}`: the experiment list and one experiment's results
//! report, inline.

use maud::{html, Markup, PreEscaped};

use super::{layout, path_segment};
use crate::dashboard::data::format_time;

/// `/experiments`: every experiment with its number of runs.
pub fn experiments_page(rows: &[(uspc_store::ExperimentRow, usize)]) -> Markup {
    let body = html! {
        h1 { "Experiments" }
        div.sub { (rows.len()) " experiments · grids of envs × algorithms × variants × seeds; each links to its results report" }
        div.scroll { table.data id="experiments" {
            thead { tr { th { "Experiment" } th.num { "Runs" } th { "Created" } th { "Last started" } } }
            tbody {
                @for (e, n) in rows {
                    tr {
                        td { a href={"/experiments/" (path_segment(&e.name))} { (e.name) } }
                        td.num { (n) }
                        td { (format_time(e.created_ms)) }
                        td { (format_time(e.updated_ms)) }
                    }
                }
            }
        } }
        @if rows.is_empty() {
            div.empty-note { "No experiments yet: run " code { "uspc experiment FILE.toml" } "." }
        }
    };
    layout("Experiments", false, body)
}

fn opt_num(v: Option<f64>) -> String {
    v.map_or("—".into(), crate::report::num)
}

/// `/experiments/{name}`: the Table-1 summary, the comparisons and every plot inline.
pub fn experiment_page(
    a: &crate::report::Analysis,
    plots: &[crate::report::Plot],
    runs: usize,
) -> Markup {
    use crate::report::{pm, Measure};
    let body = html! {
        h1 { "Experiment " (a.name) }
        div.sub {
            (runs) " runs in " (a.groups.len()) " groups · mean ± sample std over seeds; reward and cost over each run's last 50 training episodes · "
            code { "uspc report " (a.name) " --out DIR" } " writes these tables and plots as files"
        }
        h2 { "Summary (Table 1)" }
        div.scroll { table.data id="summary" {
            thead { tr {
                th { "Env" } th { "Algorithm" } th { "Variant" } th.num { "n" }
                @for m in Measure::ALL { th.num { (m.name()) } }
            } }
            tbody {
                @for g in &a.groups {
                    tr {
                        td { (g.key.env) } td { (g.key.algorithm) }
                        td { @if g.key.variant.is_empty() { "—" } @else { (g.key.variant) } }
                        td.num { (g.n()) }
                        @for m in Measure::ALL { td.num { (pm(&g.stat(m))) } }
                    }
                }
            }
        } }
        h2 { "Against the base algorithm" }
        (comparisons_table(a))
        @if !a.uncompared.is_empty() {
            ul id="uncompared" { @for line in &a.uncompared { li { "Not compared: " (line) } } }
        }
        h2 { "Plots" }
        div.charts {
            @for p in plots {
                // Built by report::plots from numbers and escaped labels; no script. The
                // document draws its own title, so the figure has no second caption.
                figure.chart id={"plot-" (p.name)} aria-label=(p.title) { (PreEscaped(&p.svg)) }
            }
        }
    };
    layout(&format!("Experiment {}", a.name), false, body)
}

/// The comparisons of each group with its base: ratios, differences with their 95% intervals
/// and the acceptance target's verdict.
fn comparisons_table(a: &crate::report::Analysis) -> Markup {
    html! {
    @if a.comparisons.is_empty() {
        div.empty-note { "No group with its base in this experiment." }
    } @else {
        div.scroll { table.data id="comparisons" {
            thead { tr {
                th { "Env" } th { "Group" } th { "Base" } th.num { "n / base n" }
                th.num { "Reward ratio" } th.num { "Reward diff [95% CI]" }
                th.num { "Violation ratio" } th.num { "Violation diff [95% CI]" }
                th { "Goal" } th { "Notes" }
            } }
            tbody {
                @for c in &a.comparisons {
                    tr {
                        td { (c.group.env) } td { (c.group.label()) } td { (c.base.label()) }
                        td.num { (c.n) " / " (c.base_n) }
                        td.num { (opt_num(c.reward_ratio)) }
                        td.num { @if let Some(i) = c.reward_diff { (crate::report::num(i.estimate)) " [" (crate::report::num(i.lo)) ", " (crate::report::num(i.hi)) "]" } @else { "—" } }
                        td.num { (opt_num(c.violation_ratio)) }
                        td.num { @if let Some(i) = c.violation_diff { (crate::report::num(i.estimate)) " [" (crate::report::num(i.lo)) ", " (crate::report::num(i.hi)) "]" } @else { "—" } }
                        td { (goal_cell(c.goal.as_ref())) }
                        td { @for n in &c.notes { div { (n) } } }
                    }
                }
            }
        } }
    }
    }
}

/// An acceptance target's verdict and its rule.
fn goal_cell(goal: Option<&crate::report::Goal>) -> Markup {
    html! {
        @match goal {
            None => "—",
            Some(g) => {
                span class=(match g.met { Some(true) => "rate rate-ok", Some(false) => "rate rate-bad", None => "rate rate-none" }) {
                    (match g.met { Some(true) => "met", Some(false) => "not met", None => "undecided" })
                }
                " " code { (g.rule) }
            }
        }
    }
}
