//! Cross-worker batching of inference (SEED RL's central inference): concurrent `Act` and
//! `ScoreAction` calls for one run are queued to one OS thread per run, which takes every call
//! already waiting (up to [`Batching::max_rows`] rows, waiting at most [`Batching::wait`] for
//! more) and answers them with one network pass per kind on one snapshot.
//!
//! With one client nothing waits: the thread takes the lone call at once. Under load the calls
//! that arrive while a pass runs form the next batch, so the per-call costs (the state half of
//! the first layer, weights streaming through the cache, small GEMMs, a blocking-pool hop) are
//! paid per batch. Every request keeps its own exploration stream, so its actions are what it
//! would get alone up to float summation order.

use std::borrow::Cow;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use uspc_core::rng::{fill_uniform_box, rng_for};
use uspc_core::InferenceSnapshot;

use super::error::{ServiceError, ServiceResult};
use super::query::{verdicts, ActMode, Actions, ScoreOutcome};
use super::run::LiveRun;

/// How calls are gathered; `max_rows = 0` turns batching off (each call is its own pass on
/// the blocking pool).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Batching {
    /// Most rows (observations for `Act`, observation-action pairs for `ScoreAction`) one
    /// gathered pass takes.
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

/// A call with the run it is for (all of one gatherer's calls are for its run).
type Queued = (Arc<LiveRun>, Job);

enum Job {
    Act(ActCall, oneshot::Sender<ServiceResult<Actions>>),
    Score(ScoreCall, oneshot::Sender<ServiceResult<ScoreOutcome>>),
}

