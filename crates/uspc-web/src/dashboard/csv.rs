//! CSV export of a run's episodes and metrics (RFC 4180 quoting, oldest row first). Text cells
//! (worker and episode ids, metric names and string values) go through
//! [`text_cell`] so no cell starts a spreadsheet formula; numbers are written as they are.

use std::collections::BTreeSet;
use std::fmt::Write;

use serde_json::Value;

use crate::csv_safe::text_cell;
use uspc_store::{EpisodeRow, MetricRow};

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
        .map(|r| r.episode.costs.len())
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
            r.episode.eval.to_string(),
            text_cell(&r.episode.worker_id).into_owned(),
            text_cell(&r.episode.episode_id).into_owned(),
            r.episode.env_step.to_string(),
            r.episode.length.to_string(),
            r.episode.reward.to_string(),
            r.episode.violated.to_string(),
        ]
        .into_iter()
        .chain((0..k).map(|i| {
            r.episode
                .costs
                .get(i)
                .map(f64::to_string)
                .unwrap_or_default()
        }))
        .chain([
            r.ended_ms.to_string(),
            r.episode.shield.steps.to_string(),
            r.episode.shield.modified.to_string(),
            r.episode.shield.distance.to_string(),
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
            Some(i) => text_cell(&format!("{k}_{i}")).into_owned(),
            None => text_cell(k).into_owned(),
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

/// A JSON value as CSV text: numbers bare, strings spreadsheet-safe, null or missing empty,
/// the rest JSON.
fn value_text(v: Option<&Value>) -> String {
    match v {
        None | Some(Value::Null) => String::new(),
        Some(Value::String(s)) => text_cell(s).into_owned(),
        Some(Value::Number(n)) => n.to_string(),
        Some(Value::Bool(b)) => b.to_string(),
        Some(other) => {
            let mut s = String::new();
            let _ = write!(s, "{other}");
            text_cell(&s).into_owned()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn fields_are_quoted_only_when_needed() {
        assert_eq!(field("plain"), "plain");
        assert_eq!(field("a,b"), "\"a,b\"");
        assert_eq!(field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(field("two\nlines"), "\"two\nlines\"");
    }

    #[test]
    fn metric_values_escape_text_but_keep_numbers() {
        let cases = [
            (json!(-0.5), "-0.5"),
            (json!(-3), "-3"),
            (json!("=cmd|' /C calc'!A0"), "'=cmd|' /C calc'!A0"),
            (json!("-x"), "'-x"),
            (json!(true), "true"),
        ];
        for (v, want) in cases {
            assert_eq!(value_text(Some(&v)), want, "{v}");
        }
    }

    #[test]
    fn episode_rows_escape_ids_and_keep_negative_rewards() {
        let row = EpisodeRow {
            id: 1,
            run_id: 1,
            ended_ms: 0,
            episode: uspc_store::NewEpisode {
                worker_id: "=HYPERLINK(\"http://evil\",\"x\")".into(),
                episode_id: "@ep".into(),
                eval: false,
                reward: -0.5,
                costs: vec![-1.0],
                length: 1,
                violated: false,
                env_step: 1,
                shield: Default::default(),
            },
        };
        let out = episodes(&[row], 0);
        let line = out.lines().nth(1).unwrap();
        assert!(
            line.starts_with("1,false,\"'=HYPERLINK(\"\"http://evil\"\",\"\"x\"\")\",'@ep,"),
            "{line}"
        );
        assert!(line.contains(",-0.5,false,-1,"), "{line}");
    }
}
