//! # uspc-core: the learning core of uspc
//!
//! Everything that learns, with no network, database or async code (checked by
//! `tests/it/core_is_pure.rs` at the workspace root). The service wraps this crate.
//!
//! ## Layout
//! - [`nn`]: candle networks (MLP, batched ensemble) and their gradient-free host copies.
//! - [`optim`]: Adam with inspectable, saveable moments.
//! - [`ssn`]: anchor sampling and the safe-set-network target of Algorithm 1.
//! - [`surrogate`]: the pluggable cost surrogate (`critic`, `ucb`, `ssn`).
//! - [`lagrange`]: the Lagrange multiplier and its Adam update.
//! - [`problem`]: `ProblemSpec` (the problem a learner is built for) and `Scores`.
//! - [`stats`]: `UpdateStats`, what one update of either family measured.
//! - [`algo`]: the learner families: [`algo::td3lag`] (TD3 / TD3-Lag over a surrogate) and
//!   [`algo::cvpo`] (CVPO and its variants).
//! - [`config`]: every hyperparameter with its documented default; TOML overrides.
//! - [`checkpoint`]: learner state <-> safetensors + JSON header.
//! - [`replay`]: struct-of-arrays replay buffer.
//! - [`env`]: built-in environments.
//! - [`trainer`]: the in-process loop env -> buffer -> learner.
//! - [`rng`]: seeded generators whose state can be saved.

pub mod error;
pub mod nn;
pub mod rng;

pub use agent::Agent;
pub use algo::cvpo::learner::CvpoLearner;
pub use algo::td3lag::Td3Learner;
pub use algo::Learner;
pub use error::{Error, Result};
pub use problem::{ProblemSpec, Scores};
pub use snapshot::{InferenceSnapshot, PolicyHead, PolicySnapshot};
pub use stats::UpdateStats;
pub mod agent;
pub mod algo;
pub mod checkpoint;
pub mod config;
pub mod env;
pub mod lagrange;
pub mod optim;
pub mod problem;
pub mod ratelimit;
pub mod replay;
pub mod runtime;
pub mod snapshot;
pub mod ssn;
pub mod stats;
pub mod surrogate;
pub mod trainer;
