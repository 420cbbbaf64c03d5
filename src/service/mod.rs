//! The gRPC service: a [`Registry`] of live runs, each with a learner thread, and the
//! `uspc.v1.Uspc` implementation over it.
//!
//! Request handlers do validation and bookkeeping only; candle work (building learners,
//! inference) runs on the blocking pool or the learner threads, never on a tokio worker.

pub mod ingest;
pub mod learner;
pub mod plan;
pub mod run;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use tokio::runtime::Handle;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use uspc_core::agent::Agent;
use uspc_core::config::{Algorithm, Config};
use uspc_core::replay::{ReplayBuffer, ReplayDims};
use uspc_core::rng::{fill_uniform_box, rng_for};

use self::learner::{CheckpointPolicy, Control, LearnerThread};
use self::plan::{status_to_proto, EnvSpecJson, RunPlan};
use self::run::{EpisodeStats, RunData, RunShared};
use crate::proto;
use crate::store::{CheckpointMeta, NewRun, RunRow, RunStatus, Store, StoreError};

/// Most observations one `Act` call may carry.
pub const MAX_ACT_ROWS: usize = 1 << 16;
/// Most scored actions one `ScoreAction` call may carry.
pub const MAX_SCORE_ROWS: usize = 1 << 20;
/// How long a run command (pause, checkpoint, stop) may wait for its learner.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(120);
/// Exploration streams of `Act` start here, clear of the learner's own streams.
const ACT_STREAM_BASE: u64 = 1 << 32;

/// Settings of the service (the server's flags).
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// Where replay files are written.
    pub data_dir: PathBuf,
    /// Checkpoint cadence.
    pub checkpoints: CheckpointPolicy,
    /// Largest estimated memory of one run.
    pub max_run_bytes: u64,
}

fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound(m) => Status::not_found(m),
        StoreError::AlreadyExists(m) => Status::already_exists(m),
        StoreError::Invalid(m) => Status::invalid_argument(m),
        other => {
            tracing::error!(error = %other, "store failure");
            Status::internal(format!("store: {other}"))
        }
    }
}

fn core_status(e: uspc_core::Error) -> Status {
    match e {
        uspc_core::Error::Input(m) | uspc_core::Error::Config(m) => Status::invalid_argument(m),
        other => Status::internal(other.to_string()),
    }
}

/// A run this server holds in memory.
pub struct LoadedRun {
    /// State shared with the learner.
    pub shared: Arc<RunShared>,
    control: Mutex<std::sync::mpsc::Sender<Control>>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl LoadedRun {
    async fn command<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<T>) -> Control,
    ) -> Result<T, Status> {
        let (tx, rx) = oneshot::channel();
        let sent = self
            .control
            .lock()
            .map_err(|_| Status::internal("run control poisoned"))?
            .send(make(tx));
        if sent.is_err() {
            return Err(Status::failed_precondition(format!(
                "run {:?} has no learner any more (status {})",
                self.shared.plan.name,
                self.shared.status().as_str()
            )));
        }
        self.shared.wake_all();
        match tokio::time::timeout(COMMAND_TIMEOUT, rx).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(Status::internal("the learner ended before answering")),
            Err(_) => Err(Status::deadline_exceeded(
                "the learner did not answer in time",
            )),
        }
    }
}

