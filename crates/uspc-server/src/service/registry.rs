//! The run lifecycle: the [`Registry`] of runs this server holds in memory, each a
//! [`RunHandle`] (its [`LiveRun`] plus the learner thread's control channel). It creates runs,
//! resumes stored ones from their checkpoints at start-up, loads finished ones on first use,
//! sends commands to learners and shuts them all down.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use tokio::runtime::Handle;
use tokio::sync::{oneshot, watch};
use uspc_core::agent::Agent;
use uspc_core::config::{Algorithm, Config};
use uspc_core::replay::{ReplayBuffer, ReplayDims};

use super::batching::Batching;
use super::convert;
use super::durable::{self, DataDir, IngestImage};
use super::error::{ServiceError, ServiceResult};
use super::learner_thread::{CheckpointPolicy, Control, LearnerThread};
use super::plan::{self, EnvSpecJson, RunPlan};
use super::run::{EpisodeStats, EpochState, IngestState, LiveRun};
use crate::proto;
use uspc_store::{CheckpointMeta, NewRun, Retention, RunRow, RunStatus, Store, StoreError};
use uspc_wal::vfs::Fs;
use uspc_wal::Wal;

/// How long a run command (pause, checkpoint, stop) may wait for its learner.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(120);

/// Settings of the service (the server's flags).
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// Where replay files and transition logs are written.
    pub data_dir: DataDir,
    /// Checkpoint cadence.
    pub checkpoints: CheckpointPolicy,
    /// Largest estimated memory of one run.
    pub max_run_bytes: u64,
    /// Whether an ack waits for the transition log to reach the disk (`--durability ack`);
    /// otherwise what arrived since the last checkpoint is lost in a crash.
    pub durable_acks: bool,
    /// Which checkpoints each run keeps.
    pub retention: Retention,
    /// How concurrent inference calls of a run are gathered.
    pub batching: Batching,
}

/// A run this server holds in memory.
pub struct RunHandle {
    /// State shared with the learner.
    pub shared: Arc<LiveRun>,
    /// Commands to the learner thread.
    control: Mutex<std::sync::mpsc::Sender<Control>>,
    /// Joined at shutdown.
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl RunHandle {
    /// Sends a command to the learner thread and waits for its answer.
    pub async fn command<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<T>) -> Control,
    ) -> ServiceResult<T> {
        let (tx, rx) = oneshot::channel();
        let sent = self
            .control
            .lock()
            .map_err(|_| ServiceError::Internal("run control poisoned".into()))?
            .send(make(tx));
        if sent.is_err() {
            return Err(ServiceError::FailedPrecondition(format!(
                "run {:?} has no learner any more (status {})",
                self.shared.plan.name,
                self.shared.status().as_str()
            )));
        }
        self.shared.wake_all();
        match tokio::time::timeout(COMMAND_TIMEOUT, rx).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(ServiceError::Internal(
                "the learner ended before answering".into(),
            )),
            Err(_) => Err(ServiceError::DeadlineExceeded(
                "the learner did not answer in time".into(),
            )),
        }
    }
}

/// Every run the server holds, and how to create, load and end them.
pub struct Registry {
    /// The record.
    store: Store,
    /// The server's settings.
    cfg: ServiceConfig,
    /// Runs held in memory, by name.
    runs: RwLock<HashMap<String, Arc<RunHandle>>>,
    /// Runtime the learner threads drive store writes on.
    rt: Handle,
    /// Flips to true when the server begins to shut down.
    shutdown: watch::Receiver<bool>,
    /// Serialises creation, so the in-memory map and the store agree on names.
    creating: tokio::sync::Mutex<()>,
    /// Serialises episode replay uploads (their duplicate check, file and row).
    replay_turn: tokio::sync::Mutex<()>,
    /// Serialises the end of episode video uploads (duplicate check, rename and row).
    media_turn: tokio::sync::Mutex<()>,
}

