//! One clap struct per subcommand, and their conversion into the library's option types.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};

use crate::bench::learn::LearnSettings;
use crate::bench::BenchSettings;
use crate::worker::{ShieldMode, ShieldOptions, WorkerOptions};
use uspc_core::config::{Algorithm, Preset};
use uspc_core::env::ENV_NAMES;
use uspc_server::server::{Durability, ServeOptions, DEFAULT_KEEP_CHECKPOINTS};
use uspc_server::service::batching::Batching;
use uspc_server::service::learner_thread::CheckpointPolicy;
use uspc_server::tls::TlsFiles;
use uspc_store::Retention;
use uspc_web::dashboard::access::HostPattern;

#[derive(Parser, Debug)]
#[command(
    name = "uspc",
    version,
    about = "Safe RL with Uncertainty-Aware Safety Propagation Critics"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Threads every learner and inference pass of this process shares (default: every
    /// core); several runs on one server take turns on them.
    #[arg(long, global = true, env = "USPC_THREADS")]
    pub threads: Option<usize>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train one algorithm on one built-in environment: starts the service in-process with a
    /// SQLite file, creates the run and attaches workers over loopback gRPC.
    Train(TrainArgs),
    /// Run the training service (gRPC API and HTTP dashboard).
    Serve(ServeArgs),
    /// Drive built-in environments against a running service.
    Worker(WorkerArgs),
    /// Measure Act, ScoreAction, FilterAction and StreamTransitions through gRPC on loopback;
    /// or memory under load (--soak), batching across clients (--concurrent), ingest into a
    /// running server (--ingest-server), training end to end (--learn).
    Bench(BenchArgs),
    /// Run a grid of runs (envs x algorithms x variants x seeds) from an experiment file;
    /// again, it skips finished runs and continues interrupted ones.
    Experiment(ExperimentArgs),
    /// Write an experiment's results report: results.json, results.csv, results.md and plots
    /// (SVG, PNG); prints the Table-1 summary.
    Report(ReportArgs),
    /// Check every run's stored state offline, as start-up needs it: the latest checkpoint's
    /// replay file is there and matches its checksum, and the transition log holds every
    /// record after it. Exits 1 if anything is missing or damaged.
    Fsck(FsckArgs),
    /// Measure each run's cost surrogates (critic, UCB, SSN) against the Monte Carlo
    /// cost-to-go on its built-in task, with its Lagrange multiplier: where conservatism
    /// comes from. Writes diagnosis.json and diagnosis.md.
    Diagnose(DiagnoseArgs),
    /// Write a run's or a whole experiment's metrics, episodes and evaluation rounds as
    /// TensorBoard event files, one directory per run (`tensorboard --logdir DIR`).
    Export(ExportArgs),
}

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// An experiment's name, or a run's name or id.
    pub name: String,
    /// TensorBoard log directory to write into (created if missing).
    #[arg(long)]
    pub tensorboard: PathBuf,
    /// Keep exporting while the runs train, until every one has stopped or failed (or Ctrl-C).
    #[arg(long)]
    pub follow: bool,
    /// SQLite database file holding the runs.
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct FsckArgs {
    /// SQLite database file.
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
    /// The data directory to check against (default: the one the database records).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct DiagnoseArgs {
    /// The experiment's name.
    pub name: String,
    /// SQLite database file holding the experiment.
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
    /// Folder to write diagnosis.json and diagnosis.md into (created if missing).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Policy episodes probed per run.
    #[arg(long, default_value_t = 4)]
    pub episodes: usize,
    /// States probed per episode.
    #[arg(long, default_value_t = 10)]
    pub states: usize,
    /// Uniform actions probed per state, besides the policy's.
    #[arg(long, default_value_t = 4)]
    pub uniform_actions: usize,
    /// Steps of each Monte Carlo rollout (0.99^460 < 0.01).
    #[arg(long, default_value_t = 460)]
    pub horizon: usize,
}

