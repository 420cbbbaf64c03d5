//! The `uspc` service layers around the learning core (`uspc-core`): the gRPC service with its
//! per-run learner threads, the SQLite store, and the built-in environment worker.

pub mod bench;
pub mod proto;
pub mod server;
pub mod service;
pub mod store;
pub mod web;
pub mod worker;