impl Registry {
    /// An empty registry; call [`Registry::resume_all`] to load stored runs.
    pub fn new(store: Store, cfg: ServiceConfig, shutdown: watch::Receiver<bool>) -> Self {
        Self {
            store,
            cfg,
            runs: RwLock::new(HashMap::new()),
            rt: Handle::current(),
            shutdown,
            creating: tokio::sync::Mutex::new(()),
            replay_turn: tokio::sync::Mutex::new(()),
            media_turn: tokio::sync::Mutex::new(()),
        }
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The server's settings.
    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// Held while an episode replay is checked against the stored ones, written and recorded.
    pub(crate) fn replay_turn(&self) -> &tokio::sync::Mutex<()> {
        &self.replay_turn
    }

    /// Held while a received episode video is checked against the stored ones, renamed into
    /// place and recorded.
    pub(crate) fn media_turn(&self) -> &tokio::sync::Mutex<()> {
        &self.media_turn
    }

    /// Whether the server is shutting down.
    pub fn shutting_down(&self) -> bool {
        *self.shutdown.borrow()
    }

    /// A receiver that changes when the server begins to shut down.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shutdown.clone()
    }

    /// The live run called `name`.
    pub fn loaded(&self, name: &str) -> Option<Arc<RunHandle>> {
        self.runs.read().ok()?.get(name).cloned()
    }

    fn loaded_or_err(&self, row: &RunRow) -> ServiceResult<Arc<RunHandle>> {
        self.loaded(&row.name).ok_or_else(|| {
            let why = row
                .error
                .as_deref()
                .unwrap_or("it failed before the server started");
            ServiceError::FailedPrecondition(format!(
                "run {:?} is not loaded on this server: {why}",
                row.name
            ))
        })
    }

    /// The run called `name`, loading a finished one on first use; NOT_FOUND for an unknown
    /// name, FAILED_PRECONDITION for one this server does not hold.
    pub async fn require_loaded(&self, name: &str) -> ServiceResult<Arc<RunHandle>> {
        if let Some(r) = self.loaded(name) {
            return Ok(r);
        }
        // Tell an unknown run apart from one that exists but is not held here.
        let row = self.store.get_run_by_name(name).await?;
        // A run that ended before this server started still answers queries: its final
        // policy and critics are loaded on first use, without the replay buffer.
        if row.status == RunStatus::Stopped {
            let _guard = self.creating.lock().await;
            if self.loaded(name).is_none() {
                self.load_inner(&row, true).await?;
            }
        }
        self.loaded_or_err(&row)
    }

    fn insert(&self, run: Arc<RunHandle>) -> ServiceResult<()> {
        self.runs
            .write()
            .map_err(|_| ServiceError::Internal("registry poisoned".into()))?
            .insert(run.shared.plan.name.clone(), run);
        Ok(())
    }

    fn start(&self, id: i64, plan: RunPlan, parts: Parts) -> ServiceResult<Arc<RunHandle>> {
        let Parts {
            agent,
            data,
            status,
            wal,
            skipped_updates,
            serve_only,
        } = parts;
        let mut snapshot = agent.inference_snapshot()?;
        // Versions count the updates a crash lost too, so no published number is reused.
        snapshot.version = agent.updates() + skipped_updates;
        let shared = Arc::new(
            LiveRun::new(
                id,
                plan,
                data,
                snapshot,
                status,
                agent.updates() + skipped_updates,
                (wal, self.cfg.durable_acks),
            )
            .with_batching(self.cfg.batching),
        );
        shared.live().lambdas = agent.lambdas();
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = LearnerThread {
            run: shared.clone(),
            agent,
            store: self.store.clone(),
            rt: self.rt.clone(),
            data_dir: self.cfg.data_dir.clone(),
            checkpoints: self.cfg.checkpoints,
            retention: self.cfg.retention,
            skipped_updates,
            serve_only,
            control: rx,
        }
        .spawn()
        .map_err(|e| ServiceError::internal("starting the learner thread", e))?;
        let run = Arc::new(RunHandle {
            shared,
            control: Mutex::new(tx),
            thread: Mutex::new(Some(thread)),
        });
        self.insert(run.clone())?;
        Ok(run)
    }

