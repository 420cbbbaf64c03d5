//! # uspc: the binary and its jobs
//!
//! The commands of `uspc` (`src/main.rs`) and the jobs they run, over the library crates:
//! `uspc-core` (learning), `uspc-store` (SQLite), `uspc-wal` (transition log, file-system
//! seam), `uspc-web` (dashboard, report, charts) and `uspc-server` (the gRPC service); the binary
//! links `uspc-runtime`, the process's allocator and thread-pool settings.
//!
//! ## Layout
//! - [`cli`]: the argument types (clap), progress bars, signal handling and printed output.
//! - [`train`]: `uspc train` through a server (its own, or `--server`), with its config layers.
//! - [`worker`]: the built-in environment worker (`uspc worker`, and `train`'s workers).
//! - [`experiment`]: `uspc experiment`: a grid of runs, resumable, with Python workers too.
//! - [`bench`]: `uspc bench`: ingest, concurrency, learning and soak benchmarks.
//! - [`diagnose`]: `uspc diagnose`: what an experiment's runs say about the mechanism.

pub mod bench;
pub mod cli;
pub mod diagnose;
pub mod experiment;
pub mod train;
pub mod worker;
