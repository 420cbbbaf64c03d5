//! The `uspc` service layers around the learning core (`uspc-core`): the gRPC service with its
//! per-run learner threads, the SQLite store, the web dashboard and the built-in environment worker.

pub mod access_limit;
pub mod bench;
pub mod cli;
pub mod codec;
pub mod csv_safe;
pub mod dashboard;
pub mod diagnose;
pub mod experiment;
pub mod proto;
pub mod report;
pub mod server;
pub mod service;
pub mod store;
pub mod tls;
pub mod train;
pub mod vfs;
pub mod wal;
pub mod worker;