#[derive(clap::Args, Debug)]
pub struct ExperimentArgs {
    /// The experiment file (TOML: name, envs, algorithms, seeds, steps, [config], [overrides.NAME]).
    pub file: PathBuf,
    /// SQLite database of the server this process starts (or of the one --server names).
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
    /// Directory for replay buffers (and the Python workers' logs).
    #[arg(long, env = "USPC_DATA_DIR", default_value = "uspc-data")]
    pub data_dir: PathBuf,
    /// Runs trained at the same time.
    #[arg(long, default_value_t = 1)]
    pub parallel: usize,
    /// Use the running server at this URL (its --db must be given too) instead of starting one.
    #[arg(long)]
    pub server: Option<String>,
    /// With --server: trust this CA certificate (PEM) for the server's TLS certificate (a bare
    /// `host:port` then means `https://`); the experiment's workers get it too.
    #[arg(long, env = "USPC_TLS_CA", requires = "server")]
    pub tls_ca: Option<PathBuf>,
    /// With --server: bearer token of a server started with one; the experiment's workers
    /// get it too.
    #[arg(long, env = "USPC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Serve the dashboard here while the experiment runs (e.g. 127.0.0.1:8080).
    #[arg(long)]
    pub http: Option<SocketAddr>,
    /// Checkpoint every run at least this often (an interrupted run continues from its
    /// latest checkpoint).
    #[arg(long, default_value_t = 30)]
    pub checkpoint_secs: u64,
    /// Place the Python workers (Gymnasium cells) on this Ray cluster (`local` starts a Ray
    /// runtime on this machine); the server must be reachable from every Ray node.
    #[arg(long)]
    pub ray: Option<String>,
    /// Worker actors per run on the Ray cluster.
    #[arg(long, default_value_t = 2, requires = "ray")]
    pub ray_workers: usize,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl ExperimentArgs {
    /// The settings of the server the experiment starts when no --server is given.
    pub fn server_options(&self) -> ServeOptions {
        let mut o = ServeOptions::local(self.db.clone(), self.data_dir.clone());
        o.http = self.http;
        o.checkpoints = CheckpointPolicy {
            every_updates: 0,
            every: Duration::from_secs(self.checkpoint_secs.max(1)),
        };
        o
    }
}

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The experiment's name.
    pub name: String,
    /// SQLite database file holding the experiment.
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
    /// Folder to write the report into (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Network sizes: `paper` (256x256, 6 critics) or `small` (64x64).
    #[arg(long, default_value = "paper")]
    pub sizes: String,
    /// Seconds per latency/throughput measurement.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Transitions to ingest.
    #[arg(long, default_value_t = 2_000_000)]
    pub ingest: usize,
    /// Observations per batched Act.
    #[arg(long, default_value_t = 1024)]
    pub act_batch: usize,
    /// Observations per batched ScoreAction (each with --score-k candidate actions).
    #[arg(long, default_value_t = 64)]
    pub score_obs: usize,
    /// Candidate actions per observation in a batched ScoreAction.
    #[arg(long, default_value_t = 64)]
    pub score_k: usize,
    /// Observations per batched FilterAction.
    #[arg(long, default_value_t = 256)]
    pub filter_batch: usize,
    /// When the benchmark's server acknowledges a batch (see `uspc serve --durability`).
    #[arg(long, value_enum, default_value_t = Durability::Ack)]
    pub durability: Durability,
    /// Instead of the measurements above: SECS of mixed load (32 streaming clients on 4
    /// runs with full buffers, a ScoreAction flood, checkpoints), reporting the slope of
    /// resident memory after the first quarter.
    #[arg(long, value_name = "SECS")]
    pub soak: Option<f64>,
    /// Streaming clients of the soak (spread over its 4 runs).
    #[arg(long, default_value_t = 32)]
    pub soak_clients: usize,
    /// ScoreAction callers of the soak.
    #[arg(long, default_value_t = 4)]
    pub soak_scorers: usize,
    /// Instead of the measurements above: ingest alone (throughput and 1000-row ack latency)
    /// against the server at this URL, running in another process as workers do.
    #[arg(long, value_name = "URL")]
    pub ingest_server: Option<String>,
    /// Instead of the measurements above: this many single-observation clients at once
    /// (comma-separated counts), Act, ScoreAction then FilterAction, with the server gathering concurrent
    /// calls into one pass and without.
    #[arg(long, value_delimiter = ',')]
    pub concurrent: Vec<usize>,
    /// With --concurrent: measure two running servers instead of starting its own, the first
    /// answering each call alone (`uspc serve --infer-batch-rows 0`), the second gathering
    /// them; so the clients and the server can each be pinned to cores of their own.
    #[arg(long, value_delimiter = ',', value_name = "OFF_URL,ON_URL")]
    pub concurrent_servers: Vec<String>,
    /// With --concurrent: microseconds the batching server's first call waits for company
    /// (`uspc serve --infer-batch-wait-us`).
    #[arg(long, default_value_t = 0)]
    pub infer_batch_wait_us: u64,
    /// Instead of the measurements above: train each algorithm on each built-in task through
    /// the service and report env steps/s, updates/s and each USPC run's ratio to its base.
    #[arg(long)]
    pub learn: bool,
    /// Env steps per `--learn` run.
    #[arg(long, default_value_t = 4000)]
    pub learn_steps: u64,
    /// Tasks of `--learn`, comma-separated (default: every built-in).
    #[arg(long, value_delimiter = ',')]
    pub learn_envs: Vec<String>,
    /// Algorithms of `--learn`, comma-separated (default: td3lag, uspc-td3lag, cvpo,
    /// uspc-cvpo).
    #[arg(long, value_delimiter = ',')]
    pub learn_algos: Vec<Algorithm>,
    /// Seeds of `--learn`, comma-separated: every cell trains once per seed.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub learn_seeds: Vec<u64>,
    /// Seeds of one `--learn` cell trained at once, on the one server.
    #[arg(long, default_value_t = 1)]
    pub learn_parallel: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Built-in environment: toy-1d, point-circle, velocity or point-goal.
    #[arg(long, default_value = "toy-1d")]
    pub env: String,
    /// Algorithm: td3, td3lag, ucb-td3lag, uspc-td3lag, cvpo, ucb-cvpo, uspc-cvpo, ppo,
    /// ppo-lag, cppo-pid or cpo.
    #[arg(long, default_value = "uspc-td3lag")]
    pub algo: Algorithm,
    /// Environment steps (overrides the config's train.steps).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed (overrides the config's seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// TOML file overriding any hyperparameter of the environment's defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the defaults come from: auto (the task's own), paper (the paper's for the task
    /// and algorithm: networks of 256, Table 2, OmniSafe's TD3Lag, FSRL's CVPO) or small.
    #[arg(long, default_value = "auto")]
    pub preset: Preset,
    /// Write the end-of-run summary as JSON here.
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// No progress bar (for logs and CI).
    #[arg(long)]
    pub quiet: bool,
    /// SQLite file to record the run in (a temporary one when unset).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Where replay buffers are saved (beside the database when unset).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Run name (default: ALGO-ENV-sSEED).
    #[arg(long)]
    pub name: Option<String>,
    /// Worker tasks attached over loopback gRPC.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Environments per worker, stepped with one batched Act.
    #[arg(long, default_value_t = 1)]
    pub envs_per_worker: usize,
    /// Skip the service: the single-threaded core loop, bit-reproducible for a seed.
    #[arg(long)]
    pub in_process: bool,
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, env = "USPC_GRPC", default_value = "127.0.0.1:50051")]
    pub grpc: SocketAddr,
    /// HTTP (dashboard) listen address.
    #[arg(long, env = "USPC_HTTP", default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// SQLite database file (created if missing).
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    pub db: PathBuf,
    /// Directory for replay buffers saved with checkpoints and the transition logs. The
    /// database records it (absolute) when first opened; another one is refused.
    #[arg(long, env = "USPC_DATA_DIR", default_value = "uspc-data")]
    pub data_dir: PathBuf,
    /// The data directory was moved to --data-dir: record the new place instead of refusing
    /// it (run `uspc fsck` first to see that the files are all there).
    #[arg(long)]
    pub move_data_dir: bool,
    /// Shared secret: every RPC but health must carry `authorization: Bearer TOKEN`, and every
    /// dashboard route but /healthz needs it too (the same header, or a browser's login at
    /// /login, which sets a session cookie). At least 16 bytes (see --allow-short-token). An
    /// address that sends 5 wrong tokens is refused (RESOURCE_EXHAUSTED, HTTP 429) for a
    /// back-off that doubles per further wrong token, from 1 s up to 5 min.
    #[arg(long, env = "USPC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Accept a --token shorter than 16 bytes (otherwise the server refuses to start): for
    /// throwaway local setups only, a short token can be guessed.
    #[arg(long, env = "USPC_ALLOW_SHORT_TOKEN")]
    pub allow_short_token: bool,
    /// Host names (or IP addresses) the dashboard answers besides localhost, 127.0.0.1 and
    /// [::1], comma-separated, any port. Requests for other `Host`s get 421, which stops DNS
    /// rebinding. `*` answers any host: unsafe, any web page can then read the dashboard.
    #[arg(long, env = "USPC_HTTP_ALLOWED_HOSTS", value_delimiter = ',')]
    pub http_allowed_hosts: Vec<HostPattern>,
    /// Checkpoint every this many updates (0: only by time and at shutdown).
    #[arg(long, env = "USPC_CHECKPOINT_EVERY", default_value_t = 10_000)]
    pub checkpoint_every: u64,
    /// Also checkpoint at least this often while a run changes (0: never by time).
    #[arg(long, env = "USPC_CHECKPOINT_SECS", default_value_t = 300)]
    pub checkpoint_secs: u64,
    /// Largest gRPC message accepted, in MiB.
    #[arg(long, env = "USPC_MAX_MESSAGE_MIB", default_value_t = 64)]
    pub max_message_mib: usize,
    /// Largest estimated memory of one run (replay buffer and networks), in GiB.
    #[arg(long, env = "USPC_MAX_RUN_GIB", default_value_t = 8)]
    pub max_run_gib: u64,
    /// When a transition batch is acknowledged: `ack` once its transition log record is on
    /// disk (nothing acknowledged is lost in a crash), `checkpoint` at once (a crash loses
    /// what arrived since the run's last checkpoint).
    #[arg(long, env = "USPC_DURABILITY", value_enum, default_value_t = Durability::Ack)]
    pub durability: Durability,
    /// Checkpoints each run keeps, newest first (0 keeps all); older ones are deleted and
    /// their space returned to the file system. Also how many evaluation rounds keep their
    /// episode replays (the newest N).
    #[arg(long, env = "USPC_KEEP_CHECKPOINTS", default_value_t = DEFAULT_KEEP_CHECKPOINTS)]
    pub keep_checkpoints: usize,
    /// Most rows one gathered inference pass takes: concurrent Act / ScoreAction /
    /// FilterAction calls of a run are answered together (0: every call alone; a filter call
    /// counts its sampled candidates).
    #[arg(long, env = "USPC_INFER_BATCH_ROWS", default_value_t = 4096)]
    pub infer_batch_rows: usize,
    /// Microseconds a gathered pass waits for more calls (0: only those already queued).
    #[arg(long, env = "USPC_INFER_BATCH_WAIT_US", default_value_t = 0)]
    pub infer_batch_wait_us: u64,
    /// Also keep the first checkpoint past every multiple of this many updates (0: none).
    #[arg(long, env = "USPC_CHECKPOINT_MILESTONES", default_value_t = 0)]
    pub checkpoint_milestones: u64,
    /// Serve gRPC and the dashboard over TLS with this certificate chain (PEM, leaf first).
    #[arg(long, env = "USPC_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, env = "USPC_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct WorkerArgs {
    /// Built-in environment.
    #[arg(long, default_value = "toy-1d")]
    pub env: String,
    /// Server URL (`host:port` means `http://host:port`).
    #[arg(long, env = "USPC_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Run to feed (created with --algo/--config/--seed if it does not exist).
    #[arg(long)]
    pub run: String,
    /// Algorithm, if the run is created.
    #[arg(long, default_value = "uspc-td3lag")]
    pub algo: Algorithm,
    /// TOML hyperparameter overrides, if the run is created.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The defaults under those overrides, if the run is created: auto, paper or small.
    #[arg(long, default_value = "auto")]
    pub preset: Preset,
    /// Seed of the run if created, and of this worker's environments.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments stepped together with one batched Act.
    #[arg(long, default_value_t = 8)]
    pub num_envs: usize,
    /// Stop after this many training steps from this worker.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Worker id, new for each process: a restarted worker under an old id is refused (default:
    /// uspc-worker-PID-RANDOM).
    #[arg(long)]
    pub worker_id: Option<String>,
    /// Do not run evaluation rounds.
    #[arg(long)]
    pub no_eval: bool,
    /// Bearer token.
    #[arg(long, env = "USPC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Trust this CA certificate (PEM) for the server's TLS certificate; a bare `host:port`
    /// then means `https://`. Without it, `https://` servers are checked against the system's
    /// roots.
    #[arg(long, env = "USPC_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Filter actions through the run's certified-action filter (FilterAction) before they
    /// reach the environment: off, eval, train or all.
    #[arg(long, default_value_t = ShieldMode::Off)]
    pub shield: ShieldMode,
    /// With `--shield eval` or `all`: each evaluation round also runs its episodes without the
    /// shield, on the same seeds, for a paired comparison.
    #[arg(long)]
    pub shield_compare: bool,
}