    /// Creates (or, with `get_if_exists`, finds) a run.
    pub async fn create_run(&self, req: proto::CreateRunRequest) -> ServiceResult<proto::Run> {
        let plan = plan::plan_run(&req, self.cfg.max_run_bytes)?;
        let _guard = self.creating.lock().await;
        match self.store.get_run_by_name(&plan.name).await {
            Ok(row) if req.get_if_exists => {
                check_attach(&row, &plan)?;
                return self.run_message(row).await;
            }
            Ok(_) => {
                return Err(ServiceError::AlreadyExists(format!(
                    "a run named {:?} exists already",
                    plan.name
                )))
            }
            Err(StoreError::NotFound(_)) => {}
            Err(e) => return Err(e.into()),
        }
        let built = plan.clone();
        let (agent, buffer) = tokio::task::spawn_blocking(move || {
            let agent = Agent::new(built.algorithm, built.config.clone(), built.spec.clone())?;
            let buffer = new_buffer(&built)?;
            Ok::<_, uspc_core::Error>((agent, buffer))
        })
        .await
        .map_err(|e| ServiceError::internal("building the learner", e))??;
        let row = self
            .store
            .create_run(NewRun {
                name: plan.name.clone(),
                algorithm: plan.algorithm.name().to_string(),
                env_spec: serde_json::to_value(&plan.env)
                    .map_err(|e| ServiceError::internal("env spec", e))?,
                config: serde_json::to_value(&plan.config)
                    .map_err(|e| ServiceError::internal("config", e))?,
                seed: plan.config.seed,
            })
            .await?;
        let data = fresh_data(buffer, &plan, EpisodeStats::default(), 0);
        let wal = self.fresh_wal(row.id).await?;
        let parts = Parts {
            agent,
            data,
            status: RunStatus::Running,
            wal,
            skipped_updates: 0,
            serve_only: false,
        };
        self.start(row.id, plan, parts)?;
        tracing::info!(run = %row.name, id = row.id, "created run");
        self.run_message(row).await
    }

    /// Loads every stored run that was running or paused, from its latest checkpoint.
    pub async fn resume_all(&self) -> Result<usize, StoreError> {
        let mut n = 0;
        for row in self.store.list_runs().await? {
            if !matches!(row.status, RunStatus::Running | RunStatus::Paused) {
                continue;
            }
            match self.load(&row).await {
                Ok(()) => n += 1,
                Err(e) => {
                    tracing::error!(run = %row.name, error = %e, "could not resume run");
                    let why = format!("could not resume: {e}");
                    self.store.set_failed(row.id, &why).await?;
                }
            }
        }
        Ok(n)
    }

    async fn load(&self, row: &RunRow) -> ServiceResult<()> {
        self.load_inner(row, false).await
    }

    /// Loads a stored run from its latest checkpoint and replays its transition log after it;
    /// `serve_only` skips the replay buffer (a one-slot one stands in), for finished runs that
    /// only answer queries.
    async fn load_inner(&self, row: &RunRow, serve_only: bool) -> ServiceResult<()> {
        let plan = stored_plan(row)?;
        let ckpt = self.store.latest_checkpoint(row.id).await?;
        let stored = row.env_steps;
        let built = plan.clone();
        let data_dir = self.cfg.data_dir.clone();
        let restored = tokio::task::spawn_blocking(move || {
            restore(&built, ckpt.as_ref(), &data_dir, serve_only, stored)
        })
        .await
        .map_err(|e| ServiceError::internal("loading the learner", e))??;
        let Restored {
            agent,
            mut data,
            floor,
            update_step,
        } = restored;
        let dir = self.cfg.data_dir.wal_dir(row.id);
        let (fs, spec) = (self.cfg.data_dir.fs.clone(), plan.spec.clone());
        let (replayed, mut data) = tokio::task::spawn_blocking(move || {
            let r = durable::replay(fs, &dir, floor, &mut data, &spec);
            r.map(|r| (r, data))
        })
        .await
        .map_err(|e| ServiceError::internal("replaying the transition log", e))??;
        let env_steps = data.env_steps;
        // The replayed batches' episodes may be in the store already: recording is idempotent.
        self.store
            .record_episodes_at(row.id, &replayed.finished, env_steps)
            .await?;
        data.stats = self.stored_stats(row, &plan).await?;
        data.pending_costs.shrink_to_fit();
        // Counters never go backwards: updates a crash lost are counted, not redone.
        let mut updates = row.updates.max(update_step).max(agent.updates());
        if let Some(epoch) = data.epoch.as_mut() {
            let saved = update_step.max(agent.updates());
            updates = renumber_epoch(epoch, &mut data.buffer, updates, saved);
        }
        self.store
            .update_counters(row.id, env_steps, updates)
            .await?;
        let parts = Parts {
            skipped_updates: updates - agent.updates(),
            serve_only,
            agent,
            data,
            status: row.status,
            wal: replayed.wal,
        };
        self.start(row.id, plan, parts)?;
        tracing::info!(run = %row.name, env_steps, replayed = replayed.batches, "resumed run");
        Ok(())
    }

