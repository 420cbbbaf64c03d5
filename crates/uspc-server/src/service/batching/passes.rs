//! The gathered passes: every queued call of one kind answered from one snapshot, each call
//! with its own rows of the shared results and its own random stream.

use std::borrow::Cow;

use tokio::sync::oneshot;

use uspc_core::rng::{fill_uniform_box, rng_for, CoreRng};
use uspc_core::shield::{self, CallRows};
use uspc_core::InferenceSnapshot;

use super::{ActCall, FilterCall, Job, ScoreCall};
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::filter::FilterOutcome;
use crate::service::query::{verdicts, ActMode, Actions, ScoreOutcome};
use crate::service::run::LiveRun;

/// A failure of a pass several calls shared, for each of them: bad input stays bad input,
/// anything else is internal (logged where it is mapped, not sent).
fn shared_failure(e: &uspc_core::Error) -> ServiceError {
    match e {
        uspc_core::Error::Input(m) => ServiceError::from(uspc_core::Error::Input(m.clone())),
        other => ServiceError::internal("inference", other),
    }
}

/// Answers every job of a batch from one snapshot: one pass for the `Act` calls, one per
/// candidate count for the `ScoreAction` calls, one search per set of options for the
/// `FilterAction` calls.
pub(super) fn run_batch(run: &LiveRun, jobs: Vec<Job>) {
    let snap = run.snapshot.load_full();
    let (mut acts, mut scores, mut filters) = (Vec::new(), Vec::new(), Vec::new());
    for j in jobs {
        match j {
            Job::Act(c, tx) => acts.push((c, tx)),
            Job::Score(c, tx) => scores.push((c, tx)),
            Job::Filter(c, tx) => filters.push((c, tx)),
        }
    }
    answer_in_groups(acts, |_, _| true, |calls| act_batch(run, &snap, calls));
    answer_in_groups(scores, |a, b| a.k == b.k, |calls| score_batch(&snap, calls));
    answer_in_groups(
        filters,
        |a, b| a.opts == b.opts,
        |calls| filter_batch(run, &snap, calls),
    );
}

/// Answers `queued` calls group by group, in order of first arrival: the calls `same` puts
/// together share one `pass`, and each answer goes back to its caller.
fn answer_in_groups<C, T>(
    mut queued: Vec<(C, oneshot::Sender<ServiceResult<T>>)>,
    same: impl Fn(&C, &C) -> bool,
    mut pass: impl FnMut(&[&C]) -> Vec<ServiceResult<T>>,
) {
    while !queued.is_empty() {
        let first = queued.remove(0);
        let (mut group, rest): (Vec<_>, Vec<_>) =
            queued.into_iter().partition(|(c, _)| same(c, &first.0));
        group.insert(0, first);
        queued = rest;
        let calls: Vec<&C> = group.iter().map(|(c, _)| c).collect();
        let answers = pass(&calls);
        for ((_, tx), a) in group.into_iter().zip(answers) {
            // A caller that went away needs no answer.
            let _ = tx.send(a);
        }
    }
}

