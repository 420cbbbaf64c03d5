//! `uspc`: the command-line edge. Parses arguments, wires the core together and reports; all
//! learning lives in `uspc-core`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use tokio::sync::watch;
use uspc::proto;
use uspc::server::ServeOptions;
use uspc::service::learner::CheckpointPolicy;
use uspc::worker::{self, WorkerOptions};
use uspc_core::config::{Algorithm, Config};
use uspc_core::env::ENV_NAMES;
use uspc_core::trainer::{EvalResult, Summary, Trainer};

#[derive(Parser, Debug)]
#[command(
    name = "uspc",
    version,
    about = "Safe RL with Uncertainty-Aware Safety Propagation Critics"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train one algorithm on one built-in environment: starts the service in-process with a
    /// SQLite file, creates the run and attaches workers over loopback gRPC.
    Train(TrainArgs),
    /// Run the training service (gRPC API and HTTP dashboard).
    Serve(ServeArgs),
    /// Drive built-in environments against a running service.
    Worker(WorkerArgs),
    /// Measure Act, ScoreAction and StreamTransitions through gRPC on loopback.
    Bench(BenchArgs),
}

#[derive(clap::Args, Debug)]
struct BenchArgs {
    /// Network sizes: `paper` (256x256, 6 critics) or `small` (64x64).
    #[arg(long, default_value = "paper")]
    sizes: String,
    /// Seconds per latency/throughput measurement.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Transitions to ingest.
    #[arg(long, default_value_t = 2_000_000)]
    ingest: usize,
    /// Observations per batched Act.
    #[arg(long, default_value_t = 1024)]
    act_batch: usize,
    /// Observations per batched ScoreAction (each with --score-k candidate actions).
    #[arg(long, default_value_t = 64)]
    score_obs: usize,
    /// Candidate actions per observation in a batched ScoreAction.
    #[arg(long, default_value_t = 64)]
    score_k: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct TrainArgs {
    /// Built-in environment: toy-1d, point-circle or velocity.
    #[arg(long, default_value = "toy-1d")]
    env: String,
    /// Algorithm: td3, td3lag, ucb-td3lag, uspc-td3lag, cvpo, ucb-cvpo or uspc-cvpo.
    #[arg(long, default_value = "uspc-td3lag")]
    algo: String,
    /// Environment steps (overrides the config's train.steps).
    #[arg(long)]
    steps: Option<u64>,
    /// Seed (overrides the config's seed).
    #[arg(long)]
    seed: Option<u64>,
    /// TOML file overriding any hyperparameter of the environment's defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write the end-of-run summary as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// No progress bar (for logs and CI).
    #[arg(long)]
    quiet: bool,
    /// SQLite file to record the run in (a temporary one when unset).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Where replay buffers are saved (beside the database when unset).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Run name (default: ALGO-ENV-sSEED).
    #[arg(long)]
    name: Option<String>,
    /// Worker tasks attached over loopback gRPC.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Environments per worker, stepped with one batched Act.
    #[arg(long, default_value_t = 1)]
    envs_per_worker: usize,
    /// Skip the service: the single-threaded core loop, bit-reproducible for a seed.
    #[arg(long)]
    in_process: bool,
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, env = "USPC_GRPC", default_value = "127.0.0.1:50051")]
    grpc: SocketAddr,
    /// HTTP (dashboard) listen address.
    #[arg(long, env = "USPC_HTTP", default_value = "127.0.0.1:8080")]
    http: SocketAddr,
    /// SQLite database file (created if missing).
    #[arg(long, env = "USPC_DB", default_value = "uspc.db")]
    db: PathBuf,
    /// Directory for replay buffers saved with checkpoints.
    #[arg(long, env = "USPC_DATA_DIR", default_value = "uspc-data")]
    data_dir: PathBuf,
    /// Shared secret: every RPC but health must carry `authorization: Bearer TOKEN`.
    #[arg(long, env = "USPC_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Checkpoint every this many updates (0: only by time and at shutdown).
    #[arg(long, env = "USPC_CHECKPOINT_EVERY", default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Also checkpoint at least this often while a run changes (0: never by time).
    #[arg(long, env = "USPC_CHECKPOINT_SECS", default_value_t = 300)]
    checkpoint_secs: u64,
    /// Largest gRPC message accepted, in MiB.
    #[arg(long, env = "USPC_MAX_MESSAGE_MIB", default_value_t = 64)]
    max_message_mib: usize,
    /// Largest estimated memory of one run (replay buffer and networks), in GiB.
    #[arg(long, env = "USPC_MAX_RUN_GIB", default_value_t = 8)]
    max_run_gib: u64,
}

