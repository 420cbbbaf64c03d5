//! The gRPC service around the learning core. One room per concern:
//!
//! - [`registry`]: the run lifecycle ([`Registry`] of [`registry::RunHandle`]s: create, resume
//!   from checkpoints at start-up, commands, shutdown);
//! - [`grpc`]: the `uspc.v1.Uspc` handlers ([`UspcService`]), thin;
//! - [`ingest`]: `StreamTransitions` (pacing, validation, all-or-nothing apply, acks);
//! - [`durable`]: the ingest state checkpoints keep and the transition log's replay at
//!   start-up (exactly-once across crashes); [`fsck`]: the check that a run's checkpoint
//!   files and log are whole (`uspc fsck`);
//! - [`query`]: `Act` and `ScoreAction` on the published snapshot, checked;
//! - [`batching`]: cross-worker batching: concurrent `Act` / `ScoreAction` calls of a run
//!   answered by one pass on its gathering thread;
//! - [`filter`]: `FilterAction`, the certified-action filter (shield) on the same snapshot;
//! - [`episode_replay`]: `PutReplay`, evaluation episodes' trajectories checked, written as
//!   files and recorded, with their retention;
//! - [`episode_media`]: `PutEpisodeMedia`, evaluation episodes' videos streamed to a
//!   temporary file, checked as they arrive, renamed into place and recorded, with the same
//!   retention;
//! - [`learner_thread`]: the per-run OS thread that trains, publishes and checkpoints;
//! - [`run`]: [`run::LiveRun`], the state handlers and the learner thread share;
//! - [`plan`]: `CreateRun` → [`plan::RunPlan`], validated before anything is allocated;
//! - [`convert`]: every mapping to and from wire messages;
//! - [`error`]: [`ServiceError`] and its one mapping to gRPC statuses.
//!
//! The run types, from the wire inwards: a `RunRow` is the stored record (SQLite), a
//! `RunPlan` what a run was created with, a `LiveRun` a run held in memory, an
//! `IngestState` the part of it behind the ingest lock, a `RunHandle` a `LiveRun` plus its
//! learner thread.
//!
//! Candle work (building learners, inference, updates) runs on the blocking pool or the
//! learner threads, never on a tokio worker.

pub mod batching;
pub mod convert;
pub mod durable;
pub mod episode_media;
pub mod episode_replay;
pub mod error;
pub mod filter;
pub mod fsck;
pub mod grpc;
pub mod ingest;
pub mod learner_thread;
pub mod plan;
pub mod query;
pub mod registry;
pub mod run;
#[cfg(test)]
mod sim_tests;
#[cfg(test)]
pub(crate) mod testutil;

pub use self::error::{ServiceError, ServiceResult};
pub use self::grpc::UspcService;
pub use self::registry::{Registry, ServiceConfig};