impl ServeArgs {
    /// The server's settings.
    pub fn options(&self) -> ServeOptions {
        let mut opts = ServeOptions::local(self.db.clone(), self.data_dir.clone());
        opts.grpc = self.grpc;
        opts.http = Some(self.http);
        opts.token = self.token.clone().filter(|t| !t.is_empty());
        opts.allow_short_token = self.allow_short_token;
        opts.move_data_dir = self.move_data_dir;
        opts.http_allowed_hosts = self.http_allowed_hosts.clone();
        opts.checkpoints = CheckpointPolicy {
            every_updates: self.checkpoint_every,
            every: Duration::from_secs(self.checkpoint_secs),
        };
        opts.max_message_bytes = self.max_message_mib.max(1) << 20;
        opts.max_run_bytes = self.max_run_gib.max(1) << 30;
        opts.durability = self.durability;
        opts.retention = Retention {
            keep: self.keep_checkpoints,
            milestone_every: self.checkpoint_milestones,
        };
        opts.batching = Batching {
            max_rows: self.infer_batch_rows,
            wait: Duration::from_micros(self.infer_batch_wait_us),
        };
        opts.tls = self
            .tls_cert
            .clone()
            .zip(self.tls_key.clone())
            .map(|(cert, key)| TlsFiles { cert, key });
        opts
    }
}

