//! Applying a validated `TransitionBatch` to a run: store its training transitions and account
//! every transition to its episode in one critical section, or refuse it and change nothing.

use std::collections::HashMap;
use std::sync::Arc;

use prost::Message;
use uspc_core::replay::Transition;
use uspc_core::ProblemSpec;

use super::validate::validate;
use crate::proto::TransitionBatch;
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::run::{
    EpisodeKey, IngestState, LiveRun, OpenEpisode, ABANDONED_AFTER_EPISODES, MAX_OPEN_EPISODES,
};
use uspc_store::{NewEpisode, Shielding};

/// What applying a batch did.
#[derive(Debug, Default)]
pub struct Applied {
    /// Transitions applied.
    pub accepted: u64,
    /// Episodes the batch finished, for the store.
    pub finished: Vec<NewEpisode>,
    /// Training env steps after the batch.
    pub env_steps: u64,
    /// The batch had been applied before (same worker, `seq` not above its last).
    pub duplicate: bool,
    /// The log record its ack waits for, when acks wait for the disk: its own, or for a
    /// duplicate the newest (the original may still be on its way there).
    pub lsn: Option<u64>,
    /// Its finished episodes' entry in [`IngestState::recording`].
    pub ticket: Option<u64>,
}

/// A batch with its worker, read by index.
struct Rows<'a> {
    b: &'a TransitionBatch,
    worker: Arc<str>,
    spec: &'a ProblemSpec,
}

impl Rows<'_> {
    fn is_eval(&self, i: usize) -> bool {
        self.b.eval.get(i).copied().unwrap_or(false)
    }

    fn key(&self, i: usize) -> EpisodeKey {
        (self.worker.clone(), self.b.episode_id[i], self.is_eval(i))
    }

    /// Row `i`'s shield record: (shielded, modified, distance); empty columns mean none.
    fn shield(&self, i: usize) -> (bool, bool, f32) {
        let b = self.b;
        let get = |v: &[bool]| v.get(i).copied().unwrap_or(false);
        (
            get(&b.shielded),
            get(&b.shield_modified),
            b.shield_distance.get(i).copied().unwrap_or(0.0),
        )
    }

    fn costs(&self, i: usize) -> &[f32] {
        let nc = self.spec.num_costs;
        &self.b.costs[i * nc..(i + 1) * nc]
    }

    fn transition(&self, i: usize) -> Transition<'_> {
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim());
        let b = self.b;
        Transition {
            obs: &b.obs[i * od..(i + 1) * od],
            act: &b.action[i * ad..(i + 1) * ad],
            reward: b.reward[i],
            costs: self.costs(i),
            next_obs: &b.next_obs[i * od..(i + 1) * od],
            terminated: b.terminated[i],
            truncated: b.truncated[i],
        }
    }
}

/// Replay streams for the episodes this batch starts, not yet committed to the state.
struct NewStreams {
    streams: HashMap<EpisodeKey, u32>,
    next: u32,
}

impl NewStreams {
    fn assign(data: &IngestState, rows: &Rows, n: usize) -> Self {
        let mut s = NewStreams {
            streams: HashMap::new(),
            next: data.next_stream,
        };
        for i in 0..n {
            let key = rows.key(i);
            if !data.open.contains_key(&key) && !s.streams.contains_key(&key) {
                s.streams.insert(key, s.next);
                s.next = s.next.wrapping_add(1);
            }
        }
        s
    }

    fn stream_of(&self, data: &IngestState, key: &EpisodeKey) -> u32 {
        data.open
            .get(key)
            .map(|e| e.stream)
            .or_else(|| self.streams.get(key).copied())
            .unwrap_or(0)
    }
}