impl Job {
    fn rows(&self) -> usize {
        match self {
            Job::Act(c, _) => c.rows,
            Job::Score(c, _) => c.rows,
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

    /// Whether calls are gathered at all.
    pub fn enabled(&self) -> bool {
        self.settings.max_rows > 0
    }

    /// Queues `job`; gives it back if the thread could not be started or has stopped, so the
    /// caller answers the call itself.
    fn submit(&self, run: &Arc<LiveRun>, job: Job) -> Result<(), Job> {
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

/// Queues `job` to the run's thread, or answers it as a batch of one on the blocking pool.
async fn dispatch(run: Arc<LiveRun>, job: Job, what: &'static str) -> ServiceResult<()> {
    let job = if run.gather.enabled() {
        match run.gather.submit(&run, job) {
            Ok(()) => return Ok(()),
            Err(job) => job,
        }
    } else {
        job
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

/// A failure of a pass several calls shared, for each of them: bad input stays bad input,
/// anything else is internal (logged where it is mapped, not sent).
fn shared_failure(e: &uspc_core::Error) -> ServiceError {
    match e {
        uspc_core::Error::Input(m) => ServiceError::from(uspc_core::Error::Input(m.clone())),
        other => ServiceError::internal("inference", other),
    }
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

/// Answers every job of a batch from one snapshot: one pass for the `Act` calls, one per
/// candidate count for the `ScoreAction` calls.
fn run_batch(run: &LiveRun, jobs: Vec<Job>) {
    let snap = run.snapshot.load_full();
    let (mut acts, mut scores) = (Vec::new(), Vec::new());
    for j in jobs {
        match j {
            Job::Act(c, tx) => acts.push((c, tx)),
            Job::Score(c, tx) => scores.push((c, tx)),
        }
    }
    if !acts.is_empty() {
        let calls: Vec<&ActCall> = acts.iter().map(|(c, _)| c).collect();
        let answers = act_batch(run, &snap, &calls);
        for ((_, tx), a) in acts.into_iter().zip(answers) {
            let _ = tx.send(a);
        }
    }
    let mut ks: Vec<usize> = scores.iter().map(|(c, _)| c.k).collect();
    ks.sort_unstable();
    ks.dedup();
    for k in ks {
        let (same, rest): (Vec<_>, Vec<_>) = scores.into_iter().partition(|(c, _)| c.k == k);
        scores = rest;
        let calls: Vec<&ScoreCall> = same.iter().map(|(c, _)| c).collect();
        let answers = score_batch(&snap, &calls);
        for ((_, tx), a) in same.into_iter().zip(answers) {
            let _ = tx.send(a);
        }
    }
}

/// Actions for every call: warm-up calls draw uniformly, the others share one policy pass.
fn act_batch(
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
fn score_batch(snap: &InferenceSnapshot, calls: &[&ScoreCall]) -> Vec<ServiceResult<ScoreOutcome>> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::testutil::live_run;

    fn act_call(obs: Vec<f32>, mode: ActMode, stream: u64) -> ActCall {
        ActCall {
            rows: obs.len(),
            obs,
            mode,
            stream,
        }
    }

    fn score_call(obs: Vec<f32>, actions: Vec<f32>, k: usize) -> ScoreCall {
        ScoreCall {
            rows: obs.len() * k,
            obs,
            actions,
            k,
        }
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5)
    }

    /// Calls of every mode and candidate count in one gathered batch: each answer is what
    /// the call gets alone (its own exploration stream, its own rows of the shared passes).
    #[test]
    fn a_gathered_batch_answers_each_call_as_it_would_be_answered_alone() {
        let run = Arc::new(live_run());
        let snap = run.snapshot.load_full();
        let acts = [
            (
                "deterministic, 1 obs",
                act_call(vec![0.3], ActMode::Deterministic, 1),
            ),
            (
                "explore, 2 obs",
                act_call(vec![-0.5, 0.9], ActMode::Explore, 2),
            ),
            (
                "warm-up, 2 obs",
                act_call(vec![0.1, 0.2], ActMode::Warmup, 3),
            ),
            (
                "deterministic, 3 obs",
                act_call(vec![0.7, -0.2, 0.0], ActMode::Deterministic, 4),
            ),
        ];
        let scores = [
            ("k 1", score_call(vec![0.4], vec![0.5], 1)),
            (
                "k 2",
                score_call(vec![0.4, -0.6], vec![0.5, -0.1, 0.2, 0.9], 2),
            ),
            ("k 1 again", score_call(vec![-0.8, 0.1], vec![0.0, -1.0], 1)),
        ];
        let alone_acts: Vec<Actions> = (acts.iter())
            .map(|(_, c)| act_batch(&run, &snap, &[c]).pop().unwrap().unwrap())
            .collect();
        let alone_scores: Vec<ScoreOutcome> = (scores.iter())
            .map(|(_, c)| score_batch(&snap, &[c]).pop().unwrap().unwrap())
            .collect();
        let (mut jobs, mut act_rx, mut score_rx) = (Vec::new(), Vec::new(), Vec::new());
        // Interleaved, as calls arrive.
        let mut scores = scores.into_iter();
        for (name, c) in acts {
            let (tx, rx) = oneshot::channel();
            jobs.push(Job::Act(c, tx));
            act_rx.push((name, rx));
            if let Some((name, c)) = scores.next() {
                let (tx, rx) = oneshot::channel();
                jobs.push(Job::Score(c, tx));
                score_rx.push((name, rx));
            }
        }
        run_batch(&run, jobs);
        for ((name, mut rx), alone) in act_rx.into_iter().zip(alone_acts) {
            let got = rx.try_recv().unwrap().unwrap();
            assert!(
                close(&got.actions, &alone.actions),
                "{name}: {got:?} vs {alone:?}"
            );
        }
        for ((name, mut rx), alone) in score_rx.into_iter().zip(alone_scores) {
            let got = rx.try_recv().unwrap().unwrap();
            assert_eq!(got.safe.len(), alone.safe.len(), "{name}");
            for (g, a) in got.constraints.iter().zip(&alone.constraints) {
                assert!(close(&g.scores.mean, &a.scores.mean), "{name}");
                assert!(close(&g.scores.ucb, &a.scores.ucb), "{name}");
            }
        }
    }

    #[test]
    fn the_thread_answers_a_queued_call() {
        let run = Arc::new(live_run());
        let (tx, rx) = oneshot::channel();
        let call = act_call(vec![0.3], ActMode::Deterministic, 1);
        assert!(run.gather.submit(&run, Job::Act(call, tx)).is_ok());
        let got = rx.blocking_recv().unwrap().unwrap();
        assert_eq!(got.actions.len(), 1);
    }
}
