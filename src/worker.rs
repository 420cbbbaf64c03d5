//! `uspc worker`: drives built-in environments as an external gRPC client of the service,
//! exactly as a worker in another language would. Several environments step together with
//! one batched `Act` per step; their transitions go out as one batch on a bidirectional
//! `StreamTransitions` call, and the next step waits for that batch's ack (so the server's
//! back-pressure paces the worker). Every `eval_every` steps a round of deterministic
//! evaluation episodes runs on separate environment instances. Lost connections are retried
//! with exponential back-off; a paused run is waited out.

use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status, Streaming};
use uspc_core::config::Config;
use uspc_core::env::{make, Env};

use crate::proto;
use crate::proto::uspc_client::UspcClient;

/// Longest wait between reconnection attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(5);

/// What can end a worker with an error.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The server refused a call for a reason retrying cannot fix.
    #[error("server: {0}")]
    Rpc(#[from] Status),
    /// The server address is malformed or could not be reached in time.
    #[error("connection: {0}")]
    Connect(String),
    /// An environment or the run's config misbehaved.
    #[error("{0}")]
    Core(#[from] uspc_core::Error),
}

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl Bearer {
    /// From an optional token; an unusable token is an error.
    pub fn new(token: Option<&str>) -> Result<Self, WorkerError> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| WorkerError::Connect("token is not valid header text".into()))
            })
            .transpose()
            .map(Bearer)
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A client of the service with the optional token attached.
pub type Client = UspcClient<InterceptedService<Channel, Bearer>>;

