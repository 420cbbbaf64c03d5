//! One live run: the state shared between its learner thread and the request handlers.
//!
//! - The replay buffer, step counter and episode accounting sit behind one `std` mutex held
//!   only for memcpy-sized work (applying a batch, drawing a minibatch, serialising).
//! - The published [`InferenceSnapshot`] is an `ArcSwap`: `Act` and `ScoreAction` load it
//!   without locking and never wait for a training step.
//! - The learner is woken by `data_cv` when transitions arrive; blocked inserters are woken by
//!   `progress` when the learner makes progress or the status changes.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use arc_swap::ArcSwap;
use tokio::sync::Notify;
use uspc_core::ratelimit::RateLimiter;
use uspc_core::replay::ReplayBuffer;
use uspc_core::snapshot::InferenceSnapshot;
use uspc_core::UpdateStats;

use super::batching::{Batching, Gatherer};
use super::plan::RunPlan;
use uspc_store::{NewEpisode, RunStatus, Shielding};
use uspc_wal::Wal;

/// Episodes of one run that may be open (started, not finished) at once; beyond it a batch is
/// refused, so a worker that never ends its episodes cannot grow memory without bound.
pub const MAX_OPEN_EPISODES: usize = 100_000;

/// An open episode untouched for this many episode lengths of training steps is taken to be
/// abandoned (its worker reconnected or quit mid-episode) and may be dropped to make room.
pub const ABANDONED_AFTER_EPISODES: u64 = 4;

/// (worker, episode id, eval): the key episode accounting is kept under.
pub type EpisodeKey = (Arc<str>, u64, bool);

/// An episode that has started but not finished.
#[derive(Debug, Clone)]
pub struct OpenEpisode {
    /// Replay stream its transitions are linked in (n-step returns never cross episodes).
    pub stream: u32,
    /// Reward return so far.
    pub reward: f64,
    /// Cost returns so far.
    pub costs: Vec<f64>,
    /// Steps so far.
    pub length: u64,
    /// The run's training step count at its latest transition (for expiring abandoned ones).
    pub touched: u64,
    /// The shield's interventions so far.
    pub shield: Shielding,
}

/// Finished-episode statistics the progress messages report.
#[derive(Debug, Clone, Default)]
pub struct EpisodeStats {
    /// Finished training episodes.
    pub train: u64,
    /// Of which violated a limit.
    pub train_violated: u64,
    /// Finished evaluation episodes.
    pub eval: u64,
    /// Of which violated a limit.
    pub eval_violated: u64,
    /// (reward, total cost) of the last 10 training episodes.
    pub recent_train: VecDeque<(f64, f64)>,
    /// (reward, total cost) of the last evaluation round's worth of episodes.
    pub recent_eval: VecDeque<(f64, f64)>,
    /// How many evaluation episodes `recent_eval` keeps.
    pub eval_window: usize,
}

impl EpisodeStats {
    /// Counts one finished episode.
    pub fn record(&mut self, eval: bool, reward: f64, cost_total: f64, violated: bool) {
        let (n, v, recent, cap) = if eval {
            (
                &mut self.eval,
                &mut self.eval_violated,
                &mut self.recent_eval,
                self.eval_window.max(1),
            )
        } else {
            (
                &mut self.train,
                &mut self.train_violated,
                &mut self.recent_train,
                10,
            )
        };
        *n += 1;
        *v += violated as u64;
        recent.push_back((reward, cost_total));
        while recent.len() > cap {
            recent.pop_front();
        }
    }

    /// Share of finished training (or evaluation) episodes that violated.
    pub fn violation_rate(&self, eval: bool) -> f64 {
        let (n, v) = if eval {
            (self.eval, self.eval_violated)
        } else {
            (self.train, self.train_violated)
        };
        if n == 0 {
            0.0
        } else {
            v as f64 / n as f64
        }
    }

    /// Mean reward and mean total cost of the recent window, if any.
    pub fn recent_means(&self, eval: bool) -> Option<(f64, f64)> {
        let r = if eval {
            &self.recent_eval
        } else {
            &self.recent_train
        };
        if r.is_empty() {
            return None;
        }
        let n = r.len() as f64;
        Some((
            r.iter().map(|x| x.0).sum::<f64>() / n,
            r.iter().map(|x| x.1).sum::<f64>() / n,
        ))
    }
}