/// Refuses a batch that would leave more than [`MAX_OPEN_EPISODES`] episodes open, after
/// forgetting abandoned ones (their workers reconnected or quit mid-episode). A refused batch
/// forgets nothing: only applied batches change the state, so replaying the transition log
/// rebuilds it exactly.
fn make_room(data: &mut IngestState, starting: usize, episode_len: usize) -> ServiceResult<()> {
    if data.open.len() + starting <= MAX_OPEN_EPISODES {
        return Ok(());
    }
    let horizon = ABANDONED_AFTER_EPISODES.saturating_mul(episode_len as u64);
    let now = data.env_steps;
    let live = |e: &OpenEpisode| now.saturating_sub(e.touched) <= horizon;
    if data.open.values().filter(|e| live(e)).count() + starting > MAX_OPEN_EPISODES {
        return Err(ServiceError::ResourceExhausted(format!(
            "the run would have more than {MAX_OPEN_EPISODES} unfinished episodes; end episodes \
             with terminated or truncated"
        )));
    }
    data.open.retain(|_, e| live(e));
    Ok(())
}

/// Refuses a batch that skips seqs of its worker (unless it says the worker gave up on them):
/// the skipped batches were never applied, and once this one is, their resends would be
/// acknowledged as duplicates.
fn check_in_order(data: &IngestState, b: &TransitionBatch) -> ServiceResult<()> {
    match data.workers.get(b.worker_id.as_str()) {
        Some(&last) if b.seq > last.saturating_add(1) && !b.after_given_up => {
            Err(ServiceError::FailedPrecondition(format!(
                "worker {:?} sent seq {} after {last}: send batches {} to {} first, in order",
                b.worker_id,
                b.seq,
                last + 1,
                b.seq - 1
            )))
        }
        _ => Ok(()),
    }
}

/// Refuses training rows for an on-policy run that do not say which version acted them: the
/// epoch can only take what its own version chose.
fn check_version(data: &IngestState, rows: &Rows, n: usize) -> ServiceResult<()> {
    let trains = (0..n).any(|i| !rows.is_eval(i));
    if data.epoch.is_some() && trains && rows.b.model_version.is_none() {
        return Err(ServiceError::InvalidArgument(
            "an on-policy run learns only from transitions acted by its current policy: \
             training batches must carry model_version (the ActResponse's)"
                .into(),
        ));
    }
    Ok(())
}

/// An on-policy run's epoch takes the batch's training rows only if its current version acted
/// them and they fit its buffer; otherwise they are counted as stale. True when taken.
fn epoch_takes(data: &mut IngestState, rows: &Rows, count: usize) -> bool {
    let Some(epoch) = data.epoch.as_mut() else {
        return true;
    };
    let room = data.buffer.capacity() - data.buffer.len();
    if rows.b.model_version == Some(epoch.version) && count <= room {
        return true;
    }
    epoch.stale += count as u64;
    false
}

/// Pushes the batch's training transitions, each on its episode's stream: all or none.
fn store_training(
    data: &mut IngestState,
    rows: &Rows,
    n: usize,
    streams: &NewStreams,
) -> ServiceResult<()> {
    let items: Vec<(u32, Transition)> = (0..n)
        .filter(|&i| !rows.is_eval(i))
        .map(|i| (streams.stream_of(data, &rows.key(i)), rows.transition(i)))
        .collect();
    if items.is_empty() || !epoch_takes(data, rows, items.len()) {
        return Ok(());
    }
    data.buffer
        .push_many_stream(&items)
        .map_err(|e| ServiceError::InvalidArgument(format!("transitions refused: {e}")))
}

/// Adds row `i` to its episode's returns; the finished episode when the row ends it.
fn account_row(
    data: &mut IngestState,
    rows: &Rows,
    i: usize,
    streams: &NewStreams,
) -> Option<NewEpisode> {
    let (eval, key) = (rows.is_eval(i), rows.key(i));
    if !eval {
        data.env_steps += 1;
    }
    let stream = streams.stream_of(data, &key);
    let now = data.env_steps;
    let nc = rows.spec.num_costs;
    let ep = data.open.entry(key.clone()).or_insert_with(|| OpenEpisode {
        stream,
        reward: 0.0,
        costs: vec![0.0; nc],
        length: 0,
        touched: 0,
        shield: Shielding::default(),
    });
    ep.touched = now;
    ep.reward += f64::from(rows.b.reward[i]);
    for (c, x) in ep.costs.iter_mut().zip(rows.costs(i)) {
        *c += f64::from(*x);
    }
    ep.length += 1;
    let (shielded, modified, distance) = rows.shield(i);
    if shielded {
        ep.shield.steps += 1;
        ep.shield.modified += u64::from(modified);
        ep.shield.distance += f64::from(distance);
    }
    if !(rows.b.terminated[i] || rows.b.truncated[i]) {
        return None;
    }
    let ep = data.open.remove(&key)?;
    Some(finish_episode(data, rows, i, ep))
}

