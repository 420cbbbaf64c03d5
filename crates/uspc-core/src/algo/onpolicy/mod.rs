//! The on-policy family: PPO, PPO-Lag, CPPO-PID and CPO as OmniSafe 0.5 runs them, behind
//! [`crate::algo::Learner`] like the off-policy learners, but updated once per epoch of
//! fresh experience ([`crate::algo::Learner::update_epoch`]).
//!
//! - [`learner`]: [`OnPolicyLearner`], the epoch update (GAE, multipliers, actor, critics).
//! - [`rollout`]: an epoch's transitions cut into paths, and GAE.
//! - [`actor`]: the Gaussian actor with a learned log-std, its KL and CPO's Fisher-vector
//!   product.
//! - [`critic`]: the state-value critics `V_r`, `V_c`.
//! - [`normalizer`]: the running observation normaliser, frozen per policy version.
//! - [`ppo`]: PPO's clipped passes (`ppo`, `ppo-lag`, `cppo-pid`).
//! - [`cpo`] and [`cpo_step`]: CPO's trust-region step and its pure math.

pub mod actor;
pub mod cpo;
pub mod cpo_step;
pub mod critic;
pub mod learner;
pub mod normalizer;
pub mod ppo;
pub mod rollout;

pub use learner::OnPolicyLearner;
pub use rollout::{Rollout, RolloutBuilder};

#[cfg(test)]
mod tests;
