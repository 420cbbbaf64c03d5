//! Wiring the service into a running server: the store, the registry (resuming stored runs),
//! tonic with health, reflection and optional bearer-token auth, the HTTP side, and graceful
//! shutdown (stop accepting, end streams, checkpoint every run, close the store).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::service::Interceptor;
use tonic::{Request, Status};

use crate::proto;
use crate::service::gather::Batching;
use crate::service::learner_thread::CheckpointPolicy;
use crate::service::{Registry, ServiceConfig, UspcService};
use crate::store::{Retention, Store, StoreError};
use crate::tls::{ServerTls, TlsError, TlsFiles};

/// Checkpoints a run keeps by default: enough to step back past a bad one.
pub const DEFAULT_KEEP_CHECKPOINTS: usize = 5;

/// How long shutdown waits for open calls to finish before going on.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// Everything that can stop a server from starting.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Opening or migrating the database.
    #[error("store: {0}")]
    Store(#[from] StoreError),
    /// Binding a port or creating the data directory.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Building the reflection service.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The gRPC server failed.
    #[error("grpc: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The TLS certificate or key (`--tls-cert`, `--tls-key`) is unusable.
    #[error("tls: {0}")]
    Tls(#[from] TlsError),
}

/// Server settings (the `uspc serve` flags).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// gRPC listen address (port 0 picks one).
    pub grpc: SocketAddr,
    /// HTTP (dashboard) listen address; none to not serve HTTP.
    pub http: Option<SocketAddr>,
    /// SQLite file.
    pub db: PathBuf,
    /// Where replay buffers are saved.
    pub data_dir: PathBuf,
    /// Shared secret every RPC but health must carry as `authorization: Bearer <token>`; it
    /// also guards the dashboard (bearer header or login cookie).
    pub token: Option<String>,
    /// `Host` names the dashboard answers besides loopback (`*`: any).
    pub http_allowed_hosts: Vec<crate::dashboard::access::HostPattern>,
    /// Checkpoint cadence.
    pub checkpoints: CheckpointPolicy,
    /// Largest message accepted or sent.
    pub max_message_bytes: usize,
    /// Largest estimated memory of one run.
    pub max_run_bytes: u64,
    /// Serve gRPC and HTTP over TLS with this certificate and key; none for plain h2c / http.
    pub tls: Option<TlsFiles>,
    /// When an ack may be sent.
    pub durability: Durability,
    /// Which checkpoints each run keeps.
    pub retention: Retention,
    /// How concurrent `Act` / `ScoreAction` calls of a run are gathered into one pass.
    pub batching: Batching,
}

/// When a transition batch is acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    /// After its transition log record is on disk: a crash loses nothing acknowledged.
    Ack,
    /// At once: a crash loses what arrived since the run's last checkpoint.
    Checkpoint,
}

impl ServeOptions {
    /// Loopback defaults around a database and data directory.
    pub fn local(db: PathBuf, data_dir: PathBuf) -> Self {
        Self {
            grpc: SocketAddr::from(([127, 0, 0, 1], 0)),
            http: None,
            db,
            data_dir,
            token: None,
            http_allowed_hosts: Vec::new(),
            checkpoints: CheckpointPolicy {
                every_updates: 10_000,
                every: Duration::from_secs(300),
            },
            max_message_bytes: 64 << 20,
            max_run_bytes: 8 << 30,
            tls: None,
            durability: Durability::Ack,
            retention: Retention {
                keep: DEFAULT_KEEP_CHECKPOINTS,
                milestone_every: 0,
            },
            batching: Batching::default(),
        }
    }
}

/// Checks the bearer token of every request when one is configured.
#[derive(Clone)]
struct Auth {
    expected: Option<Arc<str>>,
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match got {
            Some(t) if constant_time_eq(t.as_bytes(), expected.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong bearer token")),
            None => Err(Status::unauthenticated(
                "this server needs `authorization: Bearer <token>`",
            )),
        }
    }
}

