//! Applying a `TransitionBatch`: validate the whole batch, then store it and account its
//! episodes in one critical section, or refuse it and change nothing.

use std::collections::HashMap;
use std::sync::Arc;

use tonic::Status;
use uspc_core::replay::Transition;
use uspc_core::ProblemSpec;

use super::run::{EpisodeKey, OpenEpisode, RunShared, ABANDONED_AFTER_EPISODES, MAX_OPEN_EPISODES};
use crate::proto::TransitionBatch;
use crate::store::NewEpisode;

/// Most transitions one batch may carry.
pub const MAX_BATCH_TRANSITIONS: usize = 1 << 20;
/// Longest worker id accepted.
const MAX_WORKER_CHARS: usize = 256;

/// What applying a batch did.
#[derive(Debug, Default)]
pub struct Applied {
    /// Transitions applied.
    pub accepted: u64,
    /// Episodes the batch finished, for the store.
    pub finished: Vec<NewEpisode>,
    /// Training env steps after the batch.
    pub env_steps: u64,
}

fn invalid(msg: String) -> Status {
    Status::invalid_argument(msg)
}

fn check_len(what: &str, got: usize, want: usize) -> Result<(), Status> {
    if got == want {
        Ok(())
    } else {
        Err(invalid(format!("{what} has {got} values, expected {want}")))
    }
}

fn check_finite(what: &str, xs: &[f32]) -> Result<(), Status> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(format!("{what}[{i}] is not finite ({})", xs[i]))),
    }
}

/// Checks a batch against the run's shapes and bounds without touching anything.
pub fn validate(b: &TransitionBatch, spec: &ProblemSpec) -> Result<usize, Status> {
    let n = b.episode_id.len();
    if n == 0 {
        return Err(invalid(
            "batch has no transitions (episode_id is empty)".into(),
        ));
    }
    if n > MAX_BATCH_TRANSITIONS {
        return Err(Status::resource_exhausted(format!(
            "batch has {n} transitions, at most {MAX_BATCH_TRANSITIONS} are accepted"
        )));
    }
    let w = b.worker_id.chars().count();
    if w == 0 || w > MAX_WORKER_CHARS {
        return Err(invalid(format!(
            "worker_id must be 1 to {MAX_WORKER_CHARS} characters"
        )));
    }
    let (od, ad, nc) = (spec.obs_dim, spec.act_dim(), spec.num_costs);
    check_len("obs", b.obs.len(), n * od)?;
    check_len("next_obs", b.next_obs.len(), n * od)?;
    check_len("action", b.action.len(), n * ad)?;
    check_len("reward", b.reward.len(), n)?;
    check_len("costs", b.costs.len(), n * nc)?;
    check_len("terminated", b.terminated.len(), n)?;
    check_len("truncated", b.truncated.len(), n)?;
    if !b.eval.is_empty() {
        check_len("eval", b.eval.len(), n)?;
    }
    check_finite("obs", &b.obs)?;
    check_finite("next_obs", &b.next_obs)?;
    check_finite("action", &b.action)?;
    check_finite("reward", &b.reward)?;
    check_finite("costs", &b.costs)?;
    for (i, a) in b.action.iter().enumerate() {
        let j = i % ad;
        let (l, h) = (spec.act_low[j], spec.act_high[j]);
        if *a < l || *a > h {
            return Err(invalid(format!(
                "action[{i}] = {a} is outside the action box [{l}, {h}] of dimension {j}"
            )));
        }
    }
    Ok(n)
}