/// Every run the server holds, and how to create, load and end them.
pub struct Registry {
    store: Store,
    cfg: ServiceConfig,
    runs: RwLock<HashMap<String, Arc<LoadedRun>>>,
    rt: Handle,
    shutdown: watch::Receiver<bool>,
    /// Serialises creation, so the in-memory map and the store agree on names.
    creating: tokio::sync::Mutex<()>,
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
        }
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The live run called `name`.
    pub fn loaded(&self, name: &str) -> Option<Arc<LoadedRun>> {
        self.runs.read().ok()?.get(name).cloned()
    }

    fn loaded_or_status(&self, name: &str) -> Result<Arc<LoadedRun>, Status> {
        self.loaded(name).ok_or_else(|| {
            Status::failed_precondition(format!(
                "run {name:?} is not loaded on this server (it failed before the server \
                 started)"
            ))
        })
    }

    async fn require_loaded(&self, name: &str) -> Result<Arc<LoadedRun>, Status> {
        if let Some(r) = self.loaded(name) {
            return Ok(r);
        }
        // Tell an unknown run apart from one that exists but is not held here.
        let row = self
            .store
            .get_run_by_name(name)
            .await
            .map_err(store_status)?;
        // A run that ended before this server started still answers queries: its final
        // policy and critics are loaded on first use, without the replay buffer.
        if row.status == RunStatus::Stopped {
            let _guard = self.creating.lock().await;
            if self.loaded(name).is_none() {
                self.load_inner(&row, true).await?;
            }
        }
        self.loaded_or_status(name)
    }

    fn insert(&self, run: Arc<LoadedRun>) -> Result<(), Status> {
        self.runs
            .write()
            .map_err(|_| Status::internal("registry poisoned"))?
            .insert(run.shared.plan.name.clone(), run);
        Ok(())
    }

    fn start(
        &self,
        id: i64,
        plan: RunPlan,
        agent: Agent,
        data: RunData,
        status: RunStatus,
    ) -> Result<Arc<LoadedRun>, Status> {
        let snapshot = agent.inference_snapshot().map_err(core_status)?;
        let shared = Arc::new(RunShared::new(
            id,
            plan,
            data,
            snapshot,
            status,
            agent.updates(),
        ));
        shared.live().lambdas = agent.lambdas();
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = LearnerThread {
            run: shared.clone(),
            agent,
            store: self.store.clone(),
            rt: self.rt.clone(),
            data_dir: self.cfg.data_dir.clone(),
            checkpoints: self.cfg.checkpoints,
            control: rx,
        }
        .spawn()
        .map_err(|e| Status::internal(format!("starting the learner thread: {e}")))?;
        let run = Arc::new(LoadedRun {
            shared,
            control: Mutex::new(tx),
            thread: Mutex::new(Some(thread)),
        });
        self.insert(run.clone())?;
        Ok(run)
    }

    /// Creates (or, with `get_if_exists`, finds) a run.
    pub async fn create_run(&self, req: proto::CreateRunRequest) -> Result<proto::Run, Status> {
        let plan = plan::plan_run(&req, self.cfg.max_run_bytes)?;
        let _guard = self.creating.lock().await;
        match self.store.get_run_by_name(&plan.name).await {
            Ok(row) if req.get_if_exists => return self.run_message(row).await,
            Ok(_) => {
                return Err(Status::already_exists(format!(
                    "a run named {:?} exists already",
                    plan.name
                )))
            }
            Err(StoreError::NotFound(_)) => {}
            Err(e) => return Err(store_status(e)),
        }
        let built = plan.clone();
        let (agent, buffer) = tokio::task::spawn_blocking(move || {
            let agent = Agent::new(built.algorithm, built.config.clone(), built.spec.clone())?;
            let buffer = new_buffer(&built)?;
            Ok::<_, uspc_core::Error>((agent, buffer))
        })
        .await
        .map_err(|e| Status::internal(format!("building the learner: {e}")))?
        .map_err(core_status)?;
        let row = self
            .store
            .create_run(NewRun {
                name: plan.name.clone(),
                algorithm: plan.algorithm.name().to_string(),
                env_spec: serde_json::to_value(&plan.env)
                    .map_err(|e| Status::internal(e.to_string()))?,
                config: serde_json::to_value(&plan.config)
                    .map_err(|e| Status::internal(e.to_string()))?,
                seed: plan.config.seed,
            })
            .await
            .map_err(store_status)?;
        let data = fresh_data(buffer, &plan, EpisodeStats::default(), 0);
        self.start(row.id, plan, agent, data, RunStatus::Running)?;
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
                    tracing::error!(run = %row.name, error = %e.message(), "could not resume run");
                    self.store.set_status(row.id, RunStatus::Failed).await?;
                }
            }
        }
        Ok(n)
    }

    async fn load(&self, row: &RunRow) -> Result<(), Status> {
        self.load_inner(row, false).await
    }

    /// Loads a stored run from its latest checkpoint; `serve_only` skips the replay buffer
    /// (a one-slot one stands in), for finished runs that only answer queries.
    async fn load_inner(&self, row: &RunRow, serve_only: bool) -> Result<(), Status> {
        let env: EnvSpecJson = serde_json::from_value(row.env_spec.clone())
            .map_err(|e| Status::internal(format!("stored env spec: {e}")))?;
        let config: Config = serde_json::from_value(row.config.clone())
            .map_err(|e| Status::internal(format!("stored config: {e}")))?;
        let algorithm = Algorithm::from_name(&row.algorithm).map_err(core_status)?;
        let plan = plan::plan_from_parts(row.name.clone(), algorithm, env, config, u64::MAX)?;
        let ckpt = self
            .store
            .latest_checkpoint(row.id)
            .await
            .map_err(store_status)?;
        let built = plan.clone();
        let (agent, buffer, ckpt_steps) = tokio::task::spawn_blocking(move || {
            let Some(ckpt) = ckpt else {
                let agent =
                    Agent::new(built.algorithm, built.config.clone(), built.spec.clone())?;
                return Ok::<_, uspc_core::Error>((agent, new_buffer(&built)?, 0));
            };
            let agent = Agent::from_checkpoint(&ckpt.learner)?;
            if serve_only {
                let mut tiny = built.clone();
                tiny.config.train.buffer_capacity = 1;
                return Ok((agent, new_buffer(&tiny)?, ckpt.meta.env_step));
            }
            let buffer = match ckpt.meta.replay_path.as_deref().map(std::fs::read) {
                Some(Ok(bytes)) => ReplayBuffer::from_safetensors(&bytes)?,
                Some(Err(e)) => {
                    tracing::warn!(run = %built.name, error = %e, "replay file unreadable; starting with an empty buffer");
                    new_buffer(&built)?
                }
                None => new_buffer(&built)?,
            };
            Ok((agent, buffer, ckpt.meta.env_step))
        })
        .await
        .map_err(|e| Status::internal(format!("loading the learner: {e}")))?
        .map_err(core_status)?;
        let stats = self.stored_stats(row, &plan).await?;
        // Counters never go backwards: the stored count can be ahead of the checkpoint.
        let env_steps = row.env_steps.max(ckpt_steps);
        let data = fresh_data(buffer, &plan, stats, env_steps);
        self.start(row.id, plan, agent, data, row.status)?;
        tracing::info!(run = %row.name, env_steps, "resumed run");
        Ok(())
    }

    async fn stored_stats(&self, row: &RunRow, plan: &RunPlan) -> Result<EpisodeStats, Status> {
        let s = &self.store;
        let rate = |r: Option<f64>, n: u64| (r.unwrap_or(0.0) * n as f64).round() as u64;
        let train_rate = s
            .violation_rate(row.id, false)
            .await
            .map_err(store_status)?;
        let eval_rate = s.violation_rate(row.id, true).await.map_err(store_status)?;
        let window = plan.config.train.eval_episodes.max(1) as usize;
        let recent = |eps: Vec<crate::store::EpisodeRow>| -> VecDeque<(f64, f64)> {
            eps.iter()
                .rev()
                .map(|e| (e.reward, e.costs.iter().sum()))
                .collect()
        };
        Ok(EpisodeStats {
            train: row.episodes,
            train_violated: rate(train_rate, row.episodes),
            eval: row.eval_episodes,
            eval_violated: rate(eval_rate, row.eval_episodes),
            recent_train: recent(
                s.episodes(row.id, 10, Some(false))
                    .await
                    .map_err(store_status)?,
            ),
            recent_eval: recent(
                s.episodes(row.id, window as u32, Some(true))
                    .await
                    .map_err(store_status)?,
            ),
            eval_window: window,
        })
    }

    /// Checkpoints every live run and ends its learner thread (server shutdown).
    pub async fn shutdown_all(&self) {
        let runs: Vec<Arc<LoadedRun>> = match self.runs.read() {
            Ok(m) => m.values().cloned().collect(),
            Err(_) => return,
        };
        for run in runs {
            if let Err(e) = run.command(Control::Shutdown).await {
                tracing::debug!(run = %run.shared.plan.name, error = %e.message(), "shutdown");
            }
            let thread = run.thread.lock().ok().and_then(|mut t| t.take());
            if let Some(t) = thread {
                let _ = tokio::task::spawn_blocking(move || t.join()).await;
            }
        }
    }

    /// The wire message for a stored run, with live numbers when it is loaded.
    pub async fn run_message(&self, row: RunRow) -> Result<proto::Run, Status> {
        let env = serde_json::from_value::<EnvSpecJson>(row.env_spec.clone())
            .map(|e| e.to_proto())
            .ok();
        let config_toml = serde_json::from_value::<Config>(row.config.clone())
            .ok()
            .and_then(|c| toml::to_string(&c).ok())
            .unwrap_or_default();
        let mut m = proto::Run {
            id: row.id,
            name: row.name.clone(),
            algorithm: row.algorithm.clone(),
            env,
            config_toml,
            seed: row.seed,
            status: status_to_proto(row.status) as i32,
            loaded: false,
            env_steps: row.env_steps,
            updates: row.updates,
            episodes: row.episodes,
            eval_episodes: row.eval_episodes,
            created_ms: row.created_ms,
            last_checkpoint_ms: row.last_checkpoint_ms,
            ..Default::default()
        };
        if let Some(run) = self.loaded(&row.name) {
            let r = &run.shared;
            let d = r.data();
            m.loaded = true;
            m.status = status_to_proto(r.status()) as i32;
            m.env_steps = d.env_steps.max(row.env_steps);
            m.updates = r.updates.load(Ordering::Acquire).max(row.updates);
            m.episodes = d.stats.train.max(row.episodes);
            m.eval_episodes = d.stats.eval.max(row.eval_episodes);
            m.violation_rate = d.stats.violation_rate(false);
            m.eval_violation_rate = d.stats.violation_rate(true);
            if let Some((rw, c)) = d.stats.recent_means(false) {
                m.mean_reward_last10 = rw;
                m.mean_cost_last10 = c;
            }
            m.replay_size = d.buffer.len() as u64;
            drop(d);
            let live = r.live();
            m.lambdas = live.lambdas.clone();
            m.last_checkpoint_ms = live.last_checkpoint_ms.or(row.last_checkpoint_ms);
            m.error = r.error().unwrap_or_default();
        } else {
            let s = &self.store;
            m.violation_rate = s
                .violation_rate(row.id, false)
                .await
                .map_err(store_status)?
                .unwrap_or(0.0);
            m.eval_violation_rate = s
                .violation_rate(row.id, true)
                .await
                .map_err(store_status)?
                .unwrap_or(0.0);
            if let Some(sum) = s
                .last_episodes_summary(row.id, 10, false)
                .await
                .map_err(store_status)?
            {
                m.mean_reward_last10 = sum.mean_reward;
                m.mean_cost_last10 = sum.mean_cost_total;
            }
        }
        Ok(m)
    }

    async fn run_by_name(&self, name: &str) -> Result<proto::Run, Status> {
        let row = self
            .store
            .get_run_by_name(name)
            .await
            .map_err(store_status)?;
        self.run_message(row).await
    }
}

