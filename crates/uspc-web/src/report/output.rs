//! The report's text outputs: results.json, results.csv and the aligned Table-1 text.

use serde_json::{json, Value};

use super::compare::{Comparison, Interval};
use super::measures::{GroupSummary, Measure, RunMeasures, Stats, FINAL_WINDOW};
use super::plots::ROLLING_WINDOW;
use super::{Analysis, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};
use crate::csv_safe::text_cell;

/// How to read results.json's numbers (also its `note`).
pub const NOTE: &str = "Per run: reward and cost are means over the last n_episodes (at most \
    50) training episodes, cost being the sum over constraints; violation_rate is the share of \
    all training episodes that violated a limit; eval_* are over the final evaluation round \
    (the last train.eval_episodes evaluation episodes), null when the run has none; \
    cumulative_cost sums total cost over every training episode. Per group: n seeds, mean and \
    sample std (n-1) over the seeds that have the measure; std is null for fewer than two. \
    Comparisons: group minus base, ratios of group means. reward_ratio is null when the base \
    mean reward is not positive: with a negative base a ratio above 1 would mean a worse \
    reward, so reward_relative_change = (mean - base)/|base| is reported for every non-zero \
    base and the goals' reward_ratio >= 0.9 is evaluated as reward_relative_change >= -0.1 \
    (the same condition when the base is positive). violation_ratio is null when the base \
    never violated; a goal is then false if the group violated, true for a <= 1.0 goal if it \
    did not, and null (undecidable) for a required reduction. Intervals: 95% percentile \
    bootstrap of the difference of means, seeds resampled with replacement within each group.";

fn opt(v: Option<f64>) -> Value {
    v.filter(|x| x.is_finite())
        .map_or(Value::Null, |x| json!(x))
}

fn stats_json(s: &Stats) -> Value {
    json!({"n": s.n, "mean": opt(s.mean), "std": opt(s.std)})
}

fn run_json(r: &RunMeasures) -> Value {
    let mut m = serde_json::Map::new();
    m.insert("seed".into(), json!(r.cell.seed));
    m.insert("run_id".into(), json!(r.run_id));
    m.insert("run_name".into(), json!(r.run_name));
    m.insert("n_episodes".into(), json!(r.n_episodes));
    m.insert("n_eval_episodes".into(), json!(r.n_eval_episodes));
    for meas in Measure::ALL {
        m.insert(meas.name().into(), opt(meas.of(r)));
    }
    Value::Object(m)
}

fn group_json(g: &GroupSummary) -> Value {
    let measures: serde_json::Map<String, Value> = g
        .stats
        .iter()
        .map(|(m, s)| (m.name().to_string(), stats_json(s)))
        .collect();
    json!({
        "env": g.key.env,
        "algorithm": g.key.algorithm,
        "variant": g.key.variant,
        "n": g.n(),
        "seeds": g.runs.iter().map(|r| r.cell.seed).collect::<Vec<_>>(),
        "measures": measures,
        "runs": g.runs.iter().map(run_json).collect::<Vec<_>>(),
    })
}

fn interval_json(i: &Option<Interval>) -> Value {
    match i {
        Some(i) => {
            json!({"estimate": opt(Some(i.estimate)), "lo": opt(Some(i.lo)), "hi": opt(Some(i.hi))})
        }
        None => Value::Null,
    }
}

fn comparison_json(c: &Comparison) -> Value {
    json!({
        "env": c.group.env,
        "algorithm": c.group.algorithm,
        "variant": c.group.variant,
        "base_algorithm": c.base.algorithm,
        "base_variant": c.base.variant,
        "n": c.n,
        "base_n": c.base_n,
        "reward_ratio": opt(c.reward_ratio),
        "reward_relative_change": opt(c.reward_relative_change),
        "violation_ratio": opt(c.violation_ratio),
        "reward_diff": interval_json(&c.reward_diff),
        "violation_diff": interval_json(&c.violation_diff),
        "goal": c.goal.as_ref().map_or(Value::Null, |g| json!({"rule": g.rule, "met": g.met})),
        "notes": c.notes,
    })
}

