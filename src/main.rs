//! `uspc`: the command-line edge. Parses arguments (`uspc::cli`), dispatches to the library
//! and reports; anyhow lives only here.

use std::path::Path;

use anyhow::{Context, Result};
use clap::Parser;
use uspc::cli::{bar_message, ctrl_c_watch, progress_bar, report, shutdown_signal};
use uspc::cli::{grid_bar, print_cells, show_grid};
use uspc::cli::{
    BenchArgs, Cli, Command, DiagnoseArgs, ExperimentArgs, FsckArgs, ServeArgs, TrainArgs,
    WorkerArgs,
};
use uspc::cli::{ExportArgs, ReportArgs};
use uspc::experiment::{run as run_experiment, ExperimentSpec, RayOptions, RunnerOptions};
use uspc::train::{annotated_config, resolve_config, ConfigLayers, TrainJob};
use uspc_core::config::{Algorithm, Config};
use uspc_core::env::ENV_NAMES;
use uspc_core::trainer::Trainer;
use uspc_server::server::ServeOptions;
use uspc_store::Store;

fn main() -> Result<()> {
    let cli = Cli::parse();
    // Before any thread exists: the pool size is read once, at the pool's first use.
    uspc_runtime::init_with_threads(cli.threads);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("USPC_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match cli.command {
        Command::Train(args) if args.in_process => train_in_process(args),
        Command::Train(args) => runtime()?.block_on(train(args)),
        Command::Serve(args) => runtime()?.block_on(serve(args)),
        Command::Worker(args) => runtime()?.block_on(worker(args)),
        Command::Bench(args) => runtime()?.block_on(bench(args)),
        Command::Experiment(args) => runtime()?.block_on(experiment(args)),
        Command::Report(args) => runtime()?.block_on(report_cmd(args)),
        Command::Diagnose(args) => runtime()?.block_on(diagnose_cmd(args)),
        Command::Fsck(args) => runtime()?.block_on(fsck_cmd(args)),
        Command::Export(args) => runtime()?.block_on(export_cmd(args)),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

/// The layers of `args`' config; `file` holds the `--config` file's name and text.
fn layers<'a>(args: &'a TrainArgs, file: Option<(&'a str, &'a str)>) -> Result<ConfigLayers<'a>> {
    Ok(ConfigLayers {
        file,
        steps: args.steps,
        seed: args.seed,
        ..ConfigLayers::new(&args.env, args.algo, args.preset)
    })
}

/// The `--config` file's name and text, if one was given.
fn config_file(args: &TrainArgs) -> Result<Option<(String, String)>> {
    args.config
        .as_deref()
        .map(|p| Ok((p.display().to_string(), read(p)?)))
        .transpose()
}

fn config_of(args: &TrainArgs) -> Result<Config> {
    let file = config_file(args)?;
    let file = file.as_ref().map(|(l, t)| (l.as_str(), t.as_str()));
    resolve_config(&layers(args, file)?).with_context(|| match &args.config {
        Some(p) => format!("config for {} (with {})", args.env, p.display()),
        None => format!("config for {}", args.env),
    })
}

/// The resolved config as TOML, each value commented with where it came from.
fn print_config(args: &TrainArgs) -> Result<()> {
    let file = config_file(args)?;
    let file = file.as_ref().map(|(l, t)| (l.as_str(), t.as_str()));
    print!("{}", annotated_config(&layers(args, file)?)?);
    Ok(())
}

/// The core loop without the service (`--in-process`).
fn train_in_process(args: TrainArgs) -> Result<()> {
    let algo = args.algo;
    let cfg = config_of(&args)?;
    if args.print_config {
        return print_config(&args);
    }
    let bar = progress_bar(cfg.train.steps, args.quiet)?;
    let every = (cfg.train.steps / 200).max(1);
    let mut trainer = Trainer::new(&args.env, algo, cfg)?;
    let summary = trainer.run(every, |p| {
        bar.set_position(p.env_steps);
        let (r, c) = (p.mean_reward_last10, p.mean_cost_last10);
        let msg = bar_message(p.episodes as u64, r, c, p.violation_rate, &p.lambdas);
        bar.set_message(format!("{msg} | upd {}", p.updates));
    })?;
    bar.finish_and_clear();
    Ok(report(&summary, args.summary_json.as_ref())?)
}

