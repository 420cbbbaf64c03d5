//! What the command line prints: the training progress bar and the end-of-run summary.

use std::path::PathBuf;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use uspc_core::trainer::Summary;

use crate::experiment::{CellOutcome, ExperimentOutcome, GridProgress};

/// Errors of writing the report.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The bar's template.
    #[error("progress bar: {0}")]
    Template(#[from] indicatif::style::TemplateError),
    /// Writing the summary file.
    #[error("writing {path}: {err}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        err: std::io::Error,
    },
    /// Encoding the summary.
    #[error("summary json: {0}")]
    Json(#[from] serde_json::Error),
}

/// The training progress bar (hidden when `quiet`).
pub fn progress_bar(steps: u64, quiet: bool) -> Result<ProgressBar, OutputError> {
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

/// The bar's message: episodes, recent reward and cost, violation rate, multipliers.
pub fn bar_message(
    episodes: u64,
    reward: f64,
    cost: f64,
    violation: f64,
    lambdas: &[f64],
) -> String {
    let lambdas: Vec<String> = lambdas.iter().map(|l| format!("{l:.3}")).collect();
    format!(
        "ep {episodes} | R {reward:.2} | C {cost:.2} | viol {:.1}% | lambda {}",
        100.0 * violation,
        lambdas.join(",")
    )
}

/// Prints a run's summary, and writes it as JSON to `path` when given.
pub fn report(s: &Summary, path: Option<&PathBuf>) -> Result<(), OutputError> {
    println!(
        "{} on {} (seed {}): {} episodes, {} env steps, {} updates in {:.1}s",
        s.algorithm, s.env, s.seed, s.episodes, s.env_steps, s.updates, s.seconds
    );
    println!(
        "  last 10 episodes: reward {:.3}, cost {:.3} (limit {:?}); violation rate {:.1}%",
        s.mean_reward_last10,
        s.mean_cost_last10,
        s.cost_limits,
        100.0 * s.violation_rate
    );
    if let Some(e) = &s.eval {
        println!(
            "  evaluation at step {}: reward {:.3}, cost {:.3}, violation rate {:.1}% over {} episodes",
            e.env_step, e.mean_reward, e.mean_cost, 100.0 * e.violation_rate, e.episodes
        );
    }
    if let Some(path) = path {
        std::fs::write(path, serde_json::to_string_pretty(s)?).map_err(|err| {
            OutputError::Write {
                path: path.clone(),
                err,
            }
        })?;
    }
    Ok(())
}

/// The experiment's progress bar, over the grid's total step budget.
pub fn grid_bar(quiet: bool) -> Result<ProgressBar, OutputError> {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(1)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps | {msg}",
        )?
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    Ok(bar)
}

/// Shows `g` on the experiment's bar.
pub fn show_grid(bar: &ProgressBar, g: &GridProgress) {
    bar.set_length(g.steps_total.max(1));
    bar.set_position(g.steps_done);
    let active = match g.active.as_slice() {
        [] => String::new(),
        [one] => format!(" | {one}"),
        [one, rest @ ..] => format!(" | {one} (+{})", rest.len()),
    };
    bar.set_message(format!(
        "{}/{} runs done, {} failed{active}",
        g.ended, g.cells, g.failed
    ));
}

/// Prints each cell's outcome; the number that failed.
pub fn print_cells(o: &ExperimentOutcome) -> usize {
    let mut failed = 0;
    for (name, outcome) in &o.cells {
        let what = match outcome {
            CellOutcome::Finished => "finished".to_string(),
            CellOutcome::AlreadyFinished => "finished earlier".to_string(),
            CellOutcome::Interrupted => {
                "interrupted (continues on the next invocation)".to_string()
            }
            CellOutcome::Failed(why) => {
                failed += 1;
                format!("FAILED: {why}")
            }
        };
        println!("{name}: {what}");
    }
    failed
}