fn new_buffer(plan: &RunPlan) -> uspc_core::Result<ReplayBuffer> {
    let dims = ReplayDims {
        obs_dim: plan.spec.obs_dim,
        act_dim: plan.spec.act_dim(),
        num_costs: plan.spec.num_costs,
    };
    // The buffer's own stream, as the in-process trainer derives it.
    ReplayBuffer::new(
        dims,
        plan.config.train.buffer_capacity,
        plan.config.seed ^ 4,
    )
}

fn fresh_data(
    buffer: ReplayBuffer,
    plan: &RunPlan,
    mut stats: EpisodeStats,
    env_steps: u64,
) -> RunData {
    stats.eval_window = plan.config.train.eval_episodes.max(1) as usize;
    RunData {
        buffer,
        env_steps,
        open: HashMap::new(),
        next_stream: 0,
        pending_costs: Vec::new(),
        stats,
    }
}

fn checkpoint_info(m: &CheckpointMeta) -> proto::CheckpointInfo {
    proto::CheckpointInfo {
        id: m.id,
        update_step: m.update_step,
        env_step: m.env_step,
        created_ms: m.created_ms,
        bytes: m.bytes,
        replay_path: m.replay_path.clone().unwrap_or_default(),
    }
}

fn check_obs(obs: &[f32], od: usize, max_rows: usize) -> Result<usize, Status> {
    if obs.is_empty() || obs.len() % od != 0 {
        return Err(Status::invalid_argument(format!(
            "obs has {} values, expected a non-zero multiple of obs_dim {od}",
            obs.len()
        )));
    }
    let n = obs.len() / od;
    if n > max_rows {
        return Err(Status::resource_exhausted(format!(
            "{n} observations in one call, at most {max_rows}"
        )));
    }
    if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
        return Err(Status::invalid_argument(format!(
            "obs[{i}] is not finite ({})",
            obs[i]
        )));
    }
    Ok(n)
}

