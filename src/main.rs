//! `uspc`: the command-line edge. Parses arguments, wires the core together and reports; all
//! learning lives in `uspc-core`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use uspc_core::config::{Algorithm, Config};
use uspc_core::env::ENV_NAMES;
use uspc_core::trainer::Trainer;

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
    /// Train one algorithm on one built-in environment, in-process.
    Train(TrainArgs),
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
}

fn main() -> Result<()> {
    uspc_core::runtime::init();
    match Cli::parse().command {
        Command::Train(args) => train(args),
    }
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

fn train(args: TrainArgs) -> Result<()> {
    let algo = Algorithm::from_name(&args.algo)?;
    let cfg = resolve_config(&args)?;
    if args.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let steps = cfg.train.steps;
    let mut trainer = Trainer::new(&args.env, algo, cfg)?;
    let bar = if args.quiet {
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
    let every = (steps / 200).max(1);
    let summary = trainer.run(every, |p| {
        bar.set_position(p.env_steps);
        bar.set_message(format!(
            "ep {} | R {:.2} | C {:.2} | viol {:.1}% | lambda {} | upd {}",
            p.episodes,
            p.mean_reward_last10,
            p.mean_cost_last10,
            100.0 * p.violation_rate,
            p.lambdas
                .iter()
                .map(|l| format!("{l:.3}"))
                .collect::<Vec<_>>()
                .join(","),
            p.updates,
        ));
    })?;
    bar.finish_and_clear();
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
    if let Some(path) = &args.summary_json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
