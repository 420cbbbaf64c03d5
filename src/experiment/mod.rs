//! `uspc experiment FILE.toml`: a grid of runs (environments × algorithms × variants × seeds)
//! through the real service, tagged with the experiment in the store so that `uspc report`
//! and the dashboard can compare them seed by seed.
//!
//! `spec.rs` parses and plans the grid, `runner.rs` runs it (resuming what was interrupted),
//! `python.rs` drives cells whose environments live in Python.

mod python;
mod runner;
mod spec;

pub use self::runner::{
    run, CellOutcome, ExperimentOutcome, GridProgress, RayOptions, RunnerOptions,
};
pub use self::spec::{ExperimentSpec, PlannedRun, PythonWorker, BASE_VARIANT};

use crate::train::TrainError;
use crate::worker::WorkerError;
use uspc_store::StoreError;

/// What can stop an experiment (a cell that fails only fails its cell).
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// The experiment file is malformed or plans a bad run.
    #[error("experiment file: {0}")]
    Spec(String),
    /// A config layer was refused.
    #[error("{0}")]
    Core(#[from] uspc_core::Error),
    /// The record.
    #[error("store: {0}")]
    Store(#[from] StoreError),
    /// A run's training.
    #[error("{0}")]
    Train(#[from] TrainError),
    /// Connecting to the server.
    #[error("{0}")]
    Worker(#[from] WorkerError),
    /// Files of the Python workers.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// A cell's task panicked.
    #[error("cell task: {0}")]
    Task(String),
}