    /// A new run's transition log, empty: a deleted run's id can come back, its log must not.
    async fn fresh_wal(&self, id: i64) -> ServiceResult<Wal> {
        let dir = self.cfg.data_dir.wal_dir(id);
        let fs = self.cfg.data_dir.fs.clone();
        tokio::task::spawn_blocking(move || {
            clear_dir(&*fs, &dir)
                .map_err(|e| ServiceError::internal("clearing an old transition log", e))?;
            Ok(Wal::open_with(fs, &dir, 1, |_| Ok(()))?)
        })
        .await
        .map_err(|e| ServiceError::internal("opening the transition log", e))?
    }

    async fn stored_stats(&self, row: &RunRow, plan: &RunPlan) -> ServiceResult<EpisodeStats> {
        let s = &self.store;
        let rate = |r: Option<f64>, n: u64| (r.unwrap_or(0.0) * n as f64).round() as u64;
        let train_rate = s.violation_rate(row.id, false).await?;
        let eval_rate = s.violation_rate(row.id, true).await?;
        let window = plan.config.train.eval_episodes.max(1) as usize;
        let recent = |eps: Vec<uspc_store::EpisodeRow>| -> VecDeque<(f64, f64)> {
            eps.iter()
                .rev()
                .map(|e| (e.episode.reward, e.episode.costs.iter().sum()))
                .collect()
        };
        Ok(EpisodeStats {
            train: row.episodes,
            train_violated: rate(train_rate, row.episodes),
            eval: row.eval_episodes,
            eval_violated: rate(eval_rate, row.eval_episodes),
            recent_train: recent(s.episodes(row.id, 10, Some(false)).await?),
            recent_eval: recent(s.episodes(row.id, window as u32, Some(true)).await?),
            eval_window: window,
        })
    }

    /// Checkpoints every live run and ends its learner thread (server shutdown).
    pub async fn shutdown_all(&self) {
        let runs: Vec<Arc<RunHandle>> = match self.runs.read() {
            Ok(m) => m.values().cloned().collect(),
            Err(_) => return,
        };
        for run in runs {
            if let Err(e) = run.command(Control::Shutdown).await {
                tracing::debug!(run = %run.shared.plan.name, error = %e, "shutdown");
            }
            let thread = run.thread.lock().ok().and_then(|mut t| t.take());
            if let Some(t) = thread {
                let _ = tokio::task::spawn_blocking(move || t.join()).await;
            }
        }
    }

    /// The wire message for a stored run, with live numbers when it is loaded.
    pub async fn run_message(&self, row: RunRow) -> ServiceResult<proto::Run> {
        let replays = self.store.replay_count(row.id).await?;
        let media = self.store.media_count(row.id).await?;
        let mut m = convert::run_from_row(&row, (replays, media));
        if let Some(run) = self.loaded(&row.name) {
            convert::overlay_live(&mut m, &run.shared);
            return Ok(m);
        }
        let s = &self.store;
        m.violation_rate = s.violation_rate(row.id, false).await?.unwrap_or(0.0);
        m.eval_violation_rate = s.violation_rate(row.id, true).await?.unwrap_or(0.0);
        if let Some(sum) = s.last_episodes_summary(row.id, 10, false).await? {
            m.mean_reward_last10 = sum.mean_reward;
            m.mean_cost_last10 = sum.mean_cost_total;
        }
        Ok(m)
    }

