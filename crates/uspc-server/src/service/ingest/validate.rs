//! Checking a `TransitionBatch` against a run's shapes and bounds, before anything is touched.

use uspc_core::ProblemSpec;

use crate::proto::TransitionBatch;
use crate::service::error::{ServiceError, ServiceResult};

/// Most transitions one batch may carry.
pub const MAX_BATCH_TRANSITIONS: usize = 1 << 20;
/// Longest worker id accepted.
pub const MAX_WORKER_CHARS: usize = 256;

fn invalid(msg: String) -> ServiceError {
    ServiceError::InvalidArgument(msg)
}

fn check_len(what: &str, got: usize, want: usize) -> ServiceResult<()> {
    if got == want {
        Ok(())
    } else {
        Err(invalid(format!("{what} has {got} values, expected {want}")))
    }
}

fn check_finite(what: &str, xs: &[f32]) -> ServiceResult<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(format!("{what}[{i}] is not finite ({})", xs[i]))),
    }
}

/// The batch's transition count, if it has 1 to [`MAX_BATCH_TRANSITIONS`] and a usable
/// worker id.
fn check_size(b: &TransitionBatch) -> ServiceResult<usize> {
    let n = b.episode_id.len();
    if n == 0 {
        return Err(invalid(
            "batch has no transitions (episode_id is empty)".into(),
        ));
    }
    if n > MAX_BATCH_TRANSITIONS {
        return Err(ServiceError::ResourceExhausted(format!(
            "batch has {n} transitions, at most {MAX_BATCH_TRANSITIONS} are accepted"
        )));
    }
    let w = b.worker_id.chars().count();
    if w == 0 || w > MAX_WORKER_CHARS {
        return Err(invalid(format!(
            "worker_id must be 1 to {MAX_WORKER_CHARS} characters"
        )));
    }
    if b.seq == 0 {
        return Err(invalid(
            "seq is 0: number each worker's batches 1, 2, 3, ... (a resend keeps its seq)".into(),
        ));
    }
    Ok(n)
}

fn check_lengths(b: &TransitionBatch, spec: &ProblemSpec, n: usize) -> ServiceResult<()> {
    let (od, ad, nc) = (spec.obs_dim, spec.act_dim(), spec.num_costs);
    check_len("obs", b.obs.len(), n * od)?;
    check_len("next_obs", b.next_obs.len(), n * od)?;
    check_len("action", b.action.len(), n * ad)?;
    check_len("reward", b.reward.len(), n)?;
    check_len("costs", b.costs.len(), n * nc)?;
    check_len("terminated", b.terminated.len(), n)?;
    check_len("truncated", b.truncated.len(), n)?;
    for (what, len) in [
        ("eval", b.eval.len()),
        ("shielded", b.shielded.len()),
        ("shield_modified", b.shield_modified.len()),
        ("shield_distance", b.shield_distance.len()),
    ] {
        if len != 0 {
            check_len(what, len, n)?;
        }
    }
    Ok(())
}

fn check_values(b: &TransitionBatch, spec: &ProblemSpec) -> ServiceResult<()> {
    check_finite("obs", &b.obs)?;
    check_finite("next_obs", &b.next_obs)?;
    check_finite("action", &b.action)?;
    check_finite("reward", &b.reward)?;
    check_finite("costs", &b.costs)?;
    check_shield(b)?;
    let ad = spec.act_dim();
    for (i, a) in b.action.iter().enumerate() {
        let j = i % ad;
        let (l, h) = (spec.act_low[j], spec.act_high[j]);
        if *a < l || *a > h {
            return Err(invalid(format!(
                "action[{i}] = {a} is outside the action box [{l}, {h}] of dimension {j}"
            )));
        }
    }
    Ok(())
}

/// Shield distances are finite and >= 0, and only shielded rows were modified.
fn check_shield(b: &TransitionBatch) -> ServiceResult<()> {
    check_finite("shield_distance", &b.shield_distance)?;
    if let Some(i) = b.shield_distance.iter().position(|d| *d < 0.0) {
        return Err(invalid(format!("shield_distance[{i}] is negative")));
    }
    let shielded = |i: usize| b.shielded.get(i).copied().unwrap_or(false);
    let moved = |i: usize| {
        b.shield_modified.get(i).copied().unwrap_or(false)
            || b.shield_distance.get(i).is_some_and(|d| *d > 0.0)
    };
    match (0..b.episode_id.len()).find(|&i| moved(i) && !shielded(i)) {
        Some(i) => Err(invalid(format!(
            "row {i} has a shield intervention but shielded is false"
        ))),
        None => Ok(()),
    }
}

/// No row continues an episode an earlier row of the batch ended: the store keeps one row per
/// episode id, so a second end would be counted but not recorded.
fn check_episode_ends(b: &TransitionBatch) -> ServiceResult<()> {
    let mut ended = std::collections::HashMap::new();
    for i in 0..b.episode_id.len() {
        let key = (b.episode_id[i], b.eval.get(i).copied().unwrap_or(false));
        if let Some(end) = ended.get(&key) {
            return Err(invalid(format!(
                "row {i} continues episode {} after row {end} ended it: a new episode needs a \
                 new episode_id",
                key.0
            )));
        }
        if b.terminated[i] || b.truncated[i] {
            ended.insert(key, i);
        }
    }
    Ok(())
}

/// Checks a batch against the run's shapes and bounds without touching anything; returns its
/// transition count.
pub fn validate(b: &TransitionBatch, spec: &ProblemSpec) -> ServiceResult<usize> {
    let n = check_size(b)?;
    check_lengths(b, spec, n)?;
    check_values(b, spec)?;
    check_episode_ends(b)?;
    Ok(n)
}
