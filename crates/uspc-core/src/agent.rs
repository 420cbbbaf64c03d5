//! [`Agent`]: any learner the core offers, behind one interface for the training loop (and the
//! service): TD3 / TD3-Lag variants or CVPO variants.

use crate::config::{Algorithm, Config};
use crate::algo::cvpo::learner::CvpoLearner;
use crate::error::Result;
use crate::replay::{Batch, ReplayBuffer};
use crate::snapshot::{HeadSnapshot, InferenceSnapshot, PolicySnapshot};
use crate::problem::{ProblemSpec, Scores};
use crate::stats::UpdateStats;
use crate::algo::td3lag::Learner;

/// A learner of either family.
#[derive(Debug)]
pub enum Agent {
    /// `td3`, `td3lag`, `ucb-td3lag`, `uspc-td3lag`.
    Td3(Box<Learner>),
    /// `cvpo`, `ucb-cvpo`, `uspc-cvpo`.
    Cvpo(Box<CvpoLearner>),
}

macro_rules! both {
    ($self:ident, $l:ident => $e:expr) => {
        match $self {
            Agent::Td3($l) => $e,
            Agent::Cvpo($l) => $e,
        }
    };
}

impl Agent {
    /// Fresh networks for `algo`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        Ok(if algo.is_cvpo() {
            Agent::Cvpo(Box::new(CvpoLearner::new(algo, cfg, spec)?))
        } else {
            Agent::Td3(Box::new(Learner::new(algo, cfg, spec)?))
        })
    }

    /// The algorithm.
    pub fn algorithm(&self) -> Algorithm {
        both!(self, l => l.algorithm())
    }

    /// Hyperparameters.
    pub fn config(&self) -> &Config {
        both!(self, l => l.config())
    }

    /// Problem shape.
    pub fn spec(&self) -> &ProblemSpec {
        both!(self, l => l.spec())
    }

    /// Gradient updates done.
    pub fn updates(&self) -> u64 {
        both!(self, l => l.updates())
    }

    /// Current multipliers (Lagrange for TD3-Lag, the E-step dual's for CVPO).
    pub fn lambdas(&self) -> Vec<f64> {
        both!(self, l => l.lambdas())
    }

    /// A finished episode's cost returns.
    pub fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()> {
        both!(self, l => l.record_episode_costs(costs))
    }

    /// Draws this learner's kind of batch (n-step for CVPO) from `buffer`.
    pub fn sample(&self, buffer: &mut ReplayBuffer, batch: &mut Batch) -> Result<()> {
        match self {
            Agent::Td3(_) => buffer.sample_into(batch),
            Agent::Cvpo(l) => {
                let c = l.config();
                buffer.sample_nstep_into(batch, c.cvpo.n_step, c.td3.gamma as f32)
            }
        }
    }

    /// One update.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        both!(self, l => l.update(batch))
    }

    /// The policy for acting.
    pub fn policy_snapshot(&self) -> Result<PolicySnapshot> {
        both!(self, l => l.policy_snapshot())
    }

    /// A gradient-free copy of the actor and every head, stamped with the update count.
    pub fn inference_snapshot(&self) -> Result<InferenceSnapshot> {
        let heads = both!(self, l => l.heads())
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

    /// Safety-query values at state-action rows.
    pub fn score(&self, obs: &[f32], act: &[f32]) -> Result<Vec<Scores>> {
        both!(self, l => l.score(obs, act))
    }

    /// FLOPs of the anchor path (and, for TD3, estimated training passes).
    pub fn flops(&self) -> u64 {
        both!(self, l => l.flops())
    }

    /// The complete learner state.
    pub fn to_checkpoint(&self) -> Result<Vec<u8>> {
        both!(self, l => l.to_checkpoint())
    }

    /// Restores either family, by the algorithm named in the checkpoint.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let algo = crate::checkpoint::algorithm_of(bytes)?;
        Ok(if algo.is_cvpo() {
            Agent::Cvpo(Box::new(CvpoLearner::from_checkpoint(bytes)?))
        } else {
            Agent::Td3(Box::new(Learner::from_checkpoint(bytes)?))
        })
    }
}