/// Validates and applies `b` to `run`: training transitions go to the replay buffer, every
/// transition to its episode's returns; finished episodes are returned for the store. On any
/// error nothing is changed.
pub fn apply(run: &RunShared, b: &TransitionBatch) -> Result<Applied, Status> {
    let spec = &run.plan.spec;
    let n = validate(b, spec)?;
    let (od, ad, nc) = (spec.obs_dim, spec.act_dim(), spec.num_costs);
    let is_eval = |i: usize| b.eval.get(i).copied().unwrap_or(false);
    let worker: Arc<str> = Arc::from(b.worker_id.as_str());
    let limits = &spec.cost_limits;

    let mut data = run.data();
    // Streams for episodes this batch starts; committed to the map only after the buffer
    // accepted the batch.
    let mut new_streams: HashMap<EpisodeKey, u32> = HashMap::new();
    let mut next_stream = data.next_stream;
    for i in 0..n {
        let key = (worker.clone(), b.episode_id[i], is_eval(i));
        if !data.open.contains_key(&key) && !new_streams.contains_key(&key) {
            new_streams.insert(key, next_stream);
            next_stream = next_stream.wrapping_add(1);
        }
    }
    if data.open.len() + new_streams.len() > MAX_OPEN_EPISODES {
        // Make room by forgetting abandoned episodes (their workers reconnected or quit
        // mid-episode); only when that is not enough is the batch refused.
        let horizon = ABANDONED_AFTER_EPISODES.saturating_mul(spec.episode_len as u64);
        let now = data.env_steps;
        data.open
            .retain(|_, e| now.saturating_sub(e.touched) <= horizon);
    }
    if data.open.len() + new_streams.len() > MAX_OPEN_EPISODES {
        return Err(Status::resource_exhausted(format!(
            "the run would have more than {MAX_OPEN_EPISODES} unfinished episodes; end episodes \
             with terminated or truncated"
        )));
    }
    let stream_of = |key: &EpisodeKey, data: &super::run::RunData| -> u32 {
        data.open
            .get(key)
            .map(|e| e.stream)
            .or_else(|| new_streams.get(key).copied())
            .unwrap_or(0)
    };
    let items: Vec<(u32, Transition)> = (0..n)
        .filter(|&i| !is_eval(i))
        .map(|i| {
            let key = (worker.clone(), b.episode_id[i], false);
            (
                stream_of(&key, &data),
                Transition {
                    obs: &b.obs[i * od..(i + 1) * od],
                    act: &b.action[i * ad..(i + 1) * ad],
                    reward: b.reward[i],
                    costs: &b.costs[i * nc..(i + 1) * nc],
                    next_obs: &b.next_obs[i * od..(i + 1) * od],
                    terminated: b.terminated[i],
                    truncated: b.truncated[i],
                },
            )
        })
        .collect();
    if !items.is_empty() {
        data.buffer
            .push_many_stream(&items)
            .map_err(|e| invalid(format!("transitions refused: {e}")))?;
    }
    drop(items);
    data.next_stream = next_stream;

    let mut finished = Vec::new();
    for i in 0..n {
        let eval = is_eval(i);
        let key = (worker.clone(), b.episode_id[i], eval);
        if !eval {
            data.env_steps += 1;
        }
        let stream = stream_of(&key, &data);
        let data_steps = data.env_steps;
        let ep = data.open.entry(key.clone()).or_insert_with(|| OpenEpisode {
            stream,
            reward: 0.0,
            costs: vec![0.0; nc],
            length: 0,
            touched: 0,
        });
        ep.touched = data_steps;
        ep.reward += f64::from(b.reward[i]);
        for (c, x) in ep.costs.iter_mut().zip(&b.costs[i * nc..(i + 1) * nc]) {
            *c += f64::from(*x);
        }
        ep.length += 1;
        if b.terminated[i] || b.truncated[i] {
            if let Some(ep) = data.open.remove(&key) {
                let violated = ep.costs.iter().zip(limits).any(|(c, h)| c > h);
                let total: f64 = ep.costs.iter().sum();
                data.stats.record(eval, ep.reward, total, violated);
                if !eval {
                    data.pending_costs.push(ep.costs.clone());
                }
                finished.push(NewEpisode {
                    worker_id: b.worker_id.clone(),
                    episode_id: b.episode_id[i].to_string(),
                    eval,
                    reward: ep.reward,
                    costs: ep.costs,
                    length: ep.length,
                    violated,
                    env_step: data.env_steps,
                });
            }
        }
    }
    let env_steps = data.env_steps;
    drop(data);
    run.data_cv.notify_all();
    Ok(Applied {
        accepted: n as u64,
        finished,
        env_steps,
    })
}
