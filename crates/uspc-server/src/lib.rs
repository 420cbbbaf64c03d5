//! # uspc-server: the gRPC service around the learning core
//!
//! A tonic server owns each run's learner (from `uspc-core`), replay buffer and transition
//! log (`uspc-wal`), records runs in the store (`uspc-store`) and starts the dashboard
//! (`uspc-web`) beside it. Candle work runs on the blocking pool or the learner threads,
//! never on a tokio worker.
//!
//! ## Layout
//! - [`service`]: the `uspc.v1.Uspc` service, one room per concern (registry, handlers,
//!   ingest, durability, queries, batching, shield, learner threads; see its doc).
//! - [`server`]: [`server::start`], the gRPC server with health and reflection, token
//!   checks, TLS and the dashboard, and its graceful shutdown.
//! - [`tls`]: PEM files to tonic's and rustls' configurations, for the server and clients.
//! - [`proto`]: the generated messages, server and client (`proto/`, compiled by `build.rs`).
//! - [`codec`]: prost's codec with undecodable requests as INVALID_ARGUMENT.

// The unit tests train learners: linked for the binaries' allocator (mimalloc).
#[cfg(test)]
use uspc_runtime as _;

pub mod codec;
pub mod proto;
pub mod server;
pub mod service;
pub mod tls;