/// Connects to `url` (e.g. `http://127.0.0.1:50051`).
pub async fn connect(url: &str, token: Option<&str>) -> Result<Client, WorkerError> {
    let channel = Endpoint::from_shared(url.to_string())
        .map_err(|e| WorkerError::Connect(format!("{url}: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(8 << 20))
        .initial_connection_window_size(Some(32 << 20))
        .connect()
        .await
        .map_err(|e| WorkerError::Connect(format!("{url}: {e}")))?;
    Ok(UspcClient::with_interceptor(channel, Bearer::new(token)?)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20))
}

/// The wire spec of a built-in environment.
pub fn env_spec(env: &dyn Env) -> proto::EnvSpec {
    let s = env.spec();
    proto::EnvSpec {
        name: s.name.clone(),
        obs_dim: s.obs_dim as u32,
        act_low: s.act_low.clone(),
        act_high: s.act_high.clone(),
        num_costs: s.num_costs as u32,
        cost_limits: s.cost_limits.clone(),
        episode_len: s.max_episode_steps as u32,
    }
}

/// Settings of one worker.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Server URL.
    pub server: String,
    /// Run name (created if missing).
    pub run: String,
    /// Built-in environment.
    pub env: String,
    /// Algorithm, if the run must be created.
    pub algorithm: String,
    /// Hyperparameter overrides (TOML), if the run must be created.
    pub config_toml: String,
    /// Seed of the run if created; also seeds this worker's environments.
    pub seed: u64,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Stop after this many training steps of this worker (the run's budget also stops it).
    pub steps: Option<u64>,
    /// Identifies this worker's episodes.
    pub worker_id: String,
    /// Distinguishes the environment seeds of several workers.
    pub worker_index: u64,
    /// Run evaluation rounds (every `train.eval_every` of the run's config).
    pub evaluate: bool,
    /// Bearer token.
    pub token: Option<String>,
}

/// What a worker did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorkerReport {
    /// Training transitions sent and accepted.
    pub steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Evaluation episodes finished.
    pub eval_episodes: u64,
    /// Reconnections after a lost server.
    pub reconnects: u64,
}

enum Outcome {
    /// The run or this worker's step limit is done.
    Done,
    /// The connection broke; reconnect.
    Lost(Status),
    /// The run is paused; try again later.
    Paused,
}

/// A bidirectional transition stream with one ack per batch.
struct Sender {
    tx: mpsc::Sender<proto::TransitionBatch>,
    acks: Streaming<proto::TransitionAck>,
}

impl Sender {
    async fn open(client: &mut Client) -> Result<Self, Status> {
        let (tx, rx) = mpsc::channel(2);
        let acks = client
            .stream_transitions(ReceiverStream::new(rx))
            .await?
            .into_inner();
        Ok(Self { tx, acks })
    }

    async fn send(
        &mut self,
        batch: proto::TransitionBatch,
    ) -> Result<proto::TransitionAck, Status> {
        if self.tx.send(batch).await.is_err() {
            // The call ended: its status says why.
            return Err(match self.acks.message().await {
                Err(s) => s,
                Ok(_) => Status::unavailable("transition stream closed"),
            });
        }
        match self.acks.message().await? {
            Some(ack) => Ok(ack),
            None => Err(Status::unavailable(
                "transition stream ended without an ack",
            )),
        }
    }
}

struct EnvSlot {
    env: Box<dyn Env>,
    obs: Vec<f32>,
    episode: u64,
}

/// Columns of a batch being built.
#[derive(Default)]
struct Columns(proto::TransitionBatch);

impl Columns {
    fn new(run: &str, worker: &str) -> Self {
        Columns(proto::TransitionBatch {
            run: run.to_string(),
            worker_id: worker.to_string(),
            ..Default::default()
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        episode: u64,
        obs: &[f32],
        act: &[f32],
        step: &uspc_core::env::Step,
        eval: bool,
    ) {
        let b = &mut self.0;
        b.episode_id.push(episode);
        b.obs.extend_from_slice(obs);
        b.action.extend_from_slice(act);
        b.reward.push(step.reward);
        b.costs.extend_from_slice(&step.costs);
        b.next_obs.extend_from_slice(&step.obs);
        b.terminated.push(step.terminated);
        b.truncated.push(step.truncated);
        b.eval.push(eval);
    }

    fn len(&self) -> usize {
        self.0.episode_id.len()
    }

    fn take(&mut self) -> proto::TransitionBatch {
        let run = self.0.run.clone();
        let worker = self.0.worker_id.clone();
        std::mem::replace(&mut self.0, Columns::new(&run, &worker).0)
    }
}

fn is_connection_loss(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled
    ) || s.message().contains("transport")
}

/// Runs a worker until its step limit, the run's budget, or `cancel` turns true.
pub async fn run_worker(
    opts: WorkerOptions,
    mut cancel: watch::Receiver<bool>,
) -> Result<WorkerReport, WorkerError> {
    let probe = make(&opts.env, 0)?;
    let spec = env_spec(probe.as_ref());
    drop(probe);
    let mut report = WorkerReport::default();
    let mut backoff = Duration::from_millis(100);
    let mut episode_counter = 0u64;
    loop {
        if *cancel.borrow() {
            return Ok(report);
        }
        let attempt = async {
            let mut client = connect(&opts.server, opts.token.as_deref()).await?;
            let run = client
                .create_run(proto::CreateRunRequest {
                    name: opts.run.clone(),
                    algorithm: opts.algorithm.clone(),
                    env: Some(spec.clone()),
                    config_toml: opts.config_toml.clone(),
                    seed: Some(opts.seed),
                    get_if_exists: true,
                })
                .await?
                .into_inner();
            Ok::<_, WorkerError>((client, run))
        };
        let (mut client, run) = match attempt.await {
            Ok(x) => x,
            Err(WorkerError::Connect(e)) => {
                tracing::warn!(error = %e, "server unreachable; retrying");
                sleep_or_cancel(&mut backoff, &mut cancel).await;
                report.reconnects += 1;
                continue;
            }
            Err(WorkerError::Rpc(s)) if is_connection_loss(&s) => {
                sleep_or_cancel(&mut backoff, &mut cancel).await;
                report.reconnects += 1;
                continue;
            }
            Err(e) => return Err(e),
        };
        backoff = Duration::from_millis(100);
        match session(
            &opts,
            &mut client,
            &run,
            &mut report,
            &mut episode_counter,
            &mut cancel,
        )
        .await
        {
            Ok(Outcome::Done) => return Ok(report),
            Ok(Outcome::Paused) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = cancel.changed() => {}
                }
            }
            Ok(Outcome::Lost(s)) => {
                tracing::warn!(status = %s.message(), "lost the server; reconnecting");
                report.reconnects += 1;
                sleep_or_cancel(&mut backoff, &mut cancel).await;
            }
            Err(e) => return Err(e),
        }
    }
}