#[derive(clap::Args, Debug)]
struct WorkerArgs {
    /// Built-in environment.
    #[arg(long, default_value = "toy-1d")]
    env: String,
    /// Server URL.
    #[arg(long, env = "USPC_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Run to feed (created with --algo/--config/--seed if it does not exist).
    #[arg(long)]
    run: String,
    /// Algorithm, if the run is created.
    #[arg(long, default_value = "uspc-td3lag")]
    algo: String,
    /// TOML hyperparameter overrides, if the run is created.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of the run if created, and of this worker's environments.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Environments stepped together with one batched Act.
    #[arg(long, default_value_t = 8)]
    num_envs: usize,
    /// Stop after this many training steps from this worker.
    #[arg(long)]
    steps: Option<u64>,
    /// Worker id (default: uspc-worker-PID-TIME).
    #[arg(long)]
    worker_id: Option<String>,
    /// Do not run evaluation rounds.
    #[arg(long)]
    no_eval: bool,
    /// Bearer token.
    #[arg(long, env = "USPC_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

fn main() -> Result<()> {
    uspc_core::runtime::init();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("USPC_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Train(args) if args.in_process => train_in_process(args),
        Command::Train(args) => runtime()?.block_on(train(args)),
        Command::Serve(args) => runtime()?.block_on(serve(args)),
        Command::Worker(args) => runtime()?.block_on(worker(args)),
        Command::Bench(args) => runtime()?.block_on(bench(args)),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

fn resolve_config(args: &TrainArgs) -> Result<Config> {
    if !ENV_NAMES.contains(&args.env.as_str()) {
        anyhow::bail!(
            "unknown environment {:?}; known: {}",
            args.env,
            ENV_NAMES.join(", ")
        );
    }
    let mut cfg = Config::for_env(&args.env);
    if let Some(path) = &args.config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        cfg = cfg
            .with_toml(&text)
            .with_context(|| format!("in {}", path.display()))?;
    }
    if let Some(steps) = args.steps {
        cfg.train.steps = steps;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn progress_bar(steps: u64, quiet: bool) -> Result<ProgressBar> {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(steps)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {per_sec} | {msg}",
        )?
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    Ok(bar)
}

fn bar_message(
    episodes: u64,
    reward: f64,
    cost: f64,
    violation: f64,
    lambdas: &[f64],
    updates: u64,
) -> String {
    format!(
        "ep {episodes} | R {reward:.2} | C {cost:.2} | viol {:.1}% | lambda {} | upd {updates}",
        100.0 * violation,
        lambdas
            .iter()
            .map(|l| format!("{l:.3}"))
            .collect::<Vec<_>>()
            .join(","),
    )
}

fn report(summary: &Summary, path: Option<&PathBuf>) -> Result<()> {
    println!(
        "{} on {} (seed {}): {} episodes, {} env steps, {} updates in {:.1}s",
        summary.algorithm,
        summary.env,
        summary.seed,
        summary.episodes,
        summary.env_steps,
        summary.updates,
        summary.seconds
    );
    println!(
        "  last 10 episodes: reward {:.3}, cost {:.3} (limit {:?}); violation rate {:.1}%",
        summary.mean_reward_last10,
        summary.mean_cost_last10,
        summary.cost_limits,
        100.0 * summary.violation_rate
    );
    if let Some(e) = &summary.eval {
        println!(
            "  evaluation at step {}: reward {:.3}, cost {:.3}, violation rate {:.1}% over {} episodes",
            e.env_step, e.mean_reward, e.mean_cost, 100.0 * e.violation_rate, e.episodes
        );
    }
    if let Some(path) = path {
        std::fs::write(path, serde_json::to_string_pretty(summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The core loop without the service (`--in-process`).
fn train_in_process(args: TrainArgs) -> Result<()> {
    let algo = Algorithm::from_name(&args.algo)?;
    let cfg = resolve_config(&args)?;
    if args.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let steps = cfg.train.steps;
    let mut trainer = Trainer::new(&args.env, algo, cfg)?;
    let bar = progress_bar(steps, args.quiet)?;
    let every = (steps / 200).max(1);
    let summary = trainer.run(every, |p| {
        bar.set_position(p.env_steps);
        bar.set_message(bar_message(
            p.episodes as u64,
            p.mean_reward_last10,
            p.mean_cost_last10,
            p.violation_rate,
            &p.lambdas,
            p.updates,
        ));
    })?;
    bar.finish_and_clear();
    report(&summary, args.summary_json.as_ref())
}

/// The main job through the real service: an in-process server on loopback, the run created
/// over gRPC, N workers streaming to it, progress from `WatchRun`.
async fn train(args: TrainArgs) -> Result<()> {
    let algo = Algorithm::from_name(&args.algo)?;
    let cfg = resolve_config(&args)?;
    if args.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let started = Instant::now();
    let tmp = tempfile::tempdir()?;
    let db = args
        .db
        .clone()
        .unwrap_or_else(|| tmp.path().join("uspc.db"));
    let data_dir = args
        .data_dir
        .clone()
        .unwrap_or_else(|| db.parent().unwrap_or(tmp.path()).join("uspc-data"));
    let server = uspc::server::start(ServeOptions::local(db, data_dir)).await?;
    let url = format!("http://{}", server.grpc_addr);
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("{}-{}-s{}", algo.name(), args.env, cfg.seed));
    let config_toml = toml::to_string(&cfg)?;
    let mut client = worker::connect(&url, None).await?;
    let probe = uspc_core::env::make(&args.env, 0)?;
    let run = client
        .create_run(proto::CreateRunRequest {
            name: name.clone(),
            algorithm: algo.name().to_string(),
            env: Some(worker::env_spec(probe.as_ref())),
            config_toml: config_toml.clone(),
            seed: Some(cfg.seed),
            get_if_exists: false,
        })
        .await
        .map_err(|s| anyhow::anyhow!("creating run {name:?}: {}", s.message()))?
        .into_inner();

    let (cancel_tx, cancel_rx) = watch::channel(false);
    let mut workers = tokio::task::JoinSet::new();
    for i in 0..args.workers.max(1) {
        let opts = WorkerOptions {
            server: url.clone(),
            run: name.clone(),
            env: args.env.clone(),
            algorithm: algo.name().to_string(),
            config_toml: config_toml.clone(),
            seed: cfg.seed,
            num_envs: args.envs_per_worker.max(1),
            steps: None,
            worker_id: format!("train-worker-{i}"),
            worker_index: i as u64,
            evaluate: i == 0,
            token: None,
        };
        workers.spawn(worker::run_worker(opts, cancel_rx.clone()));
    }

    let bar = progress_bar(cfg.train.steps, args.quiet)?;
    let mut watch = client
        .watch_run(proto::WatchRunRequest {
            run: name.clone(),
            interval_ms: 200,
        })
        .await?
        .into_inner();
    let bar_task = {
        let bar = bar.clone();
        tokio::spawn(async move {
            while let Ok(Some(p)) = watch.message().await {
                bar.set_position(p.env_steps);
                bar.set_message(bar_message(
                    p.episodes,
                    p.mean_reward_last10,
                    p.mean_cost_last10,
                    p.violation_rate,
                    &p.lambdas,
                    p.updates,
                ));
            }
        })
    };
    // Workers end on their own at the run's budget (after the final evaluation round).
    let interrupted = tokio::select! {
        r = async {
            while let Some(res) = workers.join_next().await {
                res??;
            }
            Ok::<_, anyhow::Error>(())
        } => { r?; false }
        _ = tokio::signal::ctrl_c() => true,
    };
    let _ = cancel_tx.send(true);
    while let Some(res) = workers.join_next().await {
        res??;
    }
    if !interrupted {
        // The learner finishes its owed updates, checkpoints and stops the run.
        wait_stopped(&mut client, &name).await?;
    }
    bar_task.abort();
    bar.finish_and_clear();
    let final_run = client
        .get_run(proto::RunRef { run: name.clone() })
        .await?
        .into_inner();
    if final_run.status == proto::RunStatus::Failed as i32 {
        anyhow::bail!("run {name:?} failed: {}", final_run.error);
    }
    let eval = last_eval_round(&server, &name, run.id).await?;
    let summary = Summary {
        algorithm: algo.name().to_string(),
        env: args.env.clone(),
        seed: cfg.seed,
        episodes: final_run.episodes as usize,
        mean_reward_last10: final_run.mean_reward_last10,
        mean_cost_last10: final_run.mean_cost_last10,
        violation_rate: final_run.violation_rate,
        env_steps: final_run.env_steps,
        updates: final_run.updates,
        seconds: started.elapsed().as_secs_f64(),
        cost_limits: run
            .env
            .as_ref()
            .map(|e| e.cost_limits.clone())
            .unwrap_or_default(),
        lambdas: final_run.lambdas.clone(),
        eval,
    };
    server.shutdown().await?;
    report(&summary, args.summary_json.as_ref())?;
    if interrupted {
        eprintln!("interrupted: the run was checkpointed and can be resumed with `uspc serve`");
    }
    Ok(())
}

async fn wait_stopped(client: &mut worker::Client, name: &str) -> Result<()> {
    loop {
        let r = client
            .get_run(proto::RunRef { run: name.into() })
            .await?
            .into_inner();
        if r.status != proto::RunStatus::Running as i32 {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The latest evaluation round: the run's last `eval_episodes` evaluation episodes.
async fn last_eval_round(
    server: &uspc::server::RunningServer,
    name: &str,
    run_id: i64,
) -> Result<Option<EvalResult>> {
    let Some(window) = server
        .registry()
        .loaded(name)
        .map(|r| r.shared.data().stats.eval_window)
    else {
        return Ok(None);
    };
    let eps = server
        .registry()
        .store()
        .episodes(run_id, window as u32, Some(true))
        .await?;
    if eps.is_empty() {
        return Ok(None);
    }
    let n = eps.len() as f64;
    Ok(Some(EvalResult {
        env_step: eps.iter().map(|e| e.env_step).max().unwrap_or(0),
        episodes: eps.len(),
        mean_reward: eps.iter().map(|e| e.reward).sum::<f64>() / n,
        mean_cost: eps.iter().map(|e| e.costs.iter().sum::<f64>()).sum::<f64>() / n,
        violation_rate: eps.iter().filter(|e| e.violated).count() as f64 / n,
    }))
}

async fn bench(args: BenchArgs) -> Result<()> {
    let mut s = match args.sizes.as_str() {
        "paper" => uspc::bench::BenchSettings::paper(),
        "small" => uspc::bench::BenchSettings::small(),
        other => anyhow::bail!("unknown sizes {other:?}: paper or small"),
    };
    s.seconds = args.seconds.max(0.1);
    s.ingest_total = args.ingest.max(s.ingest_batch);
    s.act_batch = args.act_batch.max(1);
    s.score_obs = args.score_obs.max(1);
    s.score_k = args.score_k.max(1);
    let r = uspc::bench::run(s).await?;
    println!(
        "networks {:?}, {} critics, obs {}, act {}",
        r.settings.hidden, r.settings.ensemble, r.settings.obs_dim, r.settings.act_dim
    );
    println!(
        "Act, 1 observation:           p50 {:.0} us, p99 {:.0} us ({} calls)",
        r.act_single.p50_us, r.act_single.p99_us, r.act_single.calls
    );
    println!(
        "Act, {} observations:        {:.0} observations/s",
        r.settings.act_batch, r.act_batched_obs_per_sec
    );
    println!(
        "ScoreAction, 1 action:        p50 {:.0} us, p99 {:.0} us ({} calls)",
        r.score_single.p50_us, r.score_single.p99_us, r.score_single.calls
    );
    println!(
        "ScoreAction, {}x{} actions:  {:.0} scored actions/s",
        r.settings.score_obs, r.settings.score_k, r.score_batched_actions_per_sec
    );
    println!(
        "StreamTransitions, {}/batch: {:.0} transitions/s",
        r.settings.ingest_batch, r.ingest_transitions_per_sec
    );
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

async fn serve(args: ServeArgs) -> Result<()> {
    let mut opts = ServeOptions::local(args.db.clone(), args.data_dir.clone());
    opts.grpc = args.grpc;
    opts.http = Some(args.http);
    opts.token = args.token.filter(|t| !t.is_empty());
    opts.checkpoints = CheckpointPolicy {
        every_updates: args.checkpoint_every,
        every: Duration::from_secs(args.checkpoint_secs),
    };
    opts.max_message_bytes = args.max_message_mib.max(1) << 20;
    opts.max_run_bytes = args.max_run_gib.max(1) << 30;
    let server = uspc::server::start(opts).await?;
    println!(
        "uspc serving gRPC on {} and HTTP on {} (database {})",
        server.grpc_addr,
        server
            .http_addr
            .map(|a| a.to_string())
            .unwrap_or_else(|| "-".into()),
        args.db.display()
    );
    server.wait_for(shutdown_signal()).await?;
    eprintln!("uspc: shut down cleanly");
    Ok(())
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

async fn worker(args: WorkerArgs) -> Result<()> {
    if !ENV_NAMES.contains(&args.env.as_str()) {
        anyhow::bail!(
            "unknown environment {:?}; known: {}",
            args.env,
            ENV_NAMES.join(", ")
        );
    }
    let config_toml = match &args.config {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
        None => String::new(),
    };
    let worker_id = args.worker_id.clone().unwrap_or_else(|| {
        let ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0);
        format!("uspc-worker-{}-{ms}", std::process::id())
    });
    let opts = WorkerOptions {
        server: args.server.clone(),
        run: args.run.clone(),
        env: args.env.clone(),
        algorithm: args.algo.clone(),
        config_toml,
        seed: args.seed,
        num_envs: args.num_envs.max(1),
        steps: args.steps,
        worker_id,
        worker_index: 0,
        evaluate: !args.no_eval,
        token: args.token.clone(),
    };
    let (cancel_tx, cancel_rx) = watch::channel(false);
    tokio::spawn(async move {
        shutdown_signal().await;
        let _ = cancel_tx.send(true);
    });
    let r = worker::run_worker(opts, cancel_rx).await?;
    println!(
        "worker done: {} steps, {} training episodes, {} evaluation episodes, {} reconnects",
        r.steps, r.episodes, r.eval_episodes, r.reconnects
    );
    Ok(())
}