/// What the mutex guards.
#[derive(Debug)]
pub struct IngestState {
    /// The replay buffer.
    pub buffer: ReplayBuffer,
    /// Training transitions received over the run's life (evaluation steps excluded).
    pub env_steps: u64,
    /// Episodes started and not finished.
    pub open: HashMap<EpisodeKey, OpenEpisode>,
    /// Next replay stream id.
    pub next_stream: u32,
    /// Cost returns of finished training episodes the learner has not yet seen (its
    /// Lagrange multipliers use them).
    pub pending_costs: Vec<Vec<f64>>,
    /// Finished-episode statistics.
    pub stats: EpisodeStats,
    /// Each worker's last applied batch `seq`: a batch at or below it is a resend.
    pub workers: HashMap<Arc<str>, u64>,
    /// Batches applied since the server loaded the run (to tell whether anything changed).
    pub batches: u64,
    /// Finished episodes the store failed to take; the next checkpoint records them first,
    /// so dropping the log records they came from never loses them.
    pub unrecorded: Vec<NewEpisode>,
    /// Finished episodes whose store write is under way, by ticket. A checkpoint taken before
    /// that write commits cuts the log records they came from, so it records them as well
    /// (recording is idempotent by episode key).
    pub recording: BTreeMap<u64, Vec<NewEpisode>>,
    /// The next [`IngestState::recording`] ticket.
    pub next_ticket: u64,
    /// An on-policy run's epoch (its transitions are the buffer's); `None` for replay learners.
    pub epoch: Option<EpochState>,
}

/// Where an on-policy run's epoch stands. Its transitions sit in the replay buffer (one
/// stream per episode), so a checkpoint's replay file keeps them bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpochState {
    /// The policy version whose actions the epoch collects: only batches acted by it
    /// (`TransitionBatch.model_version`) are learned from.
    pub version: u64,
    /// Training transitions acted by another version (or past the epoch's room): counted,
    /// never learned from.
    pub stale: u64,
    /// Transitions that complete an epoch (`onpolicy.steps_per_epoch`).
    pub steps: u64,
}

impl IngestState {
    /// Whether an on-policy run's epoch is complete and waits for its update: until the next
    /// version is published, its streams are held and its exploring `Act` calls wait.
    pub fn epoch_full(&self) -> bool {
        self.epoch
            .is_some_and(|e| self.buffer.len() as u64 >= e.steps)
    }

    /// Notes that `episodes` are on their way to the store; the ticket to end it with.
    pub fn begin_recording(&mut self, episodes: &[NewEpisode]) -> Option<u64> {
        if episodes.is_empty() {
            return None;
        }
        let ticket = self.next_ticket;
        self.next_ticket += 1;
        self.recording.insert(ticket, episodes.to_vec());
        Some(ticket)
    }

    /// Ends a store write begun with [`IngestState::begin_recording`]; a failed one leaves its
    /// episodes for the next checkpoint.
    pub fn end_recording(&mut self, ticket: Option<u64>, stored: bool) {
        let Some(episodes) = ticket.and_then(|t| self.recording.remove(&t)) else {
            return;
        };
        if !stored {
            self.unrecorded.extend(episodes);
        }
    }

    /// What a checkpoint must record before it cuts the log: the episodes the store failed to
    /// take (taken out: the caller puts them back if it fails too) and copies of those still
    /// being written.
    pub fn take_for_checkpoint(&mut self) -> (Vec<NewEpisode>, Vec<NewEpisode>) {
        let writing = self.recording.values().flatten().cloned().collect();
        (std::mem::take(&mut self.unrecorded), writing)
    }

    /// Whether `worker`'s batch `seq` was applied already (a resend).
    pub fn applied_already(&self, worker: &str, seq: u64) -> bool {
        self.workers.get(worker).is_some_and(|&last| seq <= last)
    }
}

/// The learner's latest numbers, for progress messages.
#[derive(Debug, Clone, Default)]
pub struct LiveStats {
    /// Multipliers.
    pub lambdas: Vec<f64>,
    /// The last update's losses.
    pub last: Option<UpdateStats>,
    /// Training env steps per second over the last metrics window.
    pub env_steps_per_sec: f64,
    /// Updates per second over the last metrics window.
    pub updates_per_sec: f64,
    /// Time of the last checkpoint, unix ms.
    pub last_checkpoint_ms: Option<i64>,
    /// Policy lags of the batches that arrived in the current metrics window.
    pub lag_window: PolicyLag,
    /// Policy lag over the last finished metrics window.
    pub lag: PolicyLag,
}

/// Policy lag of arriving batches: how many updates the learner had done since the model that
/// chose their training actions.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PolicyLag {
    /// Batches counted.
    pub batches: u64,
    /// Sum of their lags.
    pub sum: u64,
    /// The largest.
    pub max: u64,
}

impl PolicyLag {
    /// Counts one batch.
    pub fn record(&mut self, lag: u64) {
        self.batches += 1;
        self.sum = self.sum.saturating_add(lag);
        self.max = self.max.max(lag);
    }

    /// Mean lag, if any batch was counted.
    pub fn mean(&self) -> Option<f64> {
        (self.batches > 0).then(|| self.sum as f64 / self.batches as f64)
    }
}