    /// The wire message for the run called `name`.
    pub async fn run_by_name(&self, name: &str) -> ServiceResult<proto::Run> {
        let row = self.store.get_run_by_name(name).await?;
        self.run_message(row).await
    }

    /// Every stored run's wire message.
    pub async fn list_runs(&self) -> ServiceResult<Vec<proto::Run>> {
        let rows = self.store.list_runs().await?;
        let mut runs = Vec::with_capacity(rows.len());
        for row in rows {
            runs.push(self.run_message(row).await?);
        }
        Ok(runs)
    }

    /// Every checkpoint of the run called `name`, oldest first.
    pub async fn list_checkpoints(&self, name: &str) -> ServiceResult<Vec<CheckpointMeta>> {
        let row = self.store.get_run_by_name(name).await?;
        Ok(self.store.list_checkpoints(row.id).await?)
    }
}

/// Refuses to attach a request to a stored run that trains something else: another
/// algorithm or another environment spec (FAILED_PRECONDITION naming what differs).
fn check_attach(row: &RunRow, plan: &RunPlan) -> ServiceResult<()> {
    let differs = |what: &str, stored: &dyn std::fmt::Display, asked: &dyn std::fmt::Display| {
        ServiceError::FailedPrecondition(format!(
            "run {:?} exists with {what} {stored}, not {asked}; attach with the same {what} or \
             pick another name",
            row.name
        ))
    };
    if row.algorithm != plan.algorithm.name() {
        return Err(differs("algorithm", &row.algorithm, &plan.algorithm.name()));
    }
    let asked =
        serde_json::to_value(&plan.env).map_err(|e| ServiceError::internal("env spec", e))?;
    let (Some(stored), Some(asked)) = (row.env_spec.as_object(), asked.as_object()) else {
        return Err(ServiceError::Internal(
            "stored env spec is not an object".into(),
        ));
    };
    match asked.iter().find(|(k, v)| stored.get(*k) != Some(*v)) {
        Some((k, v)) => {
            let old = stored.get(k).cloned().unwrap_or_default();
            Err(differs(&format!("env.{k}"), &old, v))
        }
        None => Ok(()),
    }
}

/// What a live run is started from.
struct Parts {
    agent: Agent,
    data: IngestState,
    status: RunStatus,
    wal: Wal,
    skipped_updates: u64,
    /// Loaded only to answer queries, with a one-slot stand-in for its replay buffer.
    serve_only: bool,
}

/// A run rebuilt from its checkpoint, before its log is replayed.
struct Restored {
    agent: Agent,
    data: IngestState,
    /// The first log record the checkpoint lacks.
    floor: u64,
    /// The checkpoint's update count.
    update_step: u64,
}

/// An on-policy run resumed past versions a crash lost (`recorded` above the checkpoint's
/// `saved` version): workers may hold actions of those versions, so none of their numbers is
/// reused, and the epoch collected for them is counted as stale. Returns the version to go on
/// from (the run's update count).
fn renumber_epoch(
    epoch: &mut EpochState,
    buffer: &mut ReplayBuffer,
    recorded: u64,
    saved: u64,
) -> u64 {
    if recorded == saved {
        epoch.version = recorded;
        return recorded;
    }
    epoch.stale += buffer.len() as u64;
    buffer.clear();
    epoch.version = recorded + 1;
    recorded + 1
}

/// The plan a stored run was created with.
fn stored_plan(row: &RunRow) -> ServiceResult<RunPlan> {
    let env: EnvSpecJson = serde_json::from_value(row.env_spec.clone())
        .map_err(|e| ServiceError::internal("stored env spec", e))?;
    let config: Config = serde_json::from_value(row.config.clone())
        .map_err(|e| ServiceError::internal("stored config", e))?;
    let algorithm = Algorithm::from_name(&row.algorithm)?;
    plan::plan_from_parts(row.name.clone(), algorithm, env, config, u64::MAX)
}