async fn sleep_or_cancel(backoff: &mut Duration, cancel: &mut watch::Receiver<bool>) {
    tokio::select! {
        _ = tokio::time::sleep(*backoff) => {}
        _ = cancel.changed() => {}
    }
    *backoff = (*backoff * 2).min(MAX_BACKOFF);
}

/// Classifies a failed call of a session.
fn outcome_of(s: Status) -> Result<Outcome, WorkerError> {
    if is_connection_loss(&s) {
        return Ok(Outcome::Lost(s));
    }
    if s.code() == Code::FailedPrecondition {
        if s.message().contains("paused") {
            return Ok(Outcome::Paused);
        }
        // Stopped, failed or its budget collected: nothing more to do.
        return Ok(Outcome::Done);
    }
    Err(WorkerError::Rpc(s))
}

async fn session(
    opts: &WorkerOptions,
    client: &mut Client,
    run: &proto::Run,
    report: &mut WorkerReport,
    episode_counter: &mut u64,
    cancel: &mut watch::Receiver<bool>,
) -> Result<Outcome, WorkerError> {
    let cfg = Config::default().with_toml(&run.config_toml)?;
    let budget = cfg.train.steps;
    let num_envs = opts.num_envs.max(1);
    let env_seed = |i: u64| {
        opts.seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(opts.worker_index.wrapping_mul(1_000_003))
            .wrapping_add(i)
            .wrapping_add(report.reconnects << 20)
    };
    let next_episode = |counter: &mut u64| {
        *counter += 1;
        *counter
    };
    let mut envs = Vec::with_capacity(num_envs);
    for i in 0..num_envs {
        let mut env = make(&opts.env, env_seed(i as u64))?;
        let obs = env.reset();
        envs.push(EnvSlot {
            env,
            obs,
            episode: next_episode(episode_counter),
        });
    }
    let (od, ad) = (
        run.env.as_ref().map_or(0, |e| e.obs_dim as usize),
        envs[0].env.spec().act_dim(),
    );
    if od != envs[0].env.spec().obs_dim {
        return Err(WorkerError::Rpc(Status::failed_precondition(format!(
            "run {:?} expects observations of size {od}, environment {} gives {}",
            run.name,
            opts.env,
            envs[0].env.spec().obs_dim
        ))));
    }
    let mut sender = match Sender::open(client).await {
        Ok(s) => s,
        Err(s) => return outcome_of(s),
    };
    let mut env_steps_seen = run.env_steps;
    let mut next_eval = if opts.evaluate && cfg.train.eval_every > 0 {
        (env_steps_seen / cfg.train.eval_every + 1) * cfg.train.eval_every
    } else {
        u64::MAX
    };
    let mut cols = Columns::new(&run.name, &opts.worker_id);
    let mut obs_batch = Vec::with_capacity(num_envs * od);
    loop {
        if *cancel.borrow() {
            return Ok(Outcome::Done);
        }
        if opts.steps.is_some_and(|s| report.steps >= s) {
            return Ok(Outcome::Done);
        }
        if env_steps_seen >= budget {
            if env_steps_seen >= next_eval {
                // The final round evaluates the finished policy: wait for the learner to
                // do its owed updates (the run stops), then evaluate.
                if let Err(s) = wait_until_finished(client, &run.name, cancel).await {
                    return outcome_of(s);
                }
                if let Err(s) = evaluate(
                    opts,
                    client,
                    &mut sender,
                    run,
                    &cfg,
                    episode_counter,
                    report,
                )
                .await
                {
                    return outcome_of(s);
                }
            }
            return Ok(Outcome::Done);
        }
        if env_steps_seen >= next_eval {
            next_eval += cfg.train.eval_every;
            match evaluate(
                opts,
                client,
                &mut sender,
                run,
                &cfg,
                episode_counter,
                report,
            )
            .await
            {
                Ok(()) => {}
                Err(s) => return outcome_of(s),
            }
        }
        obs_batch.clear();
        for e in &envs {
            obs_batch.extend_from_slice(&e.obs);
        }
        let acts = match client
            .act(proto::ActRequest {
                run: run.name.clone(),
                obs: obs_batch.clone(),
                explore: true,
            })
            .await
        {
            Ok(r) => r.into_inner().actions,
            Err(s) => return outcome_of(s),
        };
        check_actions(&acts, num_envs * ad)?;
        // Never send more than the run's remaining budget or this worker's limit.
        let mut room = budget.saturating_sub(env_steps_seen);
        if let Some(s) = opts.steps {
            room = room.min(s - report.steps);
        }
        let active = (num_envs as u64).min(room) as usize;
        let mut finished = 0u64;
        for (i, slot) in envs.iter_mut().enumerate().take(active) {
            let a = &acts[i * ad..(i + 1) * ad];
            let step = slot.env.step(a)?;
            cols.push(slot.episode, &slot.obs, a, &step, false);
            if step.terminated || step.truncated {
                slot.obs = slot.env.reset();
                slot.episode = next_episode(episode_counter);
                finished += 1;
            } else {
                slot.obs = step.obs;
            }
        }
        if cols.len() == 0 {
            return Ok(Outcome::Done);
        }
        let sent = cols.len() as u64;
        match sender.send(cols.take()).await {
            Ok(ack) => {
                report.steps += sent;
                report.episodes += finished;
                env_steps_seen = ack.env_steps;
            }
            Err(s) => return outcome_of(s),
        }
    }
}