impl WorkerArgs {
    /// The worker's settings, with the run's config overrides as TOML text.
    pub fn options(&self, config_toml: String) -> WorkerOptions {
        let worker_id = self
            .worker_id
            .clone()
            .unwrap_or_else(|| crate::worker::fresh_worker_id("uspc-worker"));
        WorkerOptions {
            server: self.server.clone(),
            run: self.run.clone(),
            env: self.env.clone(),
            algorithm: self.algo.to_string(),
            config_toml,
            preset: self.preset.to_string(),
            seed: self.seed,
            num_envs: self.num_envs.max(1),
            steps: self.steps,
            worker_id,
            worker_index: 0,
            evaluate: !self.no_eval,
            token: self.token.clone(),
            tls_ca: self.tls_ca.clone(),
            shield: ShieldOptions {
                mode: self.shield,
                compare: self.shield_compare,
            },
        }
    }
}

/// A bench argument that names nothing known.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArgsError {
    /// `--learn-envs` names a task that is not built in.
    #[error("unknown environment {name:?}; known: {known}")]
    UnknownEnv {
        /// The name given.
        name: String,
        /// The built-in tasks, comma-separated.
        known: String,
    },
    /// `--sizes` is neither preset.
    #[error("unknown sizes {0:?}: paper or small")]
    UnknownSizes(String),
}

