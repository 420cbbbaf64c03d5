//! `FilterAction`: the certified-action filter (`uspc_core::shield`) on a run's published
//! snapshot. Inputs are checked as `ScoreAction` checks them, on the caller's thread; the
//! search runs on the run's gathering thread ([`super::batching`], one search for every call
//! queued with the same options) or the blocking pool, and never waits for a training step.

use std::sync::Arc;

use uspc_core::shield::{FilterOptions, Filtered};
use uspc_core::InferenceSnapshot;

use super::batching::{self, FilterCall};
use super::error::ServiceResult;
use super::query::{
    check_safety_query, next_stream, verdicts, ScoreOutcome, FILTER_STREAM_BASE, MAX_ACT_ROWS,
};
use super::run::LiveRun;

/// The filter's answer, with the scores at the returned actions.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterOutcome {
    /// `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Per row: certified under every constraint's surrogate with the margin.
    pub certified: Vec<bool>,
    /// Per row: the action differs from the proposal.
    pub modified: Vec<bool>,
    /// Per row: L2 distance moved.
    pub distance: Vec<f32>,
    /// Per constraint scores and safe flags at the returned actions, and the model version.
    pub scores: ScoreOutcome,
}

impl FilterOutcome {
    /// The filter's answer for `n` rows, with `ScoreAction`'s verdicts at its actions.
    pub fn new(snap: &InferenceSnapshot, f: Filtered, n: usize) -> Self {
        Self {
            scores: verdicts(snap, f.scores, n),
            actions: f.actions,
            certified: f.certified,
            modified: f.modified,
            distance: f.distance,
        }
    }
}

/// `FilterAction`: one proposal per observation, filtered under `opts`.
pub async fn filter(
    run: Arc<LiveRun>,
    obs: Vec<f32>,
    proposals: Vec<f32>,
    opts: FilterOptions,
) -> ServiceResult<FilterOutcome> {
    let n = check_safety_query(&run, &obs, MAX_ACT_ROWS, 1, &proposals)?;
    opts.validate()?;
    let call = FilterCall {
        obs,
        proposals,
        opts,
        n,
        stream: next_stream(&run, FILTER_STREAM_BASE),
    };
    batching::filter(run, call).await
}
