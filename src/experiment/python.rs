//! Cells on Gymnasium or Safety-Gymnasium environments: the Python worker (`uspc-worker`)
//! creates (or attaches to) the run with its environment's spec and streams to it; this side
//! links the run, waits for the worker, then for the learner to finish the owed updates.

use std::process::Stdio;
use std::time::Duration;

use tokio::process::Command;
use tokio::sync::watch;

use super::runner::{CellOutcome, RunnerOptions};
use super::spec::{ExperimentSpec, PlannedRun};
use super::ExperimentError;
use uspc_store::{RunStatus, Store, StoreError};

/// How often the run's row is polled while the worker runs.
const POLL: Duration = Duration::from_millis(250);

/// `host:port` of a `http://host:port` URL, as the Python worker takes it.
fn host_port(url: &str) -> &str {
    url.trim_start_matches("http://")
        .trim_start_matches("https://")
        .trim_end_matches('/')
}

fn file_name(run_name: &str) -> String {
    run_name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The worker's command line for a cell with `remaining` training steps to collect.
fn command(
    spec: &ExperimentSpec,
    p: &PlannedRun,
    opts: &RunnerOptions,
    config_path: &std::path::Path,
    remaining: u64,
) -> Command {
    let t = &p.config.train;
    let mut cmd = Command::new(&spec.python.command);
    cmd.arg("--server")
        .arg(host_port(&opts.url))
        .args([
            "--run",
            &p.run_name,
            "--env",
            &p.cell.env,
            "--algo",
            &p.cell.algorithm,
        ])
        .arg("--config")
        .arg(config_path)
        .args(["--seed", &p.cell.seed.to_string()])
        .args(["--steps", &remaining.to_string()])
        .args(["--num-envs", &spec.python.num_envs.to_string()])
        .args(["--eval-every", &t.eval_every.to_string()])
        .args(["--eval-episodes", &t.eval_episodes.to_string()])
        .args(["--shield", &spec.shield.to_string()]);
    if spec.shield_compare {
        cmd.arg("--shield-compare");
    }
    // With a CA the worker takes the bare host:port as TLS, as `uspc worker` does.
    if let Some(ca) = &opts.tls_ca {
        cmd.arg("--tls-ca").arg(ca);
    }
    // In the environment, not the command line, where other users' `ps` would show it.
    if let Some(token) = &opts.token {
        cmd.env("USPC_TOKEN", token);
    }
    if let Some(ray) = &opts.ray {
        cmd.args(["--ray", &ray.address])
            .args(["--workers", &ray.workers.to_string()]);
    }
    cmd.args(&spec.python.args)
        .stdin(Stdio::null())
        .kill_on_drop(true);
    cmd
}

/// Links the run once the worker has created it; true when linked.
async fn try_link(
    store: &Store,
    experiment_id: i64,
    p: &PlannedRun,
) -> Result<bool, ExperimentError> {
    match store.get_run_by_name(&p.run_name).await {
        Ok(row) => {
            store
                .link_experiment_run(experiment_id, row.id, &p.cell)
                .await?;
            Ok(true)
        }
        Err(StoreError::NotFound(_)) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// Runs one cell through the Python worker.
pub async fn run_python(
    spec: &ExperimentSpec,
    p: &PlannedRun,
    opts: &RunnerOptions,
    store: &Store,
    experiment_id: i64,
    mut cancel: watch::Receiver<bool>,
) -> Result<CellOutcome, ExperimentError> {
    let done = match store.get_run_by_name(&p.run_name).await {
        Ok(row) => row.env_steps,
        Err(StoreError::NotFound(_)) => 0,
        Err(e) => return Err(e.into()),
    };
    let remaining = p.config.train.steps.saturating_sub(done);
    std::fs::create_dir_all(&opts.log_dir)?;
    let base = opts.log_dir.join(file_name(&p.run_name));
    let config_path = base.with_extension("toml");
    let config = toml::to_string(&p.config).map_err(|e| ExperimentError::Spec(e.to_string()))?;
    std::fs::write(&config_path, config)?;
    let log = std::fs::File::create(base.with_extension("log"))?;
    let mut child = command(spec, p, opts, &config_path, remaining.max(1))
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .map_err(|e| ExperimentError::Spec(format!("starting {:?}: {e}", spec.python.command)))?;
    let mut linked = false;
    let status = loop {
        tokio::select! {
            s = child.wait() => break s?,
            _ = tokio::time::sleep(POLL) => {}
            _ = cancel.changed() => {
                let _ = child.start_kill();
                let _ = child.wait().await;
                return Ok(CellOutcome::Interrupted);
            }
        }
        if !linked {
            linked = try_link(store, experiment_id, p).await?;
        }
    };
    if !(linked || try_link(store, experiment_id, p).await?) {
        return Ok(CellOutcome::Failed(format!(
            "the worker exited ({status}) without creating the run; see {}",
            base.with_extension("log").display()
        )));
    }
    if !status.success() {
        return Ok(CellOutcome::Failed(format!(
            "the worker exited with {status}; see {}",
            base.with_extension("log").display()
        )));
    }
    wait_finished(store, &p.run_name, &mut cancel).await
}

/// Waits for the learner to do its owed updates and stop the run at its budget.
async fn wait_finished(
    store: &Store,
    name: &str,
    cancel: &mut watch::Receiver<bool>,
) -> Result<CellOutcome, ExperimentError> {
    loop {
        let row = store.get_run_by_name(name).await?;
        match row.status {
            RunStatus::Stopped => return Ok(CellOutcome::Finished),
            RunStatus::Failed => return Ok(CellOutcome::Failed("the learner failed".into())),
            RunStatus::Running | RunStatus::Paused => {}
        }
        tokio::select! {
            _ = tokio::time::sleep(POLL) => {}
            _ = cancel.changed() => return Ok(CellOutcome::Interrupted),
        }
    }
}