/// The `uspc.v1.Uspc` service.
#[derive(Clone)]
pub struct UspcService {
    reg: Arc<Registry>,
}

impl UspcService {
    /// Serves `reg`.
    pub fn new(reg: Arc<Registry>) -> Self {
        Self { reg }
    }

    fn shutting_down(&self) -> bool {
        *self.reg.shutdown.borrow()
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// Maps tonic's "message too large" decode error to the status gRPC specifies for it.
fn decode_status(s: Status) -> Status {
    if s.code() == tonic::Code::OutOfRange && s.message().contains("message length too large") {
        Status::resource_exhausted(s.message().to_string())
    } else {
        s
    }
}

#[tonic::async_trait]
impl proto::uspc_server::Uspc for UspcService {
    async fn create_run(
        &self,
        req: Request<proto::CreateRunRequest>,
    ) -> Result<Response<proto::Run>, Status> {
        if self.shutting_down() {
            return Err(Status::unavailable("server is shutting down"));
        }
        Ok(Response::new(self.reg.create_run(req.into_inner()).await?))
    }

    async fn get_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        Ok(Response::new(
            self.reg.run_by_name(&req.get_ref().run).await?,
        ))
    }

    async fn list_runs(
        &self,
        _req: Request<proto::ListRunsRequest>,
    ) -> Result<Response<proto::ListRunsResponse>, Status> {
        let rows = self.reg.store.list_runs().await.map_err(store_status)?;
        let mut runs = Vec::with_capacity(rows.len());
        for row in rows {
            runs.push(self.reg.run_message(row).await?);
        }
        Ok(Response::new(proto::ListRunsResponse { runs }))
    }

    async fn pause_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        let name = &req.get_ref().run;
        let run = self.reg.require_loaded(name).await?;
        match run.shared.status() {
            RunStatus::Running => run.command(Control::Pause).await?,
            RunStatus::Paused => {}
            s => {
                return Err(Status::failed_precondition(format!(
                    "run {name:?} is {} and cannot be paused",
                    s.as_str()
                )))
            }
        }
        Ok(Response::new(self.reg.run_by_name(name).await?))
    }