/// Counts a finished episode in the run's statistics and describes it for the store.
fn finish_episode(data: &mut IngestState, rows: &Rows, i: usize, ep: OpenEpisode) -> NewEpisode {
    let eval = rows.is_eval(i);
    let violated = ep
        .costs
        .iter()
        .zip(&rows.spec.cost_limits)
        .any(|(c, h)| c > h);
    let total: f64 = ep.costs.iter().sum();
    data.stats.record(eval, ep.reward, total, violated);
    if !eval {
        data.pending_costs.push(ep.costs.clone());
    }
    NewEpisode {
        worker_id: rows.b.worker_id.clone(),
        episode_id: rows.b.episode_id[i].to_string(),
        eval,
        reward: ep.reward,
        costs: ep.costs,
        length: ep.length,
        violated,
        env_step: data.env_steps,
        shield: ep.shield,
    }
}

/// Validates and applies `b` to `run`: training transitions go to the replay buffer, every
/// transition to its episode's returns; finished episodes are returned for the store. The
/// applied batch is appended to the run's transition log under the same lock, so the log's
/// order is the order of application. On any error nothing is changed. A batch whose `seq`
/// this worker has had applied already changes nothing and comes back as a duplicate.
pub fn apply(run: &LiveRun, b: &TransitionBatch) -> ServiceResult<Applied> {
    let spec = &run.plan.spec;
    let n = validate(b, spec)?;
    run.wal.healthy()?;
    let payload = run.durable_acks.then(|| b.encode_to_vec());
    let mut data = run.lock_ingest();
    let mut applied = apply_to(&mut data, spec, b, n)?;
    match &payload {
        Some(_) if applied.duplicate => {
            // Another stream applied it first; its record may not be on disk yet.
            applied.lsn = Some(run.wal.next_lsn().saturating_sub(1)).filter(|&l| l > 0);
        }
        Some(p) => match run.wal.append(p) {
            Ok(lsn) => applied.lsn = Some(lsn),
            Err(e) => {
                // The state has the batch; a log that cannot take it must stop the run, or a
                // resend would be acknowledged as a duplicate of data that is not on disk.
                drop(data);
                run.set_status(uspc_store::RunStatus::Failed, Some(e.to_string()));
                return Err(ServiceError::internal("appending to the transition log", e));
            }
        },
        None => {}
    }
    applied.ticket = data.begin_recording(&applied.finished);
    drop(data);
    run.data_cv.notify_all();
    Ok(applied)
}

/// Applies a validated batch of `n` transitions to `data` (also what replaying the log does).
pub fn apply_to(
    data: &mut IngestState,
    spec: &ProblemSpec,
    b: &TransitionBatch,
    n: usize,
) -> ServiceResult<Applied> {
    if data.applied_already(&b.worker_id, b.seq) {
        return Ok(Applied {
            duplicate: true,
            env_steps: data.env_steps,
            ..Applied::default()
        });
    }
    check_in_order(data, b)?;
    let worker: Arc<str> = Arc::from(b.worker_id.as_str());
    let rows = Rows { b, worker, spec };
    check_version(data, &rows, n)?;
    let streams = NewStreams::assign(data, &rows, n);
    make_room(data, streams.streams.len(), spec.episode_len)?;
    store_training(data, &rows, n, &streams)?;
    data.next_stream = streams.next;
    let finished = (0..n)
        .filter_map(|i| account_row(data, &rows, i, &streams))
        .collect();
    data.workers.insert(rows.worker.clone(), b.seq);
    data.batches += 1;
    Ok(Applied {
        accepted: n as u64,
        finished,
        env_steps: data.env_steps,
        duplicate: false,
        lsn: None,
        ticket: None,
    })
}
