//! Inference queries on a run's published snapshot: `Act` (warm-up, exploration or the
//! deterministic policy) and `ScoreAction` (every constraint's surrogate against its
//! threshold). Requests are checked here, on the caller's thread; the network passes run on
//! the run's gathering thread ([`super::batching`]) or the blocking pool, and never wait for a
//! training step.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use uspc_core::config::SurrogateKind;
use uspc_core::{InferenceSnapshot, ProblemSpec, Scores};

use super::batching::{self, ActCall, ScoreCall};
use super::error::{ServiceError, ServiceResult};
use super::run::LiveRun;
use uspc_store::RunStatus;

/// Most observations one `Act` call may carry.
pub const MAX_ACT_ROWS: usize = 1 << 16;
/// Most scored actions one `ScoreAction` call may carry.
pub const MAX_SCORE_ROWS: usize = 1 << 20;
/// Exploration streams of `Act` start here, clear of the learner's own streams.
const ACT_STREAM_BASE: u64 = 1 << 32;
/// `FilterAction`'s candidate streams start here, clear of `Act`'s.
pub(super) const FILTER_STREAM_BASE: u64 = 1 << 48;

/// How `Act` chooses its actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActMode {
    /// Uniform in the action box: exploration before `train.start_steps`.
    Warmup,
    /// The policy with its exploration noise.
    Explore,
    /// The policy's mean (evaluation).
    Deterministic,
}

impl ActMode {
    /// Warm-up while the run has fewer than `start_steps` training steps, then the policy.
    pub fn choose(explore: bool, env_steps: u64, start_steps: u64) -> Self {
        match (explore, env_steps < start_steps) {
            (false, _) => ActMode::Deterministic,
            (true, true) => ActMode::Warmup,
            (true, false) => ActMode::Explore,
        }
    }
}

/// Actions for a batch of observations.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    /// `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Updates of the model that chose them.
    pub model_version: u64,
}

/// One constraint's answer to a safety query.
#[derive(Debug, Clone, PartialEq)]
pub struct ConstraintVerdict {
    /// The surrogate that decides safety.
    pub kind: SurrogateKind,
    /// Whether the surrogate is a single critic (no ensemble spread).
    pub single_critic: bool,
    /// Its values at every row.
    pub scores: Scores,
    /// Per row: surrogate <= threshold.
    pub safe: Vec<bool>,
}

/// The answer to a safety query.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreOutcome {
    /// Per constraint.
    pub constraints: Vec<ConstraintVerdict>,
    /// Per row: safe under every constraint.
    pub safe: Vec<bool>,
    /// Updates of the model that answered.
    pub model_version: u64,
}

/// Checks `[N, od]` finite observations with `1 <= N <= max_rows`; returns N.
pub fn check_obs(obs: &[f32], od: usize, max_rows: usize) -> ServiceResult<usize> {
    if obs.is_empty() || obs.len() % od != 0 {
        return Err(ServiceError::InvalidArgument(format!(
            "obs has {} values, expected a non-zero multiple of obs_dim {od}",
            obs.len()
        )));
    }
    let n = obs.len() / od;
    if n > max_rows {
        return Err(ServiceError::ResourceExhausted(format!(
            "{n} observations in one call, at most {max_rows}"
        )));
    }
    if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
        return Err(ServiceError::InvalidArgument(format!(
            "obs[{i}] is not finite ({})",
            obs[i]
        )));
    }
    Ok(n)
}

/// Checks `k` finite in-box actions per observation for `n` observations.
pub fn check_actions(spec: &ProblemSpec, n: usize, k: usize, actions: &[f32]) -> ServiceResult<()> {
    let ad = spec.act_dim();
    if n.saturating_mul(k) > MAX_SCORE_ROWS {
        return Err(ServiceError::ResourceExhausted(format!(
            "{} actions in one call, at most {MAX_SCORE_ROWS}",
            n.saturating_mul(k)
        )));
    }
    if actions.len() != n * k * ad {
        return Err(ServiceError::InvalidArgument(format!(
            "actions has {} values, expected {n} observations x {k} actions x act_dim {ad}",
            actions.len()
        )));
    }
    for (i, a) in actions.iter().enumerate() {
        let (l, h) = (spec.act_low[i % ad], spec.act_high[i % ad]);
        if !a.is_finite() || *a < l || *a > h {
            return Err(ServiceError::InvalidArgument(format!(
                "actions[{i}] = {a} is not a finite value inside [{l}, {h}]"
            )));
        }
    }
    Ok(())
}

/// Refuses safety queries on an on-policy run: its cost critic is the state value `V_c(s)`,
/// which scores no action, and answering with it would mean something else.
pub fn check_scores_actions(run: &LiveRun) -> ServiceResult<()> {
    let algo = run.plan.algorithm;
    if algo.is_on_policy() {
        return Err(ServiceError::FailedPrecondition(format!(
            "run {:?} trains {}, an on-policy algorithm whose cost critic is a state value \
             V_c(s): it scores no action; ScoreAction and FilterAction need an off-policy run \
             (td3lag, cvpo and their ucb- and uspc- variants)",
            run.plan.name,
            algo.name()
        )));
    }
    Ok(())
}

/// The checks every safety query (`ScoreAction`, `FilterAction`) makes, in this order: an
/// off-policy run, `[N, obs_dim]` observations with `N <= max_rows`, and `k` in-box actions per
/// observation; returns N.
pub(super) fn check_safety_query(
    run: &LiveRun,
    obs: &[f32],
    max_rows: usize,
    k: usize,
    actions: &[f32],
) -> ServiceResult<usize> {
    check_scores_actions(run)?;
    let spec = &run.plan.spec;
    let n = check_obs(obs, spec.obs_dim, max_rows)?;
    check_actions(spec, n, k, actions)?;
    Ok(n)
}

