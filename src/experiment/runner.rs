//! Running an experiment's grid through a real server: up to `parallel` cells at a time,
//! built-in tasks by loopback workers, other environments by the Python worker. A cell whose
//! run has finished is skipped; one whose run was interrupted continues from its checkpoint
//! (the server resumed it at start-up).

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::task::JoinSet;

use super::python::run_python;
use super::spec::{ExperimentSpec, PlannedRun};
use super::ExperimentError;
use crate::train::TrainJob;
use crate::worker::ShieldOptions;
use uspc_store::{RunStatus, Store, StoreError};

/// Where and how to run.
#[derive(Debug, Clone)]
pub struct RunnerOptions {
    /// The server's gRPC URL (`http://host:port`, `https://host:port`).
    pub url: String,
    /// CA certificate (PEM) of an `https://` server; the Python workers get it too.
    pub tls_ca: Option<PathBuf>,
    /// Bearer token of a server that wants one; the Python workers get it in `USPC_TOKEN`.
    pub token: Option<String>,
    /// Cells run at the same time.
    pub parallel: usize,
    /// Where the Python workers' logs go.
    pub log_dir: PathBuf,
    /// Place the Python workers on this Ray cluster (`local` starts one), if any.
    pub ray: Option<RayOptions>,
}

/// Python workers on a Ray cluster: `uspc-worker --ray ADDRESS --workers N`.
#[derive(Debug, Clone, PartialEq)]
pub struct RayOptions {
    /// The cluster's address, or `local`.
    pub address: String,
    /// Worker actors per run.
    pub workers: usize,
}

/// How a cell ended.
#[derive(Debug, Clone, PartialEq)]
pub enum CellOutcome {
    /// Its run collected its budget now.
    Finished,
    /// Its run had finished before this invocation.
    AlreadyFinished,
    /// Its run failed (now or before); the reason.
    Failed(String),
    /// Cancelled before its budget; it continues on the next invocation.
    Interrupted,
}

/// Progress over the whole grid.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GridProgress {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells that have ended (any outcome).
    pub ended: usize,
    /// Of which failed.
    pub failed: usize,
    /// Training steps collected over every cell (each capped at its budget).
    pub steps_done: u64,
    /// The grid's total budget.
    pub steps_total: u64,
    /// Runs in progress.
    pub active: Vec<String>,
}

/// Every cell's outcome, in grid order.
#[derive(Debug, Clone)]
pub struct ExperimentOutcome {
    /// Run name and outcome per cell.
    pub cells: Vec<(String, CellOutcome)>,
}

