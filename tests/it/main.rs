//! The `uspc` package's integration tests, one binary: each module used to be its own test
//! binary, and linking candle, tonic, axum and sqlx into each was most of CI's build time.
//!
//! - `service`: the gRPC service over loopback, real SQLite files; `bad_input`: every refusal,
//!   table-driven. `common` has the `TestApp` harness.
//! - `restart`: `uspc serve` child processes killed, restarted, shut down by SIGTERM;
//!   `chaos`: kill -9 at random points under a streaming client, exactly-once afterwards;
//!   `durability`: the transition log, checkpoint retention and resends over restarts.
//! - `dashboard`: the axum router; `access`: its Host allowlist and login over real sockets,
//!   and the per-address budget of wrong tokens it shares with gRPC;
//!   `browser`: the dashboard in headless Chromium.
//! - `store`: the SQLite store; `cli`: the binary as a user runs it.
//! - `experiment`: grids of runs through the service, killed and resumed; `report`: the
//!   results report of an experiment (files, CLI, dashboard pages).
//! - `tls`: TLS on both ports over real sockets, with and without the CA, with the token;
//!   bad PEM files at start-up; `uspc worker --tls-ca`.
//! - `shield`: `FilterAction` against `ScoreAction`, and a shielded worker's episode records.
//! - `replays`: episode replays (`PutReplay`): what the worker keeps of each evaluation round,
//!   the files, refusals, re-sent uploads and retention.
//! - `media`: episode videos (`PutEpisodeMedia`): chunked uploads, refusals and cut streams
//!   that leave nothing, the token, re-sent uploads, retention, and the dashboard's video
//!   routes (byte ranges, 404s, damaged files).
//! - `batching`: concurrent `Act` / `ScoreAction` calls gathered into shared passes, each
//!   answer against the same call to a server that answers alone.
//! - `onpolicy`: on-policy runs: epochs of one version's transitions, stale ones counted,
//!   safety queries refused, a worker training CPO.
//! - `integrity`: start-up refuses damaged or missing replay files and another data directory.
//! - `readme`: the README's quick-start commands run as written.
//! - `unused_dependencies`: every declared dependency is named in its crate's code.
//! - `layers_are_pure`: each library crate's dependency closure and sources stay in its layer.

mod access;
mod bad_input;
mod batching;
mod browser;
mod chaos;
mod cli;
// Linked for the binaries' allocator, as the in-process servers here train learners.
use uspc_runtime as _;

mod common;
mod dashboard;
mod durability;
mod experiment;
mod integrity;
mod layers_are_pure;
mod media;
mod onpolicy;
mod readme;
mod replays;
mod report;
mod restart;
mod service;
mod shield;
mod store;
mod tls;
mod unused_dependencies;