/// A server that answers `Act` with the wrong number of actions is refused, not trusted to
/// index by.
fn check_actions(acts: &[f32], want: usize) -> Result<(), WorkerError> {
    if acts.len() == want {
        Ok(())
    } else {
        Err(WorkerError::Rpc(Status::internal(format!(
            "Act answered {} action values, expected {want}",
            acts.len()
        ))))
    }
}

/// Polls until the run is no longer running (bounded by `cancel`).
async fn wait_until_finished(
    client: &mut Client,
    run: &str,
    cancel: &mut watch::Receiver<bool>,
) -> Result<(), Status> {
    loop {
        let r = client
            .get_run(proto::RunRef { run: run.into() })
            .await?
            .into_inner();
        if r.status != proto::RunStatus::Running as i32 || *cancel.borrow() {
            return Ok(());
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(20)) => {}
            _ = cancel.changed() => {}
        }
    }
}

/// One round of `eval_episodes` deterministic episodes, run side by side.
async fn evaluate(
    opts: &WorkerOptions,
    client: &mut Client,
    sender: &mut Sender,
    run: &proto::Run,
    cfg: &Config,
    episode_counter: &mut u64,
    report: &mut WorkerReport,
) -> Result<(), Status> {
    let n = cfg.train.eval_episodes.max(1) as usize;
    let mut slots = Vec::with_capacity(n);
    for i in 0..n {
        let seed = opts.seed ^ 0xE7A1 ^ (*episode_counter << 8) ^ i as u64;
        let mut env = make(&opts.env, seed).map_err(|e| Status::internal(e.to_string()))?;
        let obs = env.reset();
        *episode_counter += 1;
        slots.push(Some(EnvSlot {
            env,
            obs,
            episode: *episode_counter,
        }));
    }
    let mut cols = Columns::new(&run.name, &opts.worker_id);
    while slots.iter().any(Option::is_some) {
        let live: Vec<usize> = (0..n).filter(|&i| slots[i].is_some()).collect();
        let obs: Vec<f32> = live
            .iter()
            .filter_map(|&i| slots[i].as_ref())
            .flat_map(|s| s.obs.iter().copied())
            .collect();
        let acts = client
            .act(proto::ActRequest {
                run: run.name.clone(),
                obs,
                explore: false,
            })
            .await?
            .into_inner()
            .actions;
        let ad = run.env.as_ref().map_or(0, |e| e.act_low.len());
        check_actions(&acts, live.len() * ad).map_err(|e| Status::internal(e.to_string()))?;
        for (k, &i) in live.iter().enumerate() {
            let Some(slot) = slots[i].as_mut() else {
                continue;
            };
            let a = &acts[k * ad..(k + 1) * ad];
            let step = slot
                .env
                .step(a)
                .map_err(|e| Status::internal(e.to_string()))?;
            cols.push(slot.episode, &slot.obs, a, &step, true);
            if step.terminated || step.truncated {
                slots[i] = None;
                report.eval_episodes += 1;
            } else {
                slot.obs = step.obs;
            }
        }
        sender.send(cols.take()).await?;
    }
    Ok(())
}