    async fn resume_run(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::Run>, Status> {
        let name = &req.get_ref().run;
        let run = self.reg.require_loaded(name).await?;
        match run.shared.status() {
            RunStatus::Paused => run.command(Control::Resume).await?,
            RunStatus::Running => {}
            s => {
                return Err(Status::failed_precondition(format!(
                    "run {name:?} is {} and cannot be resumed",
                    s.as_str()
                )))
            }
        }
        Ok(Response::new(self.reg.run_by_name(name).await?))
    }

    async fn stop_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        let name = &req.get_ref().run;
        let run = self.reg.require_loaded(name).await?;
        if matches!(run.shared.status(), RunStatus::Running | RunStatus::Paused) {
            run.command(Control::Stop)
                .await?
                .map_err(|e| Status::internal(format!("stopping: {e}")))?;
        }
        Ok(Response::new(self.reg.run_by_name(name).await?))
    }

    async fn checkpoint(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::CheckpointInfo>, Status> {
        let run = self.reg.require_loaded(&req.get_ref().run).await?;
        let meta = run
            .command(Control::Checkpoint)
            .await?
            .map_err(|e| Status::internal(format!("checkpoint: {e}")))?;
        Ok(Response::new(checkpoint_info(&meta)))
    }

    async fn list_checkpoints(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::ListCheckpointsResponse>, Status> {
        let row = self
            .reg
            .store
            .get_run_by_name(&req.get_ref().run)
            .await
            .map_err(store_status)?;
        let metas = self
            .reg
            .store
            .list_checkpoints(row.id)
            .await
            .map_err(store_status)?;
        Ok(Response::new(proto::ListCheckpointsResponse {
            checkpoints: metas.iter().map(checkpoint_info).collect(),
        }))
    }

    type StreamTransitionsStream = BoxStream<proto::TransitionAck>;

    async fn stream_transitions(
        &self,
        req: Request<Streaming<proto::TransitionBatch>>,
    ) -> Result<Response<Self::StreamTransitionsStream>, Status> {
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(8);
        let reg = self.reg.clone();
        tokio::spawn(async move {
            if let Err(status) = ingest_loop(&reg, &mut inbound, &tx).await {
                let _ = tx.send(Err(status)).await;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn act(
        &self,
        req: Request<proto::ActRequest>,
    ) -> Result<Response<proto::ActResponse>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let n = check_obs(&req.obs, run.plan.spec.obs_dim, MAX_ACT_ROWS)?;
        let warmup = req.explore && run.data().env_steps < run.plan.config.train.start_steps;
        let stream = ACT_STREAM_BASE + run.act_requests.fetch_add(1, Ordering::Relaxed);
        let resp = tokio::task::spawn_blocking(move || {
            let snap = run.snapshot.load_full();
            let spec = &run.plan.spec;
            let mut out = vec![0f32; n * spec.act_dim()];
            let mut rng = rng_for(run.plan.config.seed, stream);
            if warmup {
                fill_uniform_box(&mut rng, &spec.act_low, &spec.act_high, &mut out);
            } else if req.explore {
                let sigma = run.plan.config.td3.exploration_noise as f32;
                snap.policy.explore(&req.obs, sigma, &mut rng, &mut out)?;
            } else {
                snap.policy.act(&req.obs, &mut out)?;
            }
            Ok::<_, uspc_core::Error>(proto::ActResponse {
                actions: out,
                model_version: snap.version,
            })
        })
        .await
        .map_err(|e| Status::internal(format!("act: {e}")))?
        .map_err(core_status)?;
        Ok(Response::new(resp))
    }

    async fn score_action(
        &self,
        req: Request<proto::ScoreRequest>,
    ) -> Result<Response<proto::ScoreResponse>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let spec = &run.plan.spec;
        let (od, ad) = (spec.obs_dim, spec.act_dim());
        let n = check_obs(&req.obs, od, MAX_SCORE_ROWS)?;
        let k = req.actions_per_obs.max(1) as usize;
        if n.saturating_mul(k) > MAX_SCORE_ROWS {
            return Err(Status::resource_exhausted(format!(
                "{} actions in one call, at most {MAX_SCORE_ROWS}",
                n.saturating_mul(k)
            )));
        }
        if req.actions.len() != n * k * ad {
            return Err(Status::invalid_argument(format!(
                "actions has {} values, expected {n} observations x {k} actions x act_dim {ad}",
                req.actions.len()
            )));
        }
        for (i, a) in req.actions.iter().enumerate() {
            let j = i % ad;
            let (l, h) = (spec.act_low[j], spec.act_high[j]);
            if !a.is_finite() || *a < l || *a > h {
                return Err(Status::invalid_argument(format!(
                    "actions[{i}] = {a} is not a finite value inside [{l}, {h}]"
                )));
            }
        }
        let resp = tokio::task::spawn_blocking(move || {
            let snap = run.snapshot.load_full();
            let scores = snap.score(&req.obs, &req.actions, k)?;
            let rows = n * k;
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
                    let surrogate = match h.kind {
                        uspc_core::config::SurrogateKind::Critic => proto::Surrogate::Critic,
                        uspc_core::config::SurrogateKind::Ucb => proto::Surrogate::Ucb,
                        uspc_core::config::SurrogateKind::Ssn => proto::Surrogate::Ssn,
                    };
                    proto::ConstraintScores {
                        surrogate: surrogate as i32,
                        ssn: s.ssn.unwrap_or_default(),
                        ucb: s.ucb,
                        mean: s.mean,
                        std: if h.members.len() == 1 {
                            vec![0.0; rows]
                        } else {
                            s.std
                        },
                        threshold: s.threshold_q,
                        safe,
                    }
                })
                .collect();
            Ok::<_, uspc_core::Error>(proto::ScoreResponse {
                constraints,
                safe: all_safe,
                model_version: snap.version,
            })
        })
        .await
        .map_err(|e| Status::internal(format!("score: {e}")))?
        .map_err(core_status)?;
        Ok(Response::new(resp))
    }

    type WatchRunStream = BoxStream<proto::Progress>;

    async fn watch_run(
        &self,
        req: Request<proto::WatchRunRequest>,
    ) -> Result<Response<Self::WatchRunStream>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let every = Duration::from_millis(match req.interval_ms {
            0 => 1000,
            ms => u64::from(ms.max(50)),
        });
        let (tx, rx) = mpsc::channel(4);
        let mut shutdown = self.reg.shutdown.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = shutdown.changed() => return,
                }
                let p = progress(&run);
                let ended = !matches!(run.status(), RunStatus::Running | RunStatus::Paused);
                if tx.send(Ok(p)).await.is_err() || ended {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

/// A run's progress now.
pub fn progress(run: &RunShared) -> proto::Progress {
    let d = run.data();
    let mut p = proto::Progress {
        run: run.plan.name.clone(),
        status: status_to_proto(run.status()) as i32,
        env_steps: d.env_steps,
        updates: run.updates.load(Ordering::Acquire),
        episodes: d.stats.train,
        eval_episodes: d.stats.eval,
        violation_rate: d.stats.violation_rate(false),
        eval_violation_rate: d.stats.violation_rate(true),
        replay_size: d.buffer.len() as u64,
        ..Default::default()
    };
    if let Some((r, c)) = d.stats.recent_means(false) {
        p.mean_reward_last10 = r;
        p.mean_cost_last10 = c;
    }
    if let Some((r, c)) = d.stats.recent_means(true) {
        p.eval_mean_reward = Some(r);
        p.eval_mean_cost = Some(c);
    }
    drop(d);
    let live = run.live();
    p.lambdas = live.lambdas.clone();
    p.env_steps_per_sec = live.env_steps_per_sec;
    p.updates_per_sec = live.updates_per_sec;
    if let Some(s) = &live.last {
        p.reward_loss = s.reward_loss;
        p.actor_loss = s.actor_loss.unwrap_or(0.0);
        p.cost_loss = s.heads.iter().map(|h| h.critic_loss).collect();
        p.ssn_loss = s.heads.iter().map(|h| h.ssn_loss).collect();
        p.mean_s = s.heads.iter().map(|h| h.mean_s).collect();
    }
    p
}

/// Waits until the rate limiter admits more transitions for `run` (or its status changes).
async fn wait_for_room(
    run: &RunShared,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<(), Status> {
    loop {
        if *shutdown.borrow() {
            return Err(Status::unavailable("server is shutting down"));
        }
        if run.status() != RunStatus::Running || run.insert_allowed() {
            return Ok(());
        }
        tokio::select! {
            _ = run.progress.notified() => {}
            // Notifications only reach registered waiters; the poll bounds any missed one.
            _ = tokio::time::sleep(Duration::from_millis(20)) => {}
            _ = shutdown.changed() => {}
        }
    }
}

async fn ingest_loop(
    reg: &Registry,
    inbound: &mut Streaming<proto::TransitionBatch>,
    tx: &mpsc::Sender<Result<proto::TransitionAck, Status>>,
) -> Result<(), Status> {
    let mut shutdown = reg.shutdown.clone();
    let mut bound: Option<Arc<RunShared>> = None;
    loop {
        if let Some(run) = &bound {
            wait_for_room(run, &mut shutdown).await?;
        }
        let msg = tokio::select! {
            m = inbound.message() => m.map_err(decode_status)?,
            _ = shutdown.changed() => return Err(Status::unavailable("server is shutting down")),
        };
        let Some(batch) = msg else {
            return Ok(());
        };
        let run = match &bound {
            Some(r) if r.plan.name == batch.run => r.clone(),
            Some(r) => {
                return Err(Status::invalid_argument(format!(
                    "this stream carries run {:?}; batch names {:?}",
                    r.plan.name, batch.run
                )))
            }
            None => reg.require_loaded(&batch.run).await?.shared.clone(),
        };
        // Evaluation episodes are only accounted, never learned from, so a paused or
        // finished run still takes them (the final policy's evaluation round).
        let trains = batch.eval.is_empty() || batch.eval.iter().any(|e| !e);
        match run.status() {
            RunStatus::Running => {}
            _ if !trains => {}
            s => {
                return Err(Status::failed_precondition(format!(
                    "run {:?} is {} and takes no training transitions",
                    run.plan.name,
                    s.as_str()
                )))
            }
        }
        if trains && run.budget_reached(run.data().env_steps) {
            return Err(Status::failed_precondition(format!(
                "run {:?} has collected its {} steps",
                run.plan.name, run.plan.config.train.steps
            )));
        }
        let r = run.clone();
        let applied = tokio::task::spawn_blocking(move || ingest::apply(&r, &batch))
            .await
            .map_err(|e| Status::internal(format!("ingest: {e}")))??;
        if !applied.finished.is_empty() {
            reg.store
                .record_episodes(run.id, &applied.finished)
                .await
                .map_err(store_status)?;
        }
        let ack = proto::TransitionAck {
            accepted: applied.accepted,
            episodes_finished: applied.finished.len() as u64,
            env_steps: applied.env_steps,
            updates: run.updates.load(Ordering::Acquire),
            done: run.budget_reached(applied.env_steps),
        };
        if tx.send(Ok(ack)).await.is_err() {
            return Ok(());
        }
        bound = Some(run);
    }
}