/// Compares without an early exit, so timing does not reveal how much of a guess matched.
pub(crate) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// tonic answers a request over the decode limit with OUT_OF_RANGE; gRPC specifies
/// RESOURCE_EXHAUSTED, which is what clients expect. The status of a refused unary request is
/// in the response headers (a trailers-only response), so rewriting them is enough; streams
/// map the same error themselves (`service::ingest::decode_status`).
fn remap_too_large<B>(mut res: http::Response<B>) -> http::Response<B> {
    let h = res.headers_mut();
    let too_large = h.get("grpc-status").is_some_and(|v| v == "11")
        && h.get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .is_some_and(|m| m.contains("message%20length%20too%20large"));
    if too_large {
        h.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    res
}

/// A started server.
pub struct RunningServer {
    /// Bound gRPC address.
    pub grpc_addr: SocketAddr,
    /// Bound HTTP address.
    pub http_addr: Option<SocketAddr>,
    registry: Arc<Registry>,
    shutdown: watch::Sender<bool>,
    grpc: JoinHandle<Result<(), tonic::transport::Error>>,
    http: Option<JoinHandle<std::io::Result<()>>>,
}

impl RunningServer {
    /// The runs it holds.
    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// Stops accepting, ends open streams, checkpoints every run and closes the store.
    pub async fn shutdown(self) -> Result<(), ServerError> {
        let _ = self.shutdown.send(true);
        match tokio::time::timeout(DRAIN_TIMEOUT, self.grpc).await {
            Ok(Ok(r)) => r?,
            Ok(Err(e)) => tracing::warn!(error = %e, "grpc task"),
            Err(_) => tracing::warn!("grpc calls still open after the drain timeout"),
        }
        if let Some(h) = self.http {
            if let Ok(Ok(Err(e))) = tokio::time::timeout(DRAIN_TIMEOUT, h).await {
                tracing::warn!(error = %e, "http server");
            }
        }
        self.registry.shutdown_all().await;
        self.registry.store().close().await;
        Ok(())
    }

    /// Waits until the shutdown flag is set elsewhere, then shuts down.
    pub async fn wait_for(
        self,
        signal: impl std::future::Future<Output = ()>,
    ) -> Result<(), ServerError> {
        signal.await;
        self.shutdown().await
    }
}

/// Opens the store, resumes stored runs and starts serving.
pub async fn start(opts: ServeOptions) -> Result<RunningServer, ServerError> {
    // Before anything else: a bad certificate must not leave a half-started server.
    let tls = opts.tls.as_ref().map(ServerTls::load).transpose()?;
    std::fs::create_dir_all(&opts.data_dir)?;
    let store = Store::open(&opts.db).await?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let registry = Arc::new(Registry::new(
        store.clone(),
        ServiceConfig {
            data_dir: opts.data_dir.clone(),
            checkpoints: opts.checkpoints,
            max_run_bytes: opts.max_run_bytes,
            durable_acks: opts.durability == Durability::Ack,
            retention: opts.retention,
            batching: opts.batching,
        },
        shutdown_rx.clone(),
    ));
    let resumed = registry.resume_all().await?;
    if resumed > 0 {
        tracing::info!(resumed, "resumed stored runs");
    }

    let auth = Auth {
        expected: opts.token.as_deref().map(Arc::from),
    };
    let uspc = proto::uspc_server::UspcServer::new(UspcService::new(registry.clone()))
        .max_decoding_message_size(opts.max_message_bytes)
        .max_encoding_message_size(opts.max_message_bytes);
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<proto::uspc_server::UspcServer<UspcService>>()
        .await;

    let listener = TcpListener::bind(opts.grpc).await?;
    let grpc_addr = listener.local_addr()?;
    let mut stop = shutdown_rx.clone();
    // Large flow-control windows: batches of thousands of transitions are megabytes, and the
    // HTTP/2 default of 64 KiB would make every batch wait on window updates.
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &tls {
        builder = builder.tls_config(tls.grpc())?;
    }
    let router = builder
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(8 << 20))
        .initial_connection_window_size(Some(32 << 20))
        .layer(tower::util::MapResponseLayer::new(
            remap_too_large::<tonic::body::Body>,
        ))
        .add_service(health)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            uspc,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            reflection,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            reflection_alpha,
            auth,
        ));
    // The builder's `tcp_nodelay` only reaches sockets tonic binds itself; without it here,
    // Nagle holds each response's trailers for the client's delayed ack (40 ms a call).
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let grpc = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async move {
        let _ = stop.wait_for(|v| *v).await;
    }));

    let (http, http_addr) = match opts.http {
        Some(addr) => {
            let listener = TcpListener::bind(addr).await?;
            let bound = listener.local_addr()?;
            let mut stop = shutdown_rx.clone();
            let access = crate::dashboard::access::Access::new(
                &opts.http_allowed_hosts,
                opts.token.as_deref(),
            )?;
            let h = tokio::spawn(crate::dashboard::serve(
                listener,
                store.clone(),
                access,
                tls.as_ref().map(ServerTls::http),
                async move {
                    let _ = stop.wait_for(|v| *v).await;
                },
            ));
            (Some(h), Some(bound))
        }
        None => (None, None),
    };
    Ok(RunningServer {
        grpc_addr,
        http_addr,
        registry,
        shutdown: shutdown_tx,
        grpc,
        http,
    })
}