/// The learner, buffer and ingest state of `ckpt` (a new learner and empty state without
/// one). Blocking: it deserialises networks and buffers.
fn restore(
    plan: &RunPlan,
    ckpt: Option<&uspc_store::CheckpointRow>,
    data_dir: &DataDir,
    serve_only: bool,
    stored_env_steps: u64,
) -> ServiceResult<Restored> {
    let Some(ckpt) = ckpt else {
        let agent = Agent::new(plan.algorithm, plan.config.clone(), plan.spec.clone())?;
        let data = fresh_data(new_buffer(plan)?, plan, EpisodeStats::default(), 0);
        return Ok(Restored {
            agent,
            data,
            floor: 1,
            update_step: 0,
        });
    };
    let agent = Agent::from_checkpoint(&ckpt.learner)?;
    let buffer = if serve_only {
        let mut tiny = plan.clone();
        tiny.config.train.buffer_capacity = 1;
        new_buffer(&tiny)?
    } else {
        restore_buffer(plan, ckpt, data_dir)?
    };
    // Without an ingest state (a checkpoint from before the log) the stored count can be ahead
    // of the checkpoint's, and counters never go backwards.
    let steps = ckpt.meta.env_step.max(stored_env_steps);
    let mut data = fresh_data(buffer, plan, EpisodeStats::default(), steps);
    // The version the run had published when it saved the checkpoint (with updates an
    // earlier crash lost).
    if let Some(e) = data.epoch.as_mut() {
        e.version = ckpt.meta.update_step.max(agent.updates());
    }
    let mut floor = 1;
    if let Some(json) = &ckpt.ingest {
        let image = IngestImage::parse(json)?;
        floor = image.wal_next;
        image.restore(&mut data);
    }
    Ok(Restored {
        agent,
        data,
        floor,
        update_step: ckpt.meta.update_step,
    })
}

/// The replay buffer a checkpoint saved. Its file missing or damaged is a refusal: the ingest
/// state and the cut log count its transitions as kept, so an empty stand-in would lose them
/// silently. Only a checkpoint from before the log (no ingest state) may lack one.
fn restore_buffer(
    plan: &RunPlan,
    ckpt: &uspc_store::CheckpointRow,
    data_dir: &DataDir,
) -> ServiceResult<ReplayBuffer> {
    let Some(stored) = ckpt.meta.replay_path.as_deref() else {
        if ckpt.ingest.is_some() {
            return Err(ServiceError::DataLost(format!(
                "checkpoint {} names no replay file",
                ckpt.meta.id
            )));
        }
        return Ok(new_buffer(plan)?);
    };
    data_dir
        .read_replay(stored, &ckpt.meta)
        .map_err(|e| ServiceError::DataLost(e.to_string()))
}

/// Removes a directory's files (a transition log's segments) and flushes the removals.
fn clear_dir(fs: &dyn Fs, dir: &Path) -> std::io::Result<()> {
    if !fs.exists(dir)? {
        return Ok(());
    }
    for path in fs.list(dir)? {
        fs.remove(&path)?;
    }
    fs.sync_dir(dir)
}

pub(crate) fn new_buffer(plan: &RunPlan) -> uspc_core::Result<ReplayBuffer> {
    let dims = ReplayDims {
        obs_dim: plan.spec.obs_dim,
        act_dim: plan.spec.act_dim(),
        num_costs: plan.spec.num_costs,
    };
    // The buffer's own stream, as the in-process trainer derives it.
    ReplayBuffer::new(dims, plan.buffer_capacity(), plan.config.seed ^ 4)
}

pub(crate) fn fresh_data(
    buffer: ReplayBuffer,
    plan: &RunPlan,
    mut stats: EpisodeStats,
    env_steps: u64,
) -> IngestState {
    stats.eval_window = plan.config.train.eval_episodes.max(1) as usize;
    IngestState {
        buffer,
        env_steps,
        open: HashMap::new(),
        next_stream: 0,
        pending_costs: Vec::new(),
        stats,
        workers: HashMap::new(),
        batches: 0,
        unrecorded: Vec::new(),
        recording: BTreeMap::new(),
        next_ticket: 0,
        epoch: plan.algorithm.is_on_policy().then_some(EpochState {
            version: 0,
            stale: 0,
            steps: plan.config.onpolicy.steps_per_epoch,
        }),
    }
}
