//! [`Agent`]: a learner of either family, picked by the algorithm, for the training loop (and
//! the service): TD3 / TD3-Lag variants or CVPO variants. Everything else goes through the
//! [`Learner`] trait: an `Agent` derefs to `dyn Learner`.

use std::ops::{Deref, DerefMut};

use crate::algo::cvpo::learner::CvpoLearner;
use crate::algo::td3lag::Td3Learner;
use crate::algo::Learner;
use crate::config::{Algorithm, Config};
use crate::error::Result;
use crate::problem::ProblemSpec;

/// A learner of either family. Derefs to [`Learner`], so `agent.update(&batch)` and the other
/// trait methods work on it directly, without importing the trait.
#[derive(Debug)]
pub enum Agent {
    /// `td3`, `td3lag`, `ucb-td3lag`, `uspc-td3lag`.
    Td3(Box<Td3Learner>),
    /// `cvpo`, `ucb-cvpo`, `uspc-cvpo`.
    Cvpo(Box<CvpoLearner>),
}

impl Agent {
    /// Fresh networks for `algo`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        Ok(if algo.is_cvpo() {
            Agent::Cvpo(Box::new(CvpoLearner::new(algo, cfg, spec)?))
        } else {
            Agent::Td3(Box::new(Td3Learner::new(algo, cfg, spec)?))
        })
    }

    /// Restores either family, by the algorithm named in the checkpoint.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let algo = crate::checkpoint::algorithm_of(bytes)?;
        Ok(if algo.is_cvpo() {
            Agent::Cvpo(Box::new(CvpoLearner::from_checkpoint(bytes)?))
        } else {
            Agent::Td3(Box::new(Td3Learner::from_checkpoint(bytes)?))
        })
    }
}

impl Deref for Agent {
    type Target = dyn Learner;

    fn deref(&self) -> &Self::Target {
        match self {
            Agent::Td3(l) => l.as_ref(),
            Agent::Cvpo(l) => l.as_ref(),
        }
    }
}

impl DerefMut for Agent {
    fn deref_mut(&mut self) -> &mut Self::Target {
        match self {
            Agent::Td3(l) => l.as_mut(),
            Agent::Cvpo(l) => l.as_mut(),
        }
    }
}