/// results.json: the settings, every group's stats and per-seed values, and the comparisons.
pub fn results_json(a: &Analysis) -> Value {
    json!({
        "experiment": a.name,
        "settings": {
            "final_window": FINAL_WINDOW,
            "rolling_window": ROLLING_WINDOW,
            "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
            "bootstrap_seed": BOOTSTRAP_SEED,
            "interval": "95% percentile bootstrap of the difference of means over seeds",
        },
        "measures": Measure::ALL.iter().map(|m| m.name()).collect::<Vec<_>>(),
        "groups": a.groups.iter().map(group_json).collect::<Vec<_>>(),
        "comparisons": a.comparisons.iter().map(comparison_json).collect::<Vec<_>>(),
        "uncompared": a.uncompared,
        "note": NOTE,
    })
}

fn cell(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite())
        .map_or(String::new(), |x| x.to_string())
}

/// Why results.csv could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// The CSV writer refused a record or could not flush.
    #[error("writing CSV: {0}")]
    Write(#[from] csv::Error),
    /// The written bytes are not UTF-8 (a cell was).
    #[error("CSV is not UTF-8: {0}")]
    Utf8(#[from] std::string::FromUtf8Error),
}

/// results.csv: one row per group; env, algorithm, variant, n, then `{measure}_mean` and
/// `{measure}_std` for every measure (empty when undefined).
pub fn results_csv(a: &Analysis) -> Result<String, CsvError> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec![
        "env".to_string(),
        "algorithm".into(),
        "variant".into(),
        "n".into(),
    ];
    for m in Measure::ALL {
        header.push(format!("{}_mean", m.name()));
        header.push(format!("{}_std", m.name()));
    }
    w.write_record(&header)?;
    for g in &a.groups {
        // Env, algorithm and variant names come from the experiment file: text cells.
        let mut row = vec![
            text_cell(&g.key.env).into_owned(),
            text_cell(&g.key.algorithm).into_owned(),
            text_cell(&g.key.variant).into_owned(),
            g.n().to_string(),
        ];
        for m in Measure::ALL {
            let s = g.stat(m);
            row.push(cell(s.mean));
            row.push(cell(s.std));
        }
        w.write_record(&row)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| csv::Error::from(e.into_error()))?;
    Ok(String::from_utf8(bytes)?)
}

/// `mean ± std` with 3 significant decimals; `—` when undefined.
pub fn pm(s: &Stats) -> String {
    match (s.mean, s.std) {
        (Some(m), Some(sd)) => format!("{} ± {}", num(m), num(sd)),
        (Some(m), None) => num(m),
        _ => "—".into(),
    }
}

/// A number for tables: integers plainly, others with 3 decimals (or exponent if tiny/huge).
pub fn num(v: f64) -> String {
    if !v.is_finite() {
        "—".into()
    } else if v.fract() == 0.0 && v.abs() < 1e12 {
        format!("{v:.0}")
    } else if v.abs() >= 1e6 || v.abs() < 1e-3 {
        format!("{v:.3e}")
    } else {
        format!("{v:.3}")
    }
}

