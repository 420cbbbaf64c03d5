//! # uspc-core: the learning core of uspc
//!
//! Everything that learns, with no network, database or async code (checked by
//! `tests/it/layers_are_pure.rs` at the workspace root). The service wraps this crate.
//!
//! ## Layout
//! Learners and what they share:
//! - [`algo`]: the [`Learner`] trait, one per algorithm family behind it:
//!   - [`algo::td3lag`]: [`Td3Learner`], TD3 / TD3-Lag (and their UCB / USPC variants);
//!   - [`algo::cvpo`]: [`CvpoLearner`], CVPO (E-step dual, Gaussian actor, M-step);
//!   - [`algo::onpolicy`]: [`OnPolicyLearner`], PPO / PPO-Lag / CPPO-PID / CPO, one update per
//!     epoch of fresh experience ([`Rollout`]).
//! - [`agent`]: [`Agent`], a learner of either family picked by the algorithm; what the trainer
//!   and the service hold.
//! - [`problem`]: [`ProblemSpec`] (observation size, action box, constraints, limits, the batch
//!   check) and [`Scores`], a safety query's answer.
//! - [`stats`]: [`UpdateStats`] and [`HeadStats`], what one update measured.
//! - [`surrogate`]: [`surrogate::CostHead`], the pluggable cost surrogate (`critic`, `ucb`,
//!   `ssn`), and the per-constraint head builder and scorer both families use.
//! - [`shield`]: the certified-action filter (`FilterAction`): the nearest action the learned
//!   surrogate certifies, by sampled candidates, Newton steps and bisection.
//! - [`certify`]: a toy-1d agent's certified set against the closed-form truth.
//! - [`ssn`]: anchor sampling and the safe-set-network target of Algorithm 1.
//! - [`lagrange`]: the Lagrange multiplier and its Adam or PID update.
//! - [`snapshot`]: [`PolicySnapshot`] (with its [`PolicyHead`]) and [`InferenceSnapshot`],
//!   gradient-free copies for acting and safety queries.
//! - [`checkpoint`]: learner state <-> safetensors + JSON header (`uspc-learner-v1`).
//!
//! Building blocks:
//! - [`nn`]: candle networks (MLP, batched ensemble), fused layer ops and their gradient-free
//!   host copies.
//! - [`optim`]: Adam with inspectable, saveable moments (`adam.rs`) and the projected Newton
//!   solver for small box-constrained problems (`newton.rs`, used by CVPO's E-step dual).
//! - `tensorfile`: the one safetensors reader of checkpoints and replay files (crate-private).
//! - [`rng`]: seeded generators whose state can be saved.
//! - [`config`]: [`Config`], every hyperparameter with its documented default; TOML overrides;
//!   [`Algorithm`] and [`SurrogateKind`].
//! - [`replay`]: [`ReplayBuffer`], the struct-of-arrays replay buffer, and the [`Batch`] it
//!   samples into.
//! - [`error`]: [`Error`], the core's one error type, and [`Result`].
//!
//! Around the learners:
//! - [`env`]: built-in environments (`toy-1d`, `point-circle`, `velocity`).
//! - [`trainer`]: the in-process loop env -> buffer -> learner.
//! - [`ratelimit`]: [`ratelimit::RateLimiter`], keeping updates and data collection in step.
//!
//! The types callers need are re-exported here, so `uspc_core::ProblemSpec` works as well as
//! `uspc_core::problem::ProblemSpec`.

pub mod agent;
pub mod algo;
pub mod certify;
pub mod checkpoint;
pub mod config;
pub mod diagnose;
pub mod env;
pub mod error;
pub mod lagrange;
pub mod nn;
pub mod optim;
pub mod problem;
pub mod ratelimit;
pub mod replay;
pub mod rng;
pub mod shield;
pub mod snapshot;
pub mod ssn;
pub mod stats;
pub mod surrogate;
mod tensorfile;
pub mod trainer;

pub use agent::Agent;
pub use algo::cvpo::learner::CvpoLearner;
pub use algo::onpolicy::{OnPolicyLearner, Rollout, RolloutBuilder};
pub use algo::td3lag::Td3Learner;
pub use algo::Learner;
pub use config::{Algorithm, Config, SurrogateKind};
pub use error::{Error, Result};
pub use problem::{MemberValues, ProblemSpec, Scores};
pub use replay::{Batch, ReplayBuffer, ReplayDims, Transition};
pub use snapshot::{HeadSnapshot, InferenceSnapshot, ObsScale, PolicyHead, PolicySnapshot};
pub use stats::{HeadStats, UpdateStats};