/// The main job through the real service: an in-process server on loopback, the run created
/// over gRPC, N workers streaming to it, progress from `WatchRun`.
async fn train(args: TrainArgs) -> Result<()> {
    let algorithm = args.algo;
    let config = config_of(&args)?;
    if args.print_config {
        return print_config(&args);
    }
    let tmp = tempfile::tempdir()?;
    let db = args
        .db
        .clone()
        .unwrap_or_else(|| tmp.path().join("uspc.db"));
    let data_dir = (args.data_dir.clone())
        .unwrap_or_else(|| db.parent().unwrap_or(tmp.path()).join("uspc-data"));
    let server = uspc_server::server::start(ServeOptions::local(db, data_dir)).await?;
    let job = TrainJob {
        name: (args.name.clone())
            .unwrap_or_else(|| TrainJob::default_name(algorithm, &args.env, config.seed)),
        env: args.env.clone(),
        algorithm,
        workers: args.workers,
        envs_per_worker: args.envs_per_worker,
        attach: false,
        shield: Default::default(),
        tls_ca: None,
        token: None,
        config,
    };
    let bar = progress_bar(job.config.train.steps, args.quiet)?;
    let b = bar.clone();
    let on_progress = move |p: &uspc_server::proto::Progress| {
        b.set_position(p.env_steps);
        let (r, c) = (p.mean_reward_last10, p.mean_cost_last10);
        let msg = bar_message(p.episodes, r, c, p.violation_rate, &p.lambdas);
        b.set_message(format!("{msg} | upd {}", p.updates));
    };
    let url = format!("http://{}", server.grpc_addr);
    let store = server.registry().store();
    let outcome = job.run(&url, store, on_progress, ctrl_c_watch()).await;
    bar.finish_and_clear();
    server.shutdown().await?;
    let outcome = outcome?;
    report(&outcome.summary, args.summary_json.as_ref())?;
    if outcome.interrupted {
        eprintln!("interrupted: the run was checkpointed and can be resumed with `uspc serve`");
    }
    Ok(())
}

/// An experiment's grid through a server this process starts (or the one `--server` names).
async fn experiment(args: ExperimentArgs) -> Result<()> {
    let spec = ExperimentSpec::parse(&read(&args.file)?)?;
    let server = match &args.server {
        Some(_) => None,
        None => Some(uspc_server::server::start(args.server_options()).await?),
    };
    let (url, store) = match (&server, &args.server) {
        (Some(s), _) => (
            format!("http://{}", s.grpc_addr),
            s.registry().store().clone(),
        ),
        (None, Some(url)) => (url.clone(), Store::open(&args.db).await?),
        (None, None) => unreachable!("a server was started"),
    };
    let opts = RunnerOptions {
        url,
        tls_ca: args.tls_ca.clone(),
        token: args.token.clone().filter(|t| !t.is_empty()),
        parallel: args.parallel,
        log_dir: args.data_dir.join("experiment-logs"),
        ray: args.ray.clone().map(|address| RayOptions {
            address,
            workers: args.ray_workers.max(1),
        }),
    };
    let bar = grid_bar(args.quiet)?;
    let outcome =
        run_experiment(&spec, &store, &opts, |g| show_grid(&bar, g), ctrl_c_watch()).await;
    bar.finish_and_clear();
    if let Some(s) = server {
        s.shutdown().await?;
    }
    let failed = print_cells(&outcome?);
    if failed > 0 {
        anyhow::bail!("{failed} run(s) of experiment {:?} failed", spec.name);
    }
    Ok(())
}

