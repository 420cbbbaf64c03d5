//! Wiring the service into a running server: the store, the registry (resuming stored runs),
//! tonic with health, reflection and optional bearer-token auth, the HTTP side, and graceful
//! shutdown (stop accepting, end streams, checkpoint every run, close the store).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use subtle::ConstantTimeEq;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::metadata::{MetadataMap, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Code, Request, Status};

use crate::proto;
use crate::service::batching::Batching;
use crate::service::durable::DataDir;
use crate::service::learner_thread::CheckpointPolicy;
use crate::service::{Registry, ServiceConfig, UspcService};
use crate::tls::{ServerTls, TlsError, TlsFiles};
use uspc_store::{Retention, Store, StoreError};
use uspc_web::access_limit::{ClientKey, FailureLimiter, FailureLimits, Refused};

/// Checkpoints a run keeps by default: enough to step back past a bad one.
pub const DEFAULT_KEEP_CHECKPOINTS: usize = 5;

/// How long shutdown waits for open calls to finish before going on.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// Shortest token accepted without `--allow-short-token`: 16 bytes of random hex are 64 bits,
/// out of reach of guessing even at the limiter's first back-offs.
pub const MIN_TOKEN_BYTES: usize = 16;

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
    /// `--token` is shorter than [`MIN_TOKEN_BYTES`] and `--allow-short-token` was not given.
    #[error(
        "the token (--token / USPC_TOKEN) is {len} bytes; at least {MIN_TOKEN_BYTES} are \
         required, since a short token can be guessed. Use a random one (e.g. `openssl rand \
         -hex 32`), or pass --allow-short-token to accept it anyway"
    )]
    ShortToken {
        /// The token's length in bytes.
        len: usize,
    },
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
    /// Accept a token shorter than [`MIN_TOKEN_BYTES`] (`--allow-short-token`).
    pub allow_short_token: bool,
    /// Record `data_dir` as the database's data directory even if it recorded another
    /// (`--move-data-dir`: the files were moved).
    pub move_data_dir: bool,
    /// The per-address budget of wrong tokens, shared by gRPC and the dashboard (no flags:
    /// the defaults suit a service; tests shorten them).
    pub auth_limits: FailureLimits,
    /// `Host` names the dashboard answers besides loopback (`*`: any).
    pub http_allowed_hosts: Vec<uspc_web::dashboard::access::HostPattern>,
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
            allow_short_token: false,
            move_data_dir: false,
            auth_limits: FailureLimits::default(),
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

/// Checks the bearer token of every request when one is configured, under the per-address
/// failure budget: a backed-off address is refused before its token is compared (the right
/// token too, else a guesser would learn which guess was right), with RESOURCE_EXHAUSTED,
/// which gRPC specifies for quotas and clients do not retry on their own (UNAVAILABLE would
/// send our workers' reconnect loops straight back). A missing token is not a guess and is
/// not counted.
#[derive(Clone)]
struct Auth {
    expected: Option<Arc<str>>,
    limiter: Arc<FailureLimiter>,
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        let client = ClientKey::of(req.remote_addr());
        let now = Instant::now();
        self.limiter.check(client, now).map_err(backed_off)?;
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match got {
            Some(t) if bool::from(t.as_bytes().ct_eq(expected.as_bytes())) => {
                self.limiter.success(client);
                Ok(req)
            }
            Some(_) => {
                self.limiter.failure(client, now);
                Err(Status::unauthenticated("wrong bearer token"))
            }
            None => Err(Status::unauthenticated(
                "this server needs `authorization: Bearer <token>`",
            )),
        }
    }
}

/// RESOURCE_EXHAUSTED with the wait in the message and, for programs, in `retry-after`
/// metadata (whole seconds, as HTTP's header).
fn backed_off(r: Refused) -> Status {
    let secs = r.retry_after_secs();
    let mut metadata = MetadataMap::new();
    metadata.insert("retry-after", MetadataValue::from(secs));
    Status::with_metadata(
        Code::ResourceExhausted,
        format!(
            "too many wrong bearer tokens from this address; retry in {secs} s (until then \
             every token is refused)"
        ),
        metadata,
    )
}

/// Refuses a token shorter than [`MIN_TOKEN_BYTES`] unless short ones are allowed.
fn check_token_length(opts: &ServeOptions) -> Result<(), ServerError> {
    match &opts.token {
        Some(t) if t.len() < MIN_TOKEN_BYTES && !opts.allow_short_token => {
            Err(ServerError::ShortToken { len: t.len() })
        }
        _ => Ok(()),
    }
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
    // Before anything else: a weak token or a bad certificate must not leave a half-started
    // server.
    check_token_length(&opts)?;
    let tls = opts.tls.as_ref().map(ServerTls::load).transpose()?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (store, registry) = open_registry(&opts, &shutdown_rx).await?;

    // One budget for both ports: they guard the same secret.
    let limiter = Arc::new(FailureLimiter::new(opts.auth_limits));
    let auth = Auth {
        expected: opts.token.as_deref().map(Arc::from),
        limiter: limiter.clone(),
    };
    let (grpc, grpc_addr) = spawn_grpc(&opts, &registry, auth, tls.as_ref(), &shutdown_rx).await?;
    let (http, http_addr) =
        spawn_dashboard(&opts, &store, limiter, tls.as_ref(), &shutdown_rx).await?;
    Ok(RunningServer {
        grpc_addr,
        http_addr,
        registry,
        shutdown: shutdown_tx,
        grpc,
        http,
    })
}