/// The random stream of a run's next `Act` or `FilterAction` call: one counter for both, so no
/// two calls share noise, offset by `base` so the two kinds never meet.
pub(super) fn next_stream(run: &LiveRun, base: u64) -> u64 {
    base + run.act_requests.fetch_add(1, Ordering::Relaxed)
}

/// Waits while an on-policy run's epoch is complete and its update runs, so an exploring
/// action comes from the version whose epoch will take it (tonic ends the wait at the call's
/// deadline); a run that is not running does not wait.
async fn wait_for_open_epoch(run: &LiveRun) {
    run.wait_while(|r| r.status() == RunStatus::Running && r.lock_ingest().epoch_full())
        .await;
}

/// `Act`: actions for `obs` from the published policy (gathered with other callers' by
/// [`super::batching`]). An on-policy run has no uniform warm-up: every exploring action is
/// its policy's.
pub async fn act(run: Arc<LiveRun>, obs: Vec<f32>, explore: bool) -> ServiceResult<Actions> {
    let spec = &run.plan.spec;
    let rows = check_obs(&obs, spec.obs_dim, MAX_ACT_ROWS)?;
    let on_policy = run.plan.algorithm.is_on_policy();
    if explore && on_policy {
        wait_for_open_epoch(&run).await;
    }
    let env_steps = run.lock_ingest().env_steps;
    let start_steps = if on_policy {
        0
    } else {
        run.plan.config.train.start_steps
    };
    let mode = ActMode::choose(explore, env_steps, start_steps);
    let call = ActCall {
        obs,
        rows,
        mode,
        stream: next_stream(&run, ACT_STREAM_BASE),
    };
    batching::act(run, call).await
}

/// `ScoreAction`: every constraint's surrogate at `k` actions per observation.
pub async fn score(
    run: Arc<LiveRun>,
    obs: Vec<f32>,
    actions: Vec<f32>,
    actions_per_obs: u32,
) -> ServiceResult<ScoreOutcome> {
    let k = actions_per_obs.max(1) as usize;
    let n = check_safety_query(&run, &obs, MAX_SCORE_ROWS, k, &actions)?;
    let call = ScoreCall {
        obs,
        actions,
        k,
        rows: n * k,
    };
    batching::score(run, call).await
}

/// Each constraint's safe flags (surrogate <= threshold) from its scores at `rows` rows.
pub(super) fn verdicts(snap: &InferenceSnapshot, scores: Vec<Scores>, rows: usize) -> ScoreOutcome {
    let mut all_safe = vec![true; rows];
    let constraints = snap
        .heads
        .iter()
        .zip(scores)
        .map(|(h, s)| {
            let safe: Vec<bool> = (0..rows)
                .map(|r| h.surrogate_value(&s, r) <= h.threshold_q)
                .collect();
            for (a, b) in all_safe.iter_mut().zip(&safe) {
                *a &= *b;
            }
            ConstraintVerdict {
                kind: h.kind,
                single_critic: h.members.len() == 1,
                scores: s,
                safe,
            }
        })
        .collect();
    ScoreOutcome {
        constraints,
        safe: all_safe,
        model_version: snap.version,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ProblemSpec {
        ProblemSpec {
            obs_dim: 2,
            act_low: vec![-1.0],
            act_high: vec![1.0],
            num_costs: 1,
            episode_len: 10,
            cost_limits: vec![1.0],
        }
    }

    #[test]
    fn act_mode_follows_explore_and_warmup() {
        let cases = [
            (
                "eval before warm-up ends",
                false,
                0,
                10,
                ActMode::Deterministic,
            ),
            ("eval after", false, 20, 10, ActMode::Deterministic),
            ("explore in warm-up", true, 9, 10, ActMode::Warmup),
            ("explore at the boundary", true, 10, 10, ActMode::Explore),
            ("explore without warm-up", true, 0, 0, ActMode::Explore),
        ];
        for (name, explore, steps, start, want) in cases {
            assert_eq!(ActMode::choose(explore, steps, start), want, "case {name}");
        }
    }

    #[test]
    fn bad_observations_are_refused_by_name() {
        let cases: [(&str, Vec<f32>, usize, &str); 4] = [
            ("empty", vec![], 4, "non-zero multiple"),
            ("ragged", vec![0.0; 3], 4, "non-zero multiple"),
            ("too many rows", vec![0.0; 10], 4, "at most 4"),
            ("nan", vec![0.0, f32::NAN], 4, "obs[1]"),
        ];
        for (name, obs, max, needle) in cases {
            let e = check_obs(&obs, 2, max).unwrap_err().to_string();
            assert!(e.contains(needle), "case {name}: {e}");
        }
        assert_eq!(check_obs(&[0.0; 4], 2, 4).unwrap(), 2);
    }

    #[test]
    fn bad_actions_are_refused_by_name() {
        let cases: [(&str, Vec<f32>, usize, &str); 3] = [
            (
                "wrong count",
                vec![0.0; 3],
                2,
                "expected 1 observations x 2 actions",
            ),
            ("outside the box", vec![0.0, 1.5], 2, "actions[1] = 1.5"),
            ("nan", vec![f32::NAN, 0.0], 2, "actions[0]"),
        ];
        for (name, actions, k, needle) in cases {
            let e = check_actions(&spec(), 1, k, &actions)
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "case {name}: {e}");
        }
        assert!(check_actions(&spec(), 1, 2, &[-1.0, 1.0]).is_ok());
    }
}
