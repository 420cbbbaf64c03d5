//! The learner families and what they share: [`td3lag`] (TD3 / TD3-Lag and their UCB / USPC
//! variants) and [`cvpo`] (CVPO and its UCB / USPC variants), both behind [`Learner`].

pub mod cvpo;
pub mod td3lag;

use crate::config::{Algorithm, Config};
use crate::error::Result;
use crate::problem::{ProblemSpec, Scores};
use crate::replay::{Batch, ReplayBuffer};
use crate::snapshot::{HeadSnapshot, InferenceSnapshot, PolicySnapshot};
use crate::stats::UpdateStats;
use crate::surrogate::CostHead;

/// What a learner of any family offers the training loop and the service: updates on replay
/// batches, the policy and the cost heads for acting and safety queries, and its complete
/// state as checkpoint bytes. Implemented by [`td3lag::Td3Learner`] and
/// [`cvpo::learner::CvpoLearner`]; [`crate::agent::Agent`] holds either and derefs to
/// `dyn Learner`. Restoring is family-specific: `from_checkpoint` on the concrete type, or
/// [`crate::agent::Agent::from_checkpoint`] for whichever family saved the bytes.
pub trait Learner {
    /// The algorithm.
    fn algorithm(&self) -> Algorithm;

    /// The run's hyperparameters.
    fn config(&self) -> &Config;

    /// The problem shape.
    fn spec(&self) -> &ProblemSpec;

    /// Gradient updates done.
    fn updates(&self) -> u64;

    /// Current multipliers (Lagrange for TD3-Lag, the E-step dual's for CVPO).
    fn lambdas(&self) -> Vec<f64>;

    /// The per-constraint surrogates.
    fn heads(&self) -> &[CostHead];

    /// h_q per constraint.
    fn thresholds_q(&self) -> Vec<f32> {
        self.heads().iter().map(|h| h.cfg.target.h_q).collect()
    }

    /// FLOPs done by updates so far (what each family counts is on its implementation).
    fn flops(&self) -> u64;

    /// Tells the learner about a finished episode's cost returns (one per constraint).
    fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()>;

    /// Draws this learner's kind of batch from `buffer` (n-step for CVPO).
    fn sample(&self, buffer: &mut ReplayBuffer, batch: &mut Batch) -> Result<()>;

    /// One update on a batch drawn by [`Learner::sample`].
    fn update(&mut self, batch: &Batch) -> Result<UpdateStats>;

    /// A gradient-free copy of the actor, for acting.
    fn policy_snapshot(&self) -> Result<PolicySnapshot>;

    /// A gradient-free copy of the actor and every head, stamped with the update count.
    fn inference_snapshot(&self) -> Result<InferenceSnapshot> {
        let heads = self
            .heads()
            .iter()
            .map(HeadSnapshot::of)
            .collect::<Result<Vec<_>>>()?;
        Ok(InferenceSnapshot {
            version: self.updates(),
            obs_dim: self.spec().obs_dim,
            policy: self.policy_snapshot()?,
            heads,
        })
    }

    /// Ensemble member outputs, UCB and (for `ssn`) S at `[N]` state-action rows, per
    /// constraint: the values a safety query reports.
    fn score(&self, obs: &[f32], act: &[f32]) -> Result<Vec<Scores>>;

    /// The complete learner state (see [`crate::checkpoint`]).
    fn to_checkpoint(&self) -> Result<Vec<u8>>;
}