/// The store bound to the data directory, and the registry with every stored run resumed.
async fn open_registry(
    opts: &ServeOptions,
    shutdown: &watch::Receiver<bool>,
) -> Result<(Store, Arc<Registry>), ServerError> {
    std::fs::create_dir_all(&opts.data_dir)?;
    // Absolute, so a restart from another working directory finds the same files.
    let data_dir = std::fs::canonicalize(&opts.data_dir)?;
    let store = Store::open(&opts.db).await?;
    if opts.move_data_dir {
        store.move_data_dir(&data_dir).await?;
    }
    store.bind_data_dir(&data_dir).await?;
    let registry = Arc::new(Registry::new(
        store.clone(),
        ServiceConfig {
            data_dir: DataDir::os(data_dir),
            checkpoints: opts.checkpoints,
            max_run_bytes: opts.max_run_bytes,
            durable_acks: opts.durability == Durability::Ack,
            retention: opts.retention,
            batching: opts.batching,
        },
        shutdown.clone(),
    ));
    let resumed = registry.resume_all().await?;
    if resumed > 0 {
        tracing::info!(resumed, "resumed stored runs");
    }
    Ok((store, registry))
}

/// Assembles the gRPC services (uspc, health, both reflection versions, all but health
/// behind `auth`), binds the gRPC port and serves it until shutdown.
async fn spawn_grpc(
    opts: &ServeOptions,
    registry: &Arc<Registry>,
    auth: Auth,
    tls: Option<&ServerTls>,
    shutdown: &watch::Receiver<bool>,
) -> Result<(JoinHandle<Result<(), tonic::transport::Error>>, SocketAddr), ServerError> {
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
    let mut stop = shutdown.clone();
    // Large flow-control windows: batches of thousands of transitions are megabytes, and the
    // HTTP/2 default of 64 KiB would make every batch wait on window updates.
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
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
    Ok((grpc, grpc_addr))
}

/// The dashboard task and its bound address when `opts.http` asks for one (none otherwise),
/// sharing the store, the token and its failure budget with gRPC.
async fn spawn_dashboard(
    opts: &ServeOptions,
    store: &Store,
    limiter: Arc<FailureLimiter>,
    tls: Option<&ServerTls>,
    shutdown: &watch::Receiver<bool>,
) -> Result<(Option<JoinHandle<std::io::Result<()>>>, Option<SocketAddr>), ServerError> {
    let Some(addr) = opts.http else {
        return Ok((None, None));
    };
    let listener = TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let mut stop = shutdown.clone();
    let access = uspc_web::dashboard::access::Access::new(
        &opts.http_allowed_hosts,
        opts.token.as_deref(),
        limiter,
    )?;
    let h = tokio::spawn(uspc_web::dashboard::serve(
        listener,
        store.clone(),
        access,
        uspc_core::Algorithm::base_of_name,
        tls.map(ServerTls::http),
        async move {
            let _ = stop.wait_for(|v| *v).await;
        },
    ));
    Ok((Some(h), Some(bound)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The minimum is in bytes (what a guesser has to find), not characters.
    #[test]
    fn short_tokens_are_refused_unless_allowed() {
        let cases: [(&str, Option<&str>, bool, bool); 7] = [
            ("no token", None, false, true),
            ("15 bytes", Some("fifteen-bytes!!"), false, false),
            ("16 bytes", Some("sixteen-bytes!!!"), false, true),
            ("15 bytes allowed", Some("fifteen-bytes!!"), true, true),
            ("empty", Some(""), false, false),
            (
                "7 two-byte chars are 14 bytes",
                Some("ééééééé"),
                false,
                false,
            ),
            (
                "8 two-byte chars are 16 bytes",
                Some("éééééééé"),
                false,
                true,
            ),
        ];
        let mut failures = Vec::new();
        for (name, token, allow, ok) in cases {
            let mut o = ServeOptions::local("db".into(), "data".into());
            o.token = token.map(String::from);
            o.allow_short_token = allow;
            let got = check_token_length(&o);
            if got.is_ok() != ok {
                failures.push(format!("{name}: {got:?}"));
            }
            if let Err(e) = got {
                let m = e.to_string();
                if !m.contains("--allow-short-token") || !m.contains("at least 16") {
                    failures.push(format!("{name}: unclear message {m:?}"));
                }
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
    }

    #[test]
    fn a_backed_off_status_says_when_to_retry() {
        let s = backed_off(Refused {
            retry_after: Duration::from_millis(1500),
        });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().contains("retry in 2 s"), "{}", s.message());
        let v = s
            .metadata()
            .get("retry-after")
            .and_then(|v| v.to_str().ok());
        assert_eq!(v, Some("2"));
    }
}