/// Actions for every call: warm-up calls draw uniformly, the others share one policy pass.
pub(super) fn act_batch(
    run: &LiveRun,
    snap: &InferenceSnapshot,
    calls: &[&ActCall],
) -> Vec<ServiceResult<Actions>> {
    let spec = &run.plan.spec;
    let ad = spec.act_dim();
    let obs = joined(
        (calls.iter())
            .filter(|c| c.mode != ActMode::Warmup)
            .map(|c| &c.obs[..]),
    );
    let outputs = (!obs.is_empty()).then(|| snap.policy.outputs(&obs));
    let mut first = 0;
    calls
        .iter()
        .map(|c| {
            let mut out = vec![0f32; c.rows * ad];
            let mut rng = rng_for(run.plan.config.seed, c.stream);
            let rows = first..first + c.rows;
            match (c.mode, &outputs) {
                (ActMode::Warmup, _) => {
                    fill_uniform_box(&mut rng, &spec.act_low, &spec.act_high, &mut out)
                }
                (_, Some(Err(e))) => return Err(shared_failure(e)),
                (ActMode::Explore, Some(Ok(o))) => {
                    first += c.rows;
                    let sigma = run.plan.config.td3.exploration_noise as f32;
                    snap.policy
                        .explore_rows(o, rows, sigma, &mut rng, &mut out)?;
                }
                (ActMode::Deterministic, Some(Ok(o))) => {
                    first += c.rows;
                    snap.policy.act_rows(o, rows, &mut out)?;
                }
                (_, None) => return Err(ServiceError::internal("act", "no policy pass")),
            }
            Ok(Actions {
                actions: out,
                model_version: snap.version,
            })
        })
        .collect()
}

/// The calls' inputs end to end; a lone call's are borrowed, not copied.
fn joined<'a>(mut parts: impl Iterator<Item = &'a [f32]>) -> Cow<'a, [f32]> {
    let Some(first) = parts.next() else {
        return Cow::Borrowed(&[]);
    };
    match parts.next() {
        None => Cow::Borrowed(first),
        Some(second) => {
            let mut all = [first, second].concat();
            parts.for_each(|p| all.extend_from_slice(p));
            Cow::Owned(all)
        }
    }
}

/// Scores for calls that all have the same candidate count: one pass over their rows.
pub(super) fn score_batch(
    snap: &InferenceSnapshot,
    calls: &[&ScoreCall],
) -> Vec<ServiceResult<ScoreOutcome>> {
    let k = calls.first().map_or(1, |c| c.k);
    let obs = joined(calls.iter().map(|c| &c.obs[..]));
    let acts = joined(calls.iter().map(|c| &c.actions[..]));
    let all = match snap.score(&obs, &acts, k) {
        Ok(s) => s,
        Err(e) => return calls.iter().map(|_| Err(shared_failure(&e))).collect(),
    };
    if let [c] = calls {
        // A lone call owns every row: no slicing copy.
        return vec![Ok(verdicts(snap, all, c.rows))];
    }
    let mut first = 0;
    calls
        .iter()
        .map(|c| {
            let rows = first..first + c.rows;
            first += c.rows;
            let mine = all.iter().map(|s| s.slice(rows.clone())).collect();
            Ok(verdicts(snap, mine, c.rows))
        })
        .collect()
}

/// The filter for calls that all have the same options: one search over their rows, each
/// call's candidates from its own stream.
pub(super) fn filter_batch(
    run: &LiveRun,
    snap: &InferenceSnapshot,
    calls: &[&FilterCall],
) -> Vec<ServiceResult<FilterOutcome>> {
    let Some(opts) = calls.first().map(|c| &c.opts) else {
        return Vec::new();
    };
    let obs = joined(calls.iter().map(|c| &c.obs[..]));
    let props = joined(calls.iter().map(|c| &c.proposals[..]));
    let mut rngs: Vec<CoreRng> = (calls.iter())
        .map(|c| rng_for(run.plan.config.seed, c.stream))
        .collect();
    let mut shares: Vec<CallRows> = (rngs.iter_mut().zip(calls))
        .map(|(rng, c)| CallRows { rows: c.n, rng })
        .collect();
    let all = match shield::filter_calls(snap, &obs, &props, opts, &mut shares) {
        Ok(f) => f,
        Err(e) => return calls.iter().map(|_| Err(shared_failure(&e))).collect(),
    };
    if let [c] = calls {
        return vec![Ok(FilterOutcome::new(snap, all, c.n))];
    }
    let mut first = 0;
    calls
        .iter()
        .map(|c| {
            let mine = all.slice(first..first + c.n);
            first += c.n;
            Ok(FilterOutcome::new(snap, mine, c.n))
        })
        .collect()
}