impl BenchArgs {
    /// `--learn`'s settings; an unknown task is refused (clap refuses unknown algorithms).
    pub fn learn_settings(&self) -> Result<LearnSettings, ArgsError> {
        let mut s = LearnSettings::all_builtins();
        s.steps = Some(self.learn_steps.max(1));
        s.seeds = self.learn_seeds.clone();
        s.parallel = self.learn_parallel.max(1);
        if !self.learn_envs.is_empty() {
            if let Some(bad) = (self.learn_envs.iter()).find(|e| !ENV_NAMES.contains(&e.as_str())) {
                return Err(ArgsError::UnknownEnv {
                    name: bad.clone(),
                    known: ENV_NAMES.join(", "),
                });
            }
            s.envs = self.learn_envs.clone();
        }
        if !self.learn_algos.is_empty() {
            s.algorithms = self.learn_algos.clone();
        }
        Ok(s)
    }

    /// The benchmark's settings; an unknown size preset is refused.
    pub fn settings(&self) -> Result<BenchSettings, ArgsError> {
        let mut s = match self.sizes.as_str() {
            "paper" => BenchSettings::paper(),
            "small" => BenchSettings::small(),
            other => return Err(ArgsError::UnknownSizes(other.to_string())),
        };
        s.seconds = self.seconds.max(0.1);
        s.ingest_total = self.ingest.max(s.ingest_batch);
        s.act_batch = self.act_batch.max(1);
        s.score_obs = self.score_obs.max(1);
        s.score_k = self.score_k.max(1);
        s.filter_batch = self.filter_batch.max(1);
        s.durability = self.durability;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap checks a definition only when it parses in a debug build; this checks every
    /// subcommand's at once (value names against argument counts, conflicts, defaults).
    #[test]
    fn the_command_line_definition_is_consistent() {
        super::Cli::command().debug_assert();
    }
}