async fn bench(args: BenchArgs) -> Result<()> {
    let json = if let Some(url) = &args.ingest_server {
        let settings = args.settings()?;
        let r = uspc::bench::ingest::remote(url, &settings).await?;
        println!("{r}");
        serde_json::to_string_pretty(&r)?
    } else if !args.concurrent.is_empty() {
        let settings = args.settings()?;
        let on = uspc_server::service::batching::Batching {
            wait: std::time::Duration::from_micros(args.infer_batch_wait_us),
            ..Default::default()
        };
        let r = match args.concurrent_servers.as_slice() {
            [] => uspc::bench::concurrent::run(settings, &args.concurrent, on).await?,
            [off, on] => {
                uspc::bench::concurrent::remote(settings, &args.concurrent, off, on).await?
            }
            _ => anyhow::bail!("--concurrent-servers takes two URLs: OFF_URL,ON_URL"),
        };
        println!("{r}");
        serde_json::to_string_pretty(&r)?
    } else if args.learn {
        let settings = args.learn_settings()?;
        let r = uspc::bench::learn::run(settings).await?;
        println!("{r}");
        serde_json::to_string_pretty(&r)?
    } else if let Some(secs) = args.soak {
        let mut settings = uspc::bench::soak::SoakSettings::new(secs);
        settings.clients = args.soak_clients;
        settings.scorers = args.soak_scorers;
        let r = uspc::bench::soak::run(settings).await?;
        println!("{r}");
        serde_json::to_string_pretty(&r)?
    } else {
        let settings = args.settings()?;
        let r = uspc::bench::run(settings).await?;
        println!("{r}");
        serde_json::to_string_pretty(&r)?
    };
    if let Some(p) = &args.json {
        std::fs::write(p, json).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

async fn serve(args: ServeArgs) -> Result<()> {
    let server = uspc_server::server::start(args.options()).await?;
    let http = server.http_addr.map(|a| a.to_string());
    println!(
        "uspc serving gRPC on {} and HTTP on {} (database {})",
        server.grpc_addr,
        http.as_deref().unwrap_or("-"),
        args.db.display()
    );
    server.wait_for(shutdown_signal()).await?;
    eprintln!("uspc: shut down cleanly");
    Ok(())
}

async fn worker(args: WorkerArgs) -> Result<()> {
    if !ENV_NAMES.contains(&args.env.as_str()) {
        let known = ENV_NAMES.join(", ");
        anyhow::bail!("unknown environment {:?}; known: {known}", args.env);
    }
    let config_toml = args.config.as_deref().map(read).transpose()?;
    let opts = args.options(config_toml.unwrap_or_default());
    let r = uspc::worker::run_worker(opts, ctrl_c_watch()).await?;
    println!(
        "worker done: {} steps, {} training episodes, {} evaluation episodes, {} reconnects",
        r.steps, r.episodes, r.eval_episodes, r.reconnects
    );
    Ok(())
}

/// `uspc report`: reads the experiment, writes the files, prints the summary table.
async fn report_cmd(args: ReportArgs) -> Result<()> {
    let store = open_existing_store(&args.db).await?;
    let data = uspc_web::report::load(&store, &args.name, Algorithm::base_of_name)
        .await
        .with_context(|| format!("reading experiment {:?}", args.name))?;
    let out = args.out.clone();
    let written =
        tokio::task::spawn_blocking(move || uspc_web::report::write(&data, &out)).await??;
    print!("{}", uspc_web::report::summary_table(&written.analysis));
    println!(
        "\nwrote {} files to {}",
        written.files.len(),
        args.out.display()
    );
    Ok(())
}

async fn export_cmd(args: ExportArgs) -> Result<()> {
    let store = open_existing_store(&args.db).await?;
    let target = uspc_export::Target::resolve(&store, &args.name).await?;
    let opts = uspc_export::ExportOptions {
        dir: args.tensorboard.clone(),
        follow: args.follow,
        poll: std::time::Duration::from_secs(2),
    };
    let summary = tokio::select! {
        r = uspc_export::export_tensorboard(&store, &target, &opts) => r?,
        () = shutdown_signal() => {
            println!("stopped; every event written so far is in {}", args.tensorboard.display());
            return Ok(());
        }
    };
    println!(
        "wrote {} events of {} runs to {} (tensorboard --logdir {})",
        summary.events,
        summary.runs,
        args.tensorboard.display(),
        args.tensorboard.display()
    );
    Ok(())
}

/// The store of a database that must exist already (the commands that only read results).
async fn open_existing_store(db: &Path) -> Result<Store> {
    if !db.exists() {
        anyhow::bail!("no database at {}", db.display());
    }
    Store::open(db)
        .await
        .with_context(|| format!("opening {}", db.display()))
}

async fn fsck_cmd(args: FsckArgs) -> Result<()> {
    let store = open_existing_store(&args.db).await?;
    let recorded = store.data_dir().await?;
    let data_dir = match (&args.data_dir, &recorded) {
        (Some(d), _) => {
            std::fs::canonicalize(d).with_context(|| format!("data directory {}", d.display()))?
        }
        (None, Some(d)) => d.clone(),
        (None, None) => anyhow::bail!("the database records no data directory: pass --data-dir"),
    };
    if recorded.as_ref().is_some_and(|r| *r != data_dir) {
        println!(
            "note: the database keeps its files in {}; checking {} (start the server there \
             with --move-data-dir if the files were moved)",
            recorded
                .as_ref()
                .map(|r| r.display().to_string())
                .unwrap_or_default(),
            data_dir.display()
        );
    }
    let checks = uspc_server::service::fsck::check_all(&store, &data_dir).await?;
    let damaged = checks.iter().filter(|c| !c.is_whole()).count();
    for c in &checks {
        print!("{c}");
    }
    println!(
        "{} runs checked in {}: {} whole, {damaged} damaged",
        checks.len(),
        data_dir.display(),
        checks.len() - damaged
    );
    if damaged > 0 {
        anyhow::bail!("{damaged} runs have missing or damaged files (above)");
    }
    Ok(())
}

async fn diagnose_cmd(args: DiagnoseArgs) -> Result<()> {
    let store = open_existing_store(&args.db).await?;
    let loaded = uspc::diagnose::load(&store, &args.name)
        .await
        .with_context(|| format!("reading experiment {:?}", args.name))?;
    for (run, why) in &loaded.skipped {
        eprintln!("skipped {run}: {why}");
    }
    let opts = uspc_core::diagnose::DiagnoseOptions {
        episodes: args.episodes,
        states_per_episode: args.states,
        uniform_actions: args.uniform_actions,
        horizon: args.horizon,
        seed: 0,
    };
    let (rows, certified) = tokio::task::spawn_blocking(move || {
        let rows = uspc::diagnose::measure(&loaded, &opts)?;
        Ok::<_, uspc::diagnose::DiagnoseError>((rows, uspc::diagnose::measure_certified(&loaded)?))
    })
    .await??;
    print!("{}", uspc::diagnose::table(&rows));
    print!("{}", uspc::diagnose::certified_table(&certified));
    if let Some(out) = &args.out {
        let files = uspc::diagnose::write(&rows, &certified, out)?;
        println!("\nwrote {} files to {}", files.len(), out.display());
    }
    Ok(())
}
