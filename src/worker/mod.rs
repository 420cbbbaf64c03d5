//! `uspc worker`: drives built-in environments as an external gRPC client of the service,
//! exactly as a worker in another language would. Several environments step together with
//! one batched `Act` per step; their transitions go out as one batch on a bidirectional
//! `StreamTransitions` call, and the next step waits for that batch's ack (so the server's
//! back-pressure paces the worker). Every `eval_every` steps a round of deterministic
//! evaluation episodes runs on separate environment instances. Lost connections are retried
//! with exponential back-off; a paused run is waited out.
//!
//! `client.rs` connects, `stream.rs` sends batches, `session.rs` runs the training loop of
//! one connection, `eval.rs` the evaluation rounds, `replay.rs` records their episodes and
//! uploads the ones each round keeps (`PutReplay`), `shield.rs` filters actions through
//! `FilterAction` when a shield is on.

mod client;
mod eval;
mod replay;
mod session;
mod shield;
mod stream;

use std::path::PathBuf;
use std::time::Duration;

use tokio::sync::watch;
use tonic::{Code, Status};
use uspc_core::env::make;

pub use self::client::{connect, connect_with_ca, env_spec, Bearer, Client};
use self::session::{session, Outcome};
pub use self::shield::{ShieldMode, ShieldOptions};
use uspc_server::proto;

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
    /// The CA file (`--tls-ca`) is unusable; retrying cannot fix it. Boxed: the paths it
    /// names would make every `Result` of the worker (and of what wraps it) large.
    #[error("tls: {0}")]
    Tls(Box<uspc_server::tls::TlsError>),
    /// The server's TLS certificate is not one this client trusts (another CA, expired, for
    /// another name): a configuration error, reported rather than retried on a first connect.
    #[error("the server's TLS certificate is not trusted: {0}")]
    Certificate(String),
}

impl From<uspc_server::tls::TlsError> for WorkerError {
    fn from(e: uspc_server::tls::TlsError) -> Self {
        WorkerError::Tls(Box::new(e))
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
    /// The preset under those overrides (see `CreateRunRequest.preset`; empty for auto).
    pub preset: String,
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
    /// CA certificate (PEM) the server's certificate must chain to; none: the system's roots
    /// for `https://`.
    pub tls_ca: Option<PathBuf>,
    /// Filter actions through `FilterAction` (which episodes, and paired evaluation).
    pub shield: ShieldOptions,
}

/// A worker id no earlier process used: `PREFIX-PID-RANDOM`. A worker id names one sequence of
/// batches (the server keeps its last `seq`), so a new process, which starts at `seq` 1, needs a
/// new id; a restarted one would otherwise be refused as a reused id.
pub fn fresh_worker_id(prefix: &str) -> String {
    format!(
        "{prefix}-{}-{:016x}",
        std::process::id(),
        rand::random::<u64>()
    )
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

pub(super) fn is_connection_loss(s: &Status) -> bool {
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
    let outbox = stream::SharedOutbox::default();
    let mut connected = false;
    loop {
        if *cancel.borrow() {
            return Ok(report);
        }
        let attempt = open_run(&opts, &spec).await;
        let Some((mut client, run)) =
            retry_or_fail(attempt, connected, &mut report, &mut backoff, &mut cancel).await?
        else {
            continue;
        };
        backoff = Duration::from_millis(100);
        connected = true;
        match session(
            &opts,
            &mut client,
            &run,
            &mut report,
            &mut episode_counter,
            &mut cancel,
            &outbox,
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

/// Connects and creates the run, or gets it if it exists (every worker of a run asks).
async fn open_run(
    opts: &WorkerOptions,
    spec: &proto::EnvSpec,
) -> Result<(Client, proto::Run), WorkerError> {
    let mut client =
        connect_with_ca(&opts.server, opts.token.as_deref(), opts.tls_ca.as_deref()).await?;
    let run = client
        .create_run(proto::CreateRunRequest {
            name: opts.run.clone(),
            algorithm: opts.algorithm.clone(),
            env: Some(spec.clone()),
            config_toml: opts.config_toml.clone(),
            seed: Some(opts.seed),
            get_if_exists: true,
            preset: opts.preset.clone(),
        })
        .await?
        .into_inner();
    Ok((client, run))
}

/// The connection of a successful attempt; for a failure retrying may fix (server
/// unreachable or gone, a refused certificate once connected), backs off, counts a reconnect
/// and gives `None`; any other failure ends the worker.
async fn retry_or_fail(
    attempt: Result<(Client, proto::Run), WorkerError>,
    connected: bool,
    report: &mut WorkerReport,
    backoff: &mut Duration,
    cancel: &mut watch::Receiver<bool>,
) -> Result<Option<(Client, proto::Run)>, WorkerError> {
    match attempt {
        Ok(x) => return Ok(Some(x)),
        Err(WorkerError::Connect(e)) => {
            tracing::warn!(error = %e, "server unreachable; retrying");
        }
        // Once connected, a refused certificate is more likely a server mid-rotation than a
        // wrong --tls-ca: keep trying, loudly.
        Err(WorkerError::Certificate(e)) if connected => {
            tracing::warn!(error = %e, "server certificate refused; retrying");
        }
        Err(WorkerError::Rpc(s)) if is_connection_loss(&s) => {}
        Err(e) => return Err(e),
    }
    sleep_or_cancel(backoff, cancel).await;
    report.reconnects += 1;
    Ok(None)
}

async fn sleep_or_cancel(backoff: &mut Duration, cancel: &mut watch::Receiver<bool>) {
    tokio::select! {
        _ = tokio::time::sleep(*backoff) => {}
        _ = cancel.changed() => {}
    }
    *backoff = (*backoff * 2).min(MAX_BACKOFF);
}
