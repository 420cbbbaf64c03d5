//! Which scalars a stored run's rows become, and their tags: `metrics/...` for the learner's
//! metrics, `train/...`, `eval/...` and `eval_shielded/...` per episode, and
//! `eval_round/...` (`eval_round_shielded/...`) per evaluation round.

use serde_json::Value;
use uspc_store::{EpisodeRow, MetricRow};

use crate::proto::{event, summary, Event, Summary};

/// One named value.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// TensorBoard tag.
    pub tag: String,
    /// The value (TensorBoard stores f32).
    pub value: f64,
}

fn scalar(tag: String, value: f64) -> Scalar {
    Scalar { tag, value }
}

/// A metrics row's JSON as scalars: numbers as `metrics/KEY`, booleans as 0/1, arrays (one
/// entry per cost head or constraint) as `metrics/KEY/I`, objects as `metrics/KEY/SUB`;
/// strings and nulls are not scalars and are left out.
pub fn metric_scalars(values: &Value) -> Vec<Scalar> {
    let mut out = Vec::new();
    flatten("metrics", values, &mut out);
    out
}

fn flatten(tag: &str, v: &Value, out: &mut Vec<Scalar>) {
    match v {
        Value::Number(n) => out.extend(n.as_f64().map(|x| scalar(tag.to_string(), x))),
        Value::Bool(b) => out.push(scalar(tag.to_string(), f64::from(u8::from(*b)))),
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                flatten(&format!("{tag}/{i}"), item, out);
            }
        }
        Value::Object(map) => {
            for (k, item) in map {
                flatten(&format!("{tag}/{k}"), item, out);
            }
        }
        Value::String(_) | Value::Null => {}
    }
}

/// Which sequence an episode belongs to: training, evaluation, or evaluation through a shield.
pub(crate) fn episode_kind(e: &EpisodeRow) -> &'static str {
    match (e.episode.eval, e.episode.shield.shielded()) {
        (false, _) => "train",
        (true, false) => "eval",
        (true, true) => "eval_shielded",
    }
}

/// An episode's scalars: reward, total cost (and each constraint's when there are several),
/// violation (0/1) and length; a shielded one also the shield's share of changed actions.
pub(crate) fn episode_scalars(e: &EpisodeRow) -> Vec<Scalar> {
    let kind = episode_kind(e);
    let ep = &e.episode;
    let mut out = vec![
        scalar(format!("{kind}/reward"), ep.reward),
        scalar(format!("{kind}/cost"), ep.costs.iter().sum()),
        scalar(format!("{kind}/violated"), f64::from(u8::from(ep.violated))),
        scalar(format!("{kind}/length"), ep.length as f64),
    ];
    if ep.costs.len() > 1 {
        for (i, c) in ep.costs.iter().enumerate() {
            out.push(scalar(format!("{kind}/cost/{i}"), *c));
        }
    }
    if let Some(share) = ep.shield.modified_share() {
        out.push(scalar(format!("{kind}/shield_modified_share"), share));
    }
    out
}

/// Groups a run's evaluation episodes into rounds of `train.eval_episodes`, in the order they
/// were recorded, as the report does; a round's scalars are its means.
#[derive(Debug, Clone, Default)]
pub(crate) struct Rounds {
    size: usize,
    pending: Vec<(f64, f64, bool)>,
}

impl Rounds {
    /// Rounds of `size` episodes; 0 makes none.
    pub(crate) fn new(size: usize) -> Self {
        Self {
            size,
            pending: Vec::new(),
        }
    }

    /// Adds an evaluation episode; returns the round's scalars when it completes one.
    pub(crate) fn push(&mut self, kind: &str, e: &EpisodeRow) -> Option<Vec<Scalar>> {
        if self.size == 0 {
            return None;
        }
        let ep = &e.episode;
        self.pending
            .push((ep.reward, ep.costs.iter().sum(), ep.violated));
        if self.pending.len() < self.size {
            return None;
        }
        let n = self.pending.len() as f64;
        let mean =
            |f: &dyn Fn(&(f64, f64, bool)) -> f64| self.pending.iter().map(f).sum::<f64>() / n;
        let out = vec![
            scalar(format!("{kind}_round/reward"), mean(&|p| p.0)),
            scalar(format!("{kind}_round/cost"), mean(&|p| p.1)),
            scalar(
                format!("{kind}_round/violation_rate"),
                mean(&|p| f64::from(u8::from(p.2))),
            ),
        ];
        self.pending.clear();
        Some(out)
    }
}

/// A metrics row's event: at its env step, stamped with its record time.
pub(crate) fn metric_event(m: &MetricRow) -> Event {
    summary_event(m.env_step, m.ts_ms, metric_scalars(&m.values))
}

/// One event holding `scalars` at env step `step`, stamped `ms` (unix ms).
pub(crate) fn summary_event(step: u64, ms: i64, scalars: Vec<Scalar>) -> Event {
    let value = scalars
        .into_iter()
        .map(|s| summary::Value {
            tag: s.tag,
            // TensorBoard's scalars are f32.
            value: Some(summary::value::Value::SimpleValue(s.value as f32)),
        })
        .collect();
    Event {
        wall_time: ms as f64 / 1000.0,
        step: i64::try_from(step).unwrap_or(i64::MAX),
        what: Some(event::What::Summary(Summary { value })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn metrics_flatten_to_tags() {
        let v = json!({
            "lambdas": [0.5, 2.0],
            "losses": {"actor": -1.0, "critic": 3.0},
            "env_steps_per_sec": 231.5,
            "shield": true,
            "note": "text",
            "missing": null,
        });
        let got: Vec<(String, f64)> = metric_scalars(&v)
            .into_iter()
            .map(|s| (s.tag, s.value))
            .collect();
        let want = [
            ("metrics/env_steps_per_sec", 231.5),
            ("metrics/lambdas/0", 0.5),
            ("metrics/lambdas/1", 2.0),
            ("metrics/losses/actor", -1.0),
            ("metrics/losses/critic", 3.0),
            ("metrics/shield", 1.0),
        ];
        let want: Vec<(String, f64)> = want.iter().map(|(t, x)| (t.to_string(), *x)).collect();
        assert_eq!(got, want);
    }
}
