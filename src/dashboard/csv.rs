//! CSV export of a run's episodes and metrics (RFC 4180 quoting, oldest row first).

use std::collections::BTreeSet;
use std::fmt::Write;

use serde_json::Value;

use crate::store::{EpisodeRow, MetricRow};

/// One field, quoted when it holds a comma, quote or line break (quotes doubled).
pub fn field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn push_row(out: &mut String, fields: impl IntoIterator<Item = String>) {
    let mut first = true;
    for f in fields {
        if !first {
            out.push(',');
        }
        first = false;
        out.push_str(&field(&f));
    }
    out.push_str("\r\n");
}

/// Episodes as CSV, one `cost_<i>` column per constraint; `rows` may come newest first, the
/// output is oldest first.
pub fn episodes(rows: &[EpisodeRow], num_costs: usize) -> String {
    let k = rows
        .iter()
        .map(|r| r.costs.len())
        .max()
        .unwrap_or(0)
        .max(num_costs);
    let mut out = String::new();
    let header = [
        "id",
        "eval",
        "worker_id",
        "episode_id",
        "env_step",
        "length",
        "reward",
        "violated",
    ]
    .into_iter()
    .map(String::from)
    .chain((0..k).map(|i| format!("cost_{i}")))
    .chain(
        [
            "ended_ms",
            "shield_steps",
            "shield_modified",
            "shield_distance",
        ]
        .map(String::from),
    );
    push_row(&mut out, header);
    let mut sorted: Vec<&EpisodeRow> = rows.iter().collect();
    sorted.sort_by_key(|r| r.id);
    for r in sorted {
        let fields = [
            r.id.to_string(),
            r.eval.to_string(),
            r.worker_id.clone(),
            r.episode_id.clone(),
            r.env_step.to_string(),
            r.length.to_string(),
            r.reward.to_string(),
            r.violated.to_string(),
        ]
        .into_iter()
        .chain((0..k).map(|i| r.costs.get(i).map(f64::to_string).unwrap_or_default()))
        .chain([
            r.ended_ms.to_string(),
            r.shield.steps.to_string(),
            r.shield.modified.to_string(),
            r.shield.distance.to_string(),
        ]);
        push_row(&mut out, fields);
    }
    out
}

/// A metrics column: a scalar key, or one element of an array-valued key (`cost_loss_0`).
type Column = (String, Option<usize>);

/// Metrics as CSV: fixed columns, then one column per scalar key and per array element found
/// in any row (sorted by key, then index); missing values and nulls are empty.
pub fn metrics(rows: &[MetricRow]) -> String {
    let mut columns: BTreeSet<Column> = BTreeSet::new();
    for r in rows {
        if let Value::Object(map) = &r.values {
            for (k, v) in map {
                match v {
                    Value::Array(a) => columns.extend((0..a.len()).map(|i| (k.clone(), Some(i)))),
                    _ => {
                        columns.insert((k.clone(), None));
                    }
                }
            }
        }
    }
    let mut out = String::new();
    let header = ["id", "update_step", "env_step", "ts_ms"]
        .into_iter()
        .map(String::from)
        .chain(columns.iter().map(|(k, i)| match i {
            Some(i) => format!("{k}_{i}"),
            None => k.clone(),
        }));
    push_row(&mut out, header);
    let mut sorted: Vec<&MetricRow> = rows.iter().collect();
    sorted.sort_by_key(|r| (r.update_step, r.id));
    for r in sorted {
        let fields = [
            r.id.to_string(),
            r.update_step.to_string(),
            r.env_step.to_string(),
            r.ts_ms.to_string(),
        ]
        .into_iter()
        .chain(columns.iter().map(|(k, i)| {
            let v = r.values.get(k);
            let v = match (v, i) {
                (Some(Value::Array(a)), Some(i)) => a.get(*i),
                (Some(Value::Array(_)), None) | (_, Some(_)) => None,
                (v, None) => v,
            };
            value_text(v)
        }));
        push_row(&mut out, fields);
    }
    out
}

/// A JSON value as CSV text: numbers and strings bare, null or missing empty, the rest JSON.
fn value_text(v: Option<&Value>) -> String {
    match v {
        None | Some(Value::Null) => String::new(),
        Some(Value::String(s)) => s.clone(),
        Some(Value::Number(n)) => n.to_string(),
        Some(Value::Bool(b)) => b.to_string(),
        Some(other) => {
            let mut s = String::new();
            let _ = write!(s, "{other}");
            s
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_quoted_only_when_needed() {
        assert_eq!(field("plain"), "plain");
        assert_eq!(field("a,b"), "\"a,b\"");
        assert_eq!(field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(field("two\nlines"), "\"two\nlines\"");
    }
}
