//! The learner thread of one run: a dedicated OS thread (never a tokio worker) that owns the
//! [`Agent`], draws minibatches while the rate limiter says updates are owed, publishes
//! inference snapshots, and writes metrics and checkpoints to the store.
//!
//! Store writes are async; this thread drives them with the runtime's `Handle::block_on`,
//! which is allowed because it is not a runtime thread. `metrics.rs` writes the metrics,
//! `checkpoint.rs` the checkpoints.

mod checkpoint;
mod epoch;
mod metrics;

use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::runtime::Handle;
use tokio::sync::oneshot;
use uspc_core::agent::Agent;
use uspc_core::replay::{Batch, ReplayDims};
use uspc_core::UpdateStats;

use super::durable::DataDir;
use super::error::{ServiceError, ServiceResult};
use super::run::LiveRun;
use uspc_store::{CheckpointMeta, Retention, RunStatus, Store};

/// How often the learner writes metrics and counters.
const METRICS_EVERY: Duration = Duration::from_secs(1);
/// Longest the learner sleeps before looking at its commands again.
pub(super) const IDLE_WAIT: Duration = Duration::from_millis(50);
/// Snapshots are republished at most this often while updates stream (plus whenever the
/// learner runs out of work), so tiny networks do not spend their time copying weights.
const PUBLISH_EVERY: Duration = Duration::from_millis(5);

/// Commands from request handlers; each reply says when it is done.
#[derive(Debug)]
pub enum Control {
    /// Stop updating (status paused).
    Pause(oneshot::Sender<()>),
    /// Start updating again.
    Resume(oneshot::Sender<()>),
    /// Checkpoint now.
    Checkpoint(oneshot::Sender<ServiceResult<CheckpointMeta>>),
    /// Checkpoint and end the run (status stopped).
    Stop(oneshot::Sender<ServiceResult<()>>),
    /// Checkpoint and exit, leaving the status as it is (server shutdown; the run resumes
    /// on the next start).
    Shutdown(oneshot::Sender<()>),
}

/// Checkpoint cadence.
#[derive(Debug, Clone, Copy)]
pub struct CheckpointPolicy {
    /// Every this many updates (0 = never by count).
    pub every_updates: u64,
    /// And at least this often while anything changed (0 = never by time).
    pub every: Duration,
}

/// Everything the thread owns.
pub struct LearnerThread {
    /// The shared run.
    pub run: Arc<LiveRun>,
    /// The learner.
    pub agent: Agent,
    /// The record.
    pub store: Store,
    /// Runtime to drive store writes on.
    pub rt: Handle,
    /// Where replay files go.
    pub data_dir: DataDir,
    /// Checkpoint cadence.
    pub checkpoints: CheckpointPolicy,
    /// Which checkpoints are kept.
    pub retention: Retention,
    /// Updates a crash lost (done after the last checkpoint): counted, not redone, so the
    /// update counter never goes back and a restart brings no catch-up burst.
    pub skipped_updates: u64,
    /// Loaded only to answer queries (a finished run), its replay buffer a one-slot stand-in:
    /// a checkpoint would write that over the run's real final buffer, so none is written.
    pub serve_only: bool,
    /// Commands.
    pub control: Receiver<Control>,
}

/// Whether the thread carries on after a command.
pub(super) enum Flow {
    Continue,
    Exit,
}

/// When the learner last wrote metrics, checkpointed and published, and what it had then.
struct Clock {
    metrics_at: Instant,
    metrics_steps: u64,
    metrics_updates: u64,
    checkpoint_at: Instant,
    checkpoint_updates: u64,
    checkpoint_steps: u64,
    checkpoint_batches: u64,
    published_at: Instant,
    unpublished: bool,
}

