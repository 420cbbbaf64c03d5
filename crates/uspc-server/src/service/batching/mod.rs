//! Cross-worker batching of inference (SEED RL's central inference): concurrent `Act`,
//! `ScoreAction` and `FilterAction` calls for one run are queued to one OS thread per run,
//! which takes every call already waiting (up to [`Batching::max_rows`] rows, waiting at most
//! [`Batching::wait`] for more) and answers them with one pass per kind on one snapshot
//! ([`passes`]).
//!
//! With one client nothing waits: the thread takes the lone call at once. Under load the calls
//! that arrive while a pass runs form the next batch, so the per-call costs (the state half of
//! the first layer, weights streaming through the cache, small GEMMs, a blocking-pool hop) are
//! paid per batch. Every request keeps its own exploration (or filter candidate) stream, so its
//! answer is what it would get alone up to float summation order.

mod passes;

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use uspc_core::shield::FilterOptions;

use super::error::{ServiceError, ServiceResult};
use super::filter::FilterOutcome;
use super::query::{ActMode, Actions, ScoreOutcome};
use super::run::LiveRun;
use passes::run_batch;

/// How calls are gathered; `max_rows = 0` turns batching off (each call is its own pass on
/// the blocking pool).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Batching {
    /// Most rows (observations for `Act`, observation-action pairs for `ScoreAction`,
    /// candidates for `FilterAction`) one gathered pass takes.
    pub max_rows: usize,
    /// How long the first call of a batch waits for company; zero takes only what is queued.
    pub wait: Duration,
}

impl Default for Batching {
    fn default() -> Self {
        Self {
            max_rows: 4096,
            wait: Duration::ZERO,
        }
    }
}

impl Batching {
    /// Each call alone.
    pub fn off() -> Self {
        Self {
            max_rows: 0,
            wait: Duration::ZERO,
        }
    }
}

/// An `Act` call, checked.
pub struct ActCall {
    pub obs: Vec<f32>,
    pub rows: usize,
    pub mode: ActMode,
    pub stream: u64,
}

/// A `ScoreAction` call, checked: `rows = n * k` pairs.
pub struct ScoreCall {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub k: usize,
    pub rows: usize,
}

/// A `FilterAction` call, checked: `n` observations with one proposal each.
pub struct FilterCall {
    pub obs: Vec<f32>,
    pub proposals: Vec<f32>,
    pub opts: FilterOptions,
    pub n: usize,
    pub stream: u64,
}

/// A call with the run it is for (all of one gatherer's calls are for its run).
type Queued = (Arc<LiveRun>, Job);

enum Job {
    Act(ActCall, oneshot::Sender<ServiceResult<Actions>>),
    Score(ScoreCall, oneshot::Sender<ServiceResult<ScoreOutcome>>),
    Filter(FilterCall, oneshot::Sender<ServiceResult<FilterOutcome>>),
}

impl Job {
    fn rows(&self) -> usize {
        match self {
            Job::Act(c, _) => c.rows,
            Job::Score(c, _) => c.rows,
            // The search's largest pass: the policy action and 2K sampled candidates each.
            Job::Filter(c, _) => c.n * (1 + 2 * c.opts.candidates),
        }
    }
}

/// A run's gathering thread, started by its first call; it ends when the run is dropped.
pub struct Gatherer {
    settings: Batching,
    queue: OnceLock<Sender<Queued>>,
}

impl std::fmt::Debug for Gatherer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gatherer")
            .field("settings", &self.settings)
            .finish_non_exhaustive()
    }
}

impl Gatherer {
    pub fn new(settings: Batching) -> Self {
        Self {
            settings,
            queue: OnceLock::new(),
        }
    }

    /// Queues `job`; gives it back for the caller to answer alone when batching is off, when
    /// the call fills a gathered pass by itself (it gains nothing from company and would hold
    /// the thread that every small call queued behind it waits on), or when the thread could
    /// not be started or has stopped.
    fn submit(&self, run: &Arc<LiveRun>, job: Job) -> Result<(), Job> {
        if job.rows() >= self.settings.max_rows {
            return Err(job);
        }
        let queue = self.queue.get_or_init(|| self.start(&run.plan.name));
        queue.send((run.clone(), job)).map_err(|e| (e.0).1)
    }

    fn start(&self, name: &str) -> Sender<Queued> {
        let (tx, rx) = mpsc::channel();
        let settings = self.settings;
        let spawned = std::thread::Builder::new()
            .name(format!("uspc-infer-{name}"))
            .spawn(move || serve(rx, settings));
        if let Err(e) = spawned {
            // The receiver is gone with the closure: every submit fails and falls back.
            tracing::error!(run = name, error = %e, "could not start the inference thread");
        }
        tx
    }
}

/// `Act` through the run's gatherer (or alone when batching is off or unavailable).
pub async fn act(run: Arc<LiveRun>, call: ActCall) -> ServiceResult<Actions> {
    let (tx, rx) = oneshot::channel();
    dispatch(run, Job::Act(call, tx), "act").await?;
    answer(rx, "act").await
}

/// `ScoreAction` through the run's gatherer (or alone when batching is off or unavailable).
pub async fn score(run: Arc<LiveRun>, call: ScoreCall) -> ServiceResult<ScoreOutcome> {
    let (tx, rx) = oneshot::channel();
    dispatch(run, Job::Score(call, tx), "score").await?;
    answer(rx, "score").await
}

/// `FilterAction` through the run's gatherer (or alone when batching is off or unavailable).
pub async fn filter(run: Arc<LiveRun>, call: FilterCall) -> ServiceResult<FilterOutcome> {
    let (tx, rx) = oneshot::channel();
    dispatch(run, Job::Filter(call, tx), "filter").await?;
    answer(rx, "filter").await
}

/// Queues `job` to the run's thread, or answers it as a batch of one on the blocking pool.
async fn dispatch(run: Arc<LiveRun>, job: Job, what: &'static str) -> ServiceResult<()> {
    let Err(job) = run.gather.submit(&run, job) else {
        return Ok(());
    };
    tokio::task::spawn_blocking(move || run_batch(&run, vec![job]))
        .await
        .map_err(|e| ServiceError::internal(what, e))
}

async fn answer<T>(
    rx: oneshot::Receiver<ServiceResult<T>>,
    what: &'static str,
) -> ServiceResult<T> {
    rx.await.map_err(|e| ServiceError::internal(what, e))?
}

/// The thread: one gathered batch at a time until the run is dropped.
fn serve(rx: Receiver<Queued>, s: Batching) {
    while let Ok((run, first)) = rx.recv() {
        let mut rows = first.rows();
        let mut jobs = vec![first];
        let deadline = Instant::now() + s.wait;
        while rows < s.max_rows {
            let next = match rx.try_recv() {
                Ok((_, j)) => j,
                Err(TryRecvError::Disconnected) => break,
                Err(TryRecvError::Empty) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        break;
                    }
                    match rx.recv_timeout(left) {
                        Ok((_, j)) => j,
                        Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                    }
                }
            };
            rows += next.rows();
            jobs.push(next);
        }
        run_batch(&run, jobs);
    }
}

#[cfg(test)]
mod tests;