/// A run as held by the server.
pub struct LiveRun {
    /// Store id.
    pub id: i64,
    /// What it was created with.
    pub plan: RunPlan,
    /// Insert/update pacing.
    pub limiter: RateLimiter,
    /// The published models.
    pub snapshot: ArcSwap<InferenceSnapshot>,
    data: Mutex<IngestState>,
    /// Wakes the learner when data or a command arrives.
    pub data_cv: Condvar,
    /// Wakes inserters blocked by the rate limiter or waiting on a status change.
    pub progress: Notify,
    /// Learner updates done (mirrors the learner, for pacing without its lock), counting
    /// those a crash lost since the last checkpoint, which are not redone.
    pub updates: AtomicU64,
    /// The update count last stored in SQLite: what clients are shown, so a count they saw
    /// is never taken back by a crash.
    pub updates_recorded: AtomicU64,
    /// The run's transition log (see `uspc_wal`).
    pub wal: Wal,
    /// Whether an ack waits for the log to reach the disk (`--durability ack`).
    pub durable_acks: bool,
    /// Seeds each exploration request's noise stream.
    pub act_requests: AtomicU64,
    /// Gathers concurrent inference calls into shared passes.
    pub gather: Gatherer,
    live: Mutex<LiveStats>,
    status: Mutex<(RunStatus, Option<String>)>,
}

impl std::fmt::Debug for LiveRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveRun")
            .field("id", &self.id)
            .field("name", &self.plan.name)
            .finish_non_exhaustive()
    }
}

/// Recovers the data from a poisoned mutex: the guarded values are plain counters and buffers
/// whose every write completes before the guard drops, so a panic elsewhere cannot leave them
/// half-written.
fn relock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl LiveRun {
    /// A run around its buffer and first snapshot.
    pub fn new(
        id: i64,
        plan: RunPlan,
        data: IngestState,
        snapshot: InferenceSnapshot,
        status: RunStatus,
        updates: u64,
        log: (Wal, bool),
    ) -> Self {
        Self {
            id,
            limiter: RateLimiter::new(&plan.config.train),
            plan,
            snapshot: ArcSwap::from_pointee(snapshot),
            data: Mutex::new(data),
            data_cv: Condvar::new(),
            progress: Notify::new(),
            updates: AtomicU64::new(updates),
            updates_recorded: AtomicU64::new(updates),
            wal: log.0,
            durable_acks: log.1,
            act_requests: AtomicU64::new(0),
            gather: Gatherer::new(Batching::default()),
            live: Mutex::new(LiveStats::default()),
            status: Mutex::new((status, None)),
        }
    }

    /// The same run with inference gathered per `b` (before its first call).
    pub fn with_batching(mut self, b: Batching) -> Self {
        self.gather = Gatherer::new(b);
        self
    }

    /// Locks the buffer and accounting.
    pub fn lock_ingest(&self) -> MutexGuard<'_, IngestState> {
        relock(&self.data)
    }

    /// The learner's latest numbers.
    pub fn live(&self) -> MutexGuard<'_, LiveStats> {
        relock(&self.live)
    }

    /// Current status.
    pub fn status(&self) -> RunStatus {
        relock(&self.status).0
    }

    /// Why the run failed, if it did.
    pub fn error(&self) -> Option<String> {
        relock(&self.status).1.clone()
    }

    /// Sets the status (and the failure reason) and wakes everyone waiting on it.
    pub fn set_status(&self, status: RunStatus, error: Option<String>) {
        *relock(&self.status) = (status, error);
        self.wake_all();
    }

    /// Waits while `blocked` holds, woken by [`LiveRun::progress`]; the poll bounds a missed
    /// notification (they reach only waiters registered at the time).
    pub async fn wait_while(&self, mut blocked: impl FnMut(&Self) -> bool) {
        while blocked(self) {
            tokio::select! {
                _ = self.progress.notified() => {}
                _ = tokio::time::sleep(std::time::Duration::from_millis(20)) => {}
            }
        }
    }

    /// Wakes the learner and every blocked inserter.
    pub fn wake_all(&self) {
        self.data_cv.notify_all();
        self.progress.notify_waiters();
    }

    /// Whether inserts may proceed now: the rate limiter's say, or for an on-policy run
    /// whether its epoch has room.
    pub fn insert_allowed(&self) -> bool {
        let d = self.lock_ingest();
        if d.epoch.is_some() {
            return !d.epoch_full();
        }
        let inserted = d.env_steps;
        drop(d);
        self.limiter
            .insert_allowed(inserted, self.updates.load(Ordering::Acquire))
    }

    /// Whether the run has collected its step budget (`train.steps`).
    pub fn budget_reached(&self, env_steps: u64) -> bool {
        env_steps >= self.plan.config.train.steps
    }
}