impl LearnerThread {
    /// Starts the thread; it runs until stopped, shut down, or the run fails.
    pub fn spawn(self) -> std::io::Result<std::thread::JoinHandle<()>> {
        let name = format!("learner-{}", self.run.id);
        std::thread::Builder::new().name(name).spawn(move || {
            let run = self.run.clone();
            let store = self.store.clone();
            let rt = self.rt.clone();
            let outcome =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || self.main()));
            let error = match outcome {
                Ok(Ok(())) => return,
                Ok(Err(e)) => e.to_string(),
                Err(panic) => panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "learner panicked".into()),
            };
            tracing::error!(run = %run.plan.name, %error, "learner failed");
            run.set_status(RunStatus::Failed, Some(error));
            if let Err(e) = rt.block_on(store.set_status(run.id, RunStatus::Failed)) {
                tracing::error!(run = %run.plan.name, error = %e, "recording the failure");
            }
        })
    }

    fn main(mut self) -> ServiceResult<()> {
        let spec = self.agent.spec().clone();
        let dims = ReplayDims {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim(),
            num_costs: spec.num_costs,
        };
        let mut batch = Batch::new(&dims, self.agent.config().train.batch_size);
        let mut clock = self.start_clock();
        self.run.live().lambdas = self.agent.lambdas();
        loop {
            match self.control.try_recv() {
                Ok(cmd) => {
                    if let Flow::Exit = self.command(cmd, &mut clock)? {
                        return Ok(());
                    }
                    continue;
                }
                Err(TryRecvError::Disconnected) => {
                    // The server dropped the run without a command: keep what was learned.
                    self.checkpoint(&mut clock)?;
                    return Ok(());
                }
                Err(TryRecvError::Empty) => {}
            }
            let flow = if self.run.status() != RunStatus::Running {
                self.idle_turn(&mut clock)?
            } else if self.agent.steps_per_epoch().is_some() {
                self.epoch_turn(&mut clock)?
            } else {
                self.update_turn(&mut clock, &mut batch)?
            };
            if let Flow::Exit = flow {
                return Ok(());
            }
        }
    }

    /// The clock at start-up: nothing written, checkpointed or published since now, against
    /// the counters the run starts from.
    fn start_clock(&self) -> Clock {
        let now = Instant::now();
        let steps = self.run.lock_ingest().env_steps;
        Clock {
            metrics_at: now,
            metrics_steps: steps,
            metrics_updates: self.total_updates(),
            checkpoint_at: now,
            checkpoint_updates: self.total_updates(),
            checkpoint_steps: steps,
            checkpoint_batches: self.run.lock_ingest().batches,
            published_at: now,
            unpublished: false,
        }
    }

    /// Not running (paused or finished): wait a little for a command; exits when the server
    /// has dropped the run.
    fn idle_turn(&mut self, clock: &mut Clock) -> ServiceResult<Flow> {
        match self.control.recv_timeout(IDLE_WAIT) {
            Ok(cmd) => self.command(cmd, clock),
            Err(RecvTimeoutError::Timeout) => Ok(Flow::Continue),
            Err(RecvTimeoutError::Disconnected) => Ok(Flow::Exit),
        }
    }

    /// One off-policy step: an update if one is owed (publishing the snapshot at most every
    /// [`PUBLISH_EVERY`], or when it was the last owed), else publish what is pending, finish
    /// a run whose budget is reached, or wait for data.
    fn update_turn(&mut self, clock: &mut Clock, batch: &mut Batch) -> ServiceResult<Flow> {
        let (owed, costs, env_steps) = {
            let mut d = self.run.lock_ingest();
            let owed = self
                .run
                .limiter
                .updates_owed(d.env_steps, self.total_updates());
            (owed, std::mem::take(&mut d.pending_costs), d.env_steps)
        };
        for c in &costs {
            self.agent.record_episode_costs(c)?;
        }
        if owed == 0 {
            if clock.unpublished {
                self.publish(clock)?;
            }
            return self.finish_or_wait(clock, env_steps);
        }
        {
            let mut d = self.run.lock_ingest();
            self.agent.sample(&mut d.buffer, batch)?;
        }
        let stats = self.agent.update(batch)?;
        self.run
            .updates
            .store(self.total_updates(), Ordering::Release);
        clock.unpublished = true;
        if owed == 1 || clock.published_at.elapsed() >= PUBLISH_EVERY {
            self.publish(clock)?;
        }
        self.run.progress.notify_waiters();
        self.periodic(clock, Some(stats))?;
        Ok(Flow::Continue)
    }

    /// Nothing to train on (either loop): the end of the run once `env_steps` reaches its
    /// budget, else the periodic work and a wait for data.
    fn finish_or_wait(&mut self, clock: &mut Clock, env_steps: u64) -> ServiceResult<Flow> {
        if self.run.budget_reached(env_steps) {
            self.finish(clock)?;
            return Ok(Flow::Exit);
        }
        self.periodic(clock, None)?;
        let guard = self.run.lock_ingest();
        // Woken by arriving data; the timeout bounds command latency.
        let _ = self.run.data_cv.wait_timeout(guard, IDLE_WAIT);
        Ok(Flow::Continue)
    }

    fn command(&mut self, cmd: Control, clock: &mut Clock) -> ServiceResult<Flow> {
        match cmd {
            Control::Pause(reply) => {
                self.publish(clock)?;
                // The record shows the counters the run paused at, not those of the last
                // metrics tick.
                self.write_metrics(clock, None)?;
                self.set_status(RunStatus::Paused)?;
                let _ = reply.send(());
            }
            Control::Resume(reply) => {
                self.set_status(RunStatus::Running)?;
                let _ = reply.send(());
            }
            Control::Checkpoint(reply) => {
                let r = match self.serve_only {
                    true => self.final_checkpoint(),
                    false => self.checkpoint(clock),
                };
                let _ = reply.send(r);
            }
            Control::Stop(reply) => {
                let saved = match self.serve_only {
                    true => self.final_checkpoint(),
                    false => self.checkpoint(clock),
                };
                let r = saved.and_then(|_| self.set_status(RunStatus::Stopped));
                let _ = reply.send(r.map(|_| ()));
                return Ok(Flow::Exit);
            }
            Control::Shutdown(reply) => {
                // A finished run was checkpointed when it ended, and one whose counters have
                // not moved since its last checkpoint has nothing new to keep (what ingest
                // changed without moving them is in the transition log).
                if matches!(self.run.status(), RunStatus::Stopped | RunStatus::Failed)
                    || self.unchanged_since_checkpoint(clock)
                {
                    let _ = reply.send(());
                    return Ok(Flow::Exit);
                }
                let r = self.checkpoint(clock);
                let _ = reply.send(());
                r?;
                return Ok(Flow::Exit);
            }
        }
        Ok(Flow::Continue)
    }

    /// A finished run's latest checkpoint, which stands as its final one.
    fn final_checkpoint(&self) -> ServiceResult<CheckpointMeta> {
        let all = self.rt.block_on(self.store.list_checkpoints(self.run.id))?;
        all.into_iter().last().ok_or_else(|| {
            ServiceError::FailedPrecondition(format!(
                "run {:?} is finished and has no checkpoint",
                self.run.plan.name
            ))
        })
    }

    /// Updates done, with those a crash lost.
    fn total_updates(&self) -> u64 {
        self.agent.updates() + self.skipped_updates
    }

    fn unchanged_since_checkpoint(&self, clock: &Clock) -> bool {
        self.total_updates() == clock.checkpoint_updates
            && self.run.lock_ingest().batches == clock.checkpoint_batches
    }

    fn set_status(&self, status: RunStatus) -> ServiceResult<()> {
        self.rt
            .block_on(self.store.set_status(self.run.id, status))?;
        self.run.set_status(status, None);
        Ok(())
    }

    /// The step budget is collected and every owed update done: checkpoint and stop.
    fn finish(&mut self, clock: &mut Clock) -> ServiceResult<()> {
        self.write_metrics(clock, None)?;
        self.checkpoint(clock)?;
        self.set_status(RunStatus::Stopped)?;
        tracing::info!(run = %self.run.plan.name, updates = self.total_updates(), "run finished its step budget");
        Ok(())
    }

    fn publish(&mut self, clock: &mut Clock) -> ServiceResult<()> {
        let mut snap = self.agent.inference_snapshot()?;
        snap.version = self.total_updates();
        self.run.snapshot.store(Arc::new(snap));
        clock.published_at = Instant::now();
        clock.unpublished = false;
        Ok(())
    }

    fn periodic(&mut self, clock: &mut Clock, stats: Option<UpdateStats>) -> ServiceResult<()> {
        if let Some(s) = &stats {
            let mut live = self.run.live();
            live.lambdas = s.lambdas.clone();
            live.last = Some(s.clone());
        }
        if clock.metrics_at.elapsed() >= METRICS_EVERY {
            self.write_metrics(clock, stats.as_ref())?;
        }
        let p = self.checkpoints;
        let updates = self.total_updates();
        let steps = self.run.lock_ingest().env_steps;
        let by_count = p.every_updates > 0 && updates >= clock.checkpoint_updates + p.every_updates;
        let changed = updates != clock.checkpoint_updates || steps != clock.checkpoint_steps;
        let by_time = !p.every.is_zero() && changed && clock.checkpoint_at.elapsed() >= p.every;
        if by_count || by_time {
            self.checkpoint(clock)?;
        }
        Ok(())
    }
}