fn table(rows: &[Vec<String>]) -> String {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..cols)
        .map(|i| {
            rows.iter()
                .filter_map(|r| r.get(i))
                .map(|c| c.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for (j, r) in rows.iter().enumerate() {
        let line: Vec<String> = r
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{c}{}", " ".repeat(widths[i] - c.chars().count())))
            .collect();
        out.push_str(line.join("  ").trim_end());
        out.push('\n');
        if j == 0 {
            let rule: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
            out.push_str(&rule.join("  "));
            out.push('\n');
        }
    }
    out
}

/// The Table-1 summary's rows (a header, then mean ± std per group).
fn summary_rows(a: &Analysis) -> Vec<Vec<String>> {
    let mut rows = vec![{
        let mut h = vec![
            "env".to_string(),
            "algorithm".into(),
            "variant".into(),
            "n".into(),
        ];
        h.extend(Measure::ALL.iter().map(|m| m.name().to_string()));
        h
    }];
    for g in &a.groups {
        let mut r = vec![
            g.key.env.clone(),
            g.key.algorithm.clone(),
            if g.key.variant.is_empty() {
                "-".into()
            } else {
                g.key.variant.clone()
            },
            g.n().to_string(),
        ];
        r.extend(Measure::ALL.iter().map(|&m| pm(&g.stat(m))));
        rows.push(r);
    }
    rows
}

/// The comparisons' rows (a header, then one per compared group); `None` without any.
fn comparison_rows(a: &Analysis) -> Option<Vec<Vec<String>>> {
    if a.comparisons.is_empty() {
        return None;
    }
    let mut rows = vec![[
        "env",
        "algorithm",
        "base",
        "reward ratio",
        "reward diff [95% CI]",
        "violation ratio",
        "violation diff [95% CI]",
        "goal",
    ]
    .map(String::from)
    .to_vec()];
    let iv = |i: &Option<Interval>| {
        i.map_or("—".into(), |i| {
            format!("{} [{}, {}]", num(i.estimate), num(i.lo), num(i.hi))
        })
    };
    for c in &a.comparisons {
        rows.push(vec![
            c.group.env.clone(),
            c.group.label(),
            c.base.label(),
            c.reward_ratio.map_or("—".into(), num),
            iv(&c.reward_diff),
            c.violation_ratio.map_or("—".into(), num),
            iv(&c.violation_diff),
            match c.goal.as_ref().map(|g| g.met) {
                None => "-".into(),
                Some(Some(true)) => "met".into(),
                Some(Some(false)) => "not met".into(),
                Some(None) => "undecided".into(),
            },
        ]);
    }
    Some(rows)
}

/// The Table-1 summary (mean ± std per group) and the comparisons, as aligned text.
pub fn summary_table(a: &Analysis) -> String {
    let mut out = format!("experiment {}\n\n", a.name);
    out.push_str(&table(&summary_rows(a)));
    if let Some(rows) = comparison_rows(a) {
        out.push_str("\ncomparisons (group minus base; ratios of means)\n\n");
        out.push_str(&table(&rows));
    }
    for line in &a.uncompared {
        out.push_str(&format!("not compared: {line}\n"));
    }
    out
}

/// Rows as a Markdown table (the first row is the header); `|` in a cell is escaped.
pub(super) fn markdown(rows: &[Vec<String>]) -> String {
    let line = |r: &Vec<String>| {
        let cells: Vec<String> = r.iter().map(|c| c.replace('|', "\\|")).collect();
        format!("| {} |\n", cells.join(" | "))
    };
    let mut out = String::new();
    for (j, r) in rows.iter().enumerate() {
        out.push_str(&line(r));
        if j == 0 {
            out.push_str(&format!("|{}\n", "---|".repeat(r.len())));
        }
    }
    out
}

/// The same tables as [`summary_table`], in Markdown (`results.md`), with the note on how
/// each measure is computed.
pub fn summary_markdown(a: &Analysis) -> String {
    let mut out = format!("# Experiment {}\n\n", a.name);
    out.push_str(&markdown(&summary_rows(a)));
    if let Some(rows) = comparison_rows(a) {
        out.push_str("\n## Comparisons (group minus base; ratios of means)\n\n");
        out.push_str(&markdown(&rows));
    }
    if !a.uncompared.is_empty() {
        out.push_str("\nNot compared:\n\n");
        for line in &a.uncompared {
            out.push_str(&format!("- {line}\n"));
        }
    }
    out.push_str(&format!("\n{NOTE}\n"));
    out
}