/// The cells still to run, and the outcomes of those that need no work.
async fn triage(
    store: &Store,
    experiment_id: i64,
    plan: &[PlannedRun],
) -> Result<Vec<Option<CellOutcome>>, ExperimentError> {
    let mut out = Vec::with_capacity(plan.len());
    for p in plan {
        let row = match store.get_run_by_name(&p.run_name).await {
            Ok(row) => row,
            Err(StoreError::NotFound(_)) => {
                out.push(None);
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        store
            .link_experiment_run(experiment_id, row.id, &p.cell)
            .await?;
        out.push(match row.status {
            RunStatus::Stopped => Some(CellOutcome::AlreadyFinished),
            RunStatus::Failed => Some(CellOutcome::Failed(
                "failed in an earlier invocation".into(),
            )),
            RunStatus::Running | RunStatus::Paused => None,
        });
    }
    Ok(out)
}

/// Runs one built-in cell: create (or find) its run, link it, train it to its budget.
async fn run_builtin(
    spec: &ExperimentSpec,
    p: &PlannedRun,
    opts: &RunnerOptions,
    store: &Store,
    experiment_id: i64,
    cancel: watch::Receiver<bool>,
) -> Result<CellOutcome, ExperimentError> {
    let job = TrainJob {
        env: p.cell.env.clone(),
        algorithm: p.algorithm,
        config: p.config.clone(),
        name: p.run_name.clone(),
        workers: spec.workers,
        envs_per_worker: spec.envs_per_worker,
        attach: true,
        shield: ShieldOptions {
            mode: spec.shield,
            compare: spec.shield_compare,
        },
        tls_ca: opts.tls_ca.clone(),
        token: opts.token.clone(),
    };
    let mut client = job.connect(&opts.url).await?;
    let run = job.create(&mut client).await?;
    store
        .link_experiment_run(experiment_id, run.id, &p.cell)
        .await?;
    let outcome = job
        .train(client, &run, &opts.url, store, |_| {}, cancel)
        .await?;
    Ok(if outcome.interrupted {
        CellOutcome::Interrupted
    } else {
        CellOutcome::Finished
    })
}

async fn run_cell(
    ctx: Arc<Context>,
    i: usize,
    cancel: watch::Receiver<bool>,
) -> (usize, CellOutcome) {
    let Context {
        spec,
        plan,
        opts,
        store,
        experiment_id,
    } = &*ctx;
    let p = &plan[i];
    // Both kinds of cell take the same arguments; only who runs the workers differs.
    let r = if p.builtin {
        run_builtin(spec, p, opts, store, *experiment_id, cancel).await
    } else {
        run_python(spec, p, opts, store, *experiment_id, cancel).await
    };
    let outcome = r.unwrap_or_else(|e| CellOutcome::Failed(e.to_string()));
    if let CellOutcome::Failed(why) = &outcome {
        tracing::error!(run = %p.run_name, %why, "experiment cell failed");
    }
    (i, outcome)
}

/// What every cell task shares.
struct Context {
    spec: ExperimentSpec,
    plan: Vec<PlannedRun>,
    opts: RunnerOptions,
    store: Store,
    experiment_id: i64,
}

/// Runs `spec` against the server at `opts.url` whose record is `store`, calling
/// `on_progress` about twice a second, until every cell has ended or `cancel` turns true.
pub async fn run(
    spec: &ExperimentSpec,
    store: &Store,
    opts: &RunnerOptions,
    mut on_progress: impl FnMut(&GridProgress),
    cancel: watch::Receiver<bool>,
) -> Result<ExperimentOutcome, ExperimentError> {
    let plan = spec.plan()?;
    let spec_json = serde_json::to_value(spec).map_err(|e| ExperimentError::Spec(e.to_string()))?;
    let experiment_id = store.upsert_experiment(&spec.name, &spec_json).await?.id;
    let mut outcomes = triage(store, experiment_id, &plan).await?;
    let ctx = Arc::new(Context {
        spec: spec.clone(),
        plan,
        opts: opts.clone(),
        store: store.clone(),
        experiment_id,
    });
    // Cells start in grid order: `parallel` tasks each take the next waiting cell from one
    // queue (tasks racing for a semaphore would start them in whatever order they are polled).
    let waiting: VecDeque<usize> = (0..outcomes.len())
        .filter(|&i| outcomes[i].is_none())
        .collect();
    let queue = Arc::new(Mutex::new(waiting));
    let (done_tx, mut done_rx) = mpsc::unbounded_channel();
    let mut tasks = JoinSet::new();
    for _ in 0..opts.parallel.max(1) {
        let (ctx, queue, cancel, done) =
            (ctx.clone(), queue.clone(), cancel.clone(), done_tx.clone());
        tasks.spawn(async move {
            loop {
                let next = queue.lock().ok().and_then(|mut q| q.pop_front());
                let Some(i) = next else { break };
                let outcome = if *cancel.borrow() {
                    (i, CellOutcome::Interrupted)
                } else {
                    run_cell(ctx.clone(), i, cancel.clone()).await
                };
                if done.send(outcome).is_err() {
                    break;
                }
            }
        });
    }
    drop(done_tx);
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tokio::select! {
            done = done_rx.recv() => match done {
                Some((i, o)) => outcomes[i] = Some(o),
                None => break,
            },
            _ = tick.tick() => on_progress(&progress(&ctx, &outcomes).await?),
        }
    }
    while let Some(joined) = tasks.join_next().await {
        joined.map_err(|e| ExperimentError::Task(e.to_string()))?;
    }
    on_progress(&progress(&ctx, &outcomes).await?);
    let cells = ctx
        .plan
        .iter()
        .zip(outcomes)
        .map(|(p, o)| (p.run_name.clone(), o.unwrap_or(CellOutcome::Interrupted)))
        .collect();
    Ok(ExperimentOutcome { cells })
}

/// The grid's progress from the record: each linked run's steps as last written by its
/// learner (a cell's run is linked as soon as it exists).
async fn progress(
    ctx: &Context,
    outcomes: &[Option<CellOutcome>],
) -> Result<GridProgress, ExperimentError> {
    let steps: HashMap<String, (u64, RunStatus)> = ctx
        .store
        .experiment_runs(ctx.experiment_id)
        .await?
        .into_iter()
        .map(|r| (r.run.name, (r.run.env_steps, r.run.status)))
        .collect();
    let mut g = GridProgress {
        cells: ctx.plan.len(),
        ..Default::default()
    };
    for (p, o) in ctx.plan.iter().zip(outcomes) {
        let budget = p.config.train.steps;
        g.steps_total += budget;
        let (done, status) = steps
            .get(&p.run_name)
            .copied()
            .unwrap_or((0, RunStatus::Running));
        g.steps_done += done.min(budget);
        match o {
            Some(CellOutcome::Failed(_)) => {
                g.ended += 1;
                g.failed += 1;
            }
            Some(_) => g.ended += 1,
            None if steps.contains_key(&p.run_name) && status == RunStatus::Running => {
                g.active.push(p.run_name.clone())
            }
            None => {}
        }
    }
    Ok(g)
}
