//! [`Agent`]: a learner of either family, picked by the algorithm, for the training loop (and
//! the service): TD3 / TD3-Lag variants or CVPO variants. Everything else goes through the
//! [`Learner`] trait: an `Agent` derefs to `dyn Learner`.

use std::ops::{Deref, DerefMut};

use crate::algo::cvpo::learner::CvpoLearner;
use crate::algo::onpolicy::OnPolicyLearner;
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
    /// `ppo`, `ppo-lag`, `cppo-pid`, `cpo`.
    OnPolicy(Box<OnPolicyLearner>),
}

impl Agent {
    /// Fresh networks for `algo`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        Ok(if algo.is_on_policy() {
            Agent::OnPolicy(Box::new(OnPolicyLearner::new(algo, cfg, spec)?))
        } else if algo.is_cvpo() {
            Agent::Cvpo(Box::new(CvpoLearner::new(algo, cfg, spec)?))
        } else {
            Agent::Td3(Box::new(Td3Learner::new(algo, cfg, spec)?))
        })
    }

    /// Restores either family, by the algorithm named in the checkpoint.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let algo = crate::checkpoint::algorithm_of(bytes)?;
        Ok(if algo.is_on_policy() {
            Agent::OnPolicy(Box::new(OnPolicyLearner::from_checkpoint(bytes)?))
        } else if algo.is_cvpo() {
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
            Agent::OnPolicy(l) => l.as_ref(),
        }
    }
}

impl DerefMut for Agent {
    fn deref_mut(&mut self) -> &mut Self::Target {
        match self {
            Agent::Td3(l) => l.as_mut(),
            Agent::Cvpo(l) => l.as_mut(),
            Agent::OnPolicy(l) => l.as_mut(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::testing::{filled_buffer, tiny_config, tiny_spec};
    use crate::replay::Batch;

    #[test]
    fn the_algorithm_picks_the_family_on_creation_and_restore() {
        for (name, algo) in Algorithm::ALL {
            // CPO's step has one cost direction: one constraint.
            let spec = match algo {
                Algorithm::Cpo => ProblemSpec {
                    num_costs: 1,
                    cost_limits: vec![5.0],
                    ..tiny_spec()
                },
                _ => tiny_spec(),
            };
            let agent = Agent::new(algo, tiny_config(1), spec).unwrap();
            let family_ok = match &agent {
                Agent::Td3(_) => !algo.is_cvpo() && !algo.is_on_policy(),
                Agent::Cvpo(_) => algo.is_cvpo(),
                Agent::OnPolicy(_) => algo.is_on_policy(),
            };
            assert!(family_ok, "{name}: wrong family");
            assert_eq!(agent.algorithm(), algo, "{name}");
            let back = Agent::from_checkpoint(&agent.to_checkpoint().unwrap()).unwrap();
            assert_eq!(
                std::mem::discriminant(&back),
                std::mem::discriminant(&agent),
                "{name}: restored as the other family"
            );
        }
    }

    #[test]
    fn an_agent_answers_what_its_learner_answers() {
        for (name, algo) in [
            ("uspc-td3lag", Algorithm::UspcTd3Lag),
            ("uspc-cvpo", Algorithm::UspcCvpo),
        ] {
            let mut agent = Agent::new(algo, tiny_config(2), tiny_spec()).unwrap();
            let mut concrete: Box<dyn Learner> = if algo.is_cvpo() {
                Box::new(CvpoLearner::new(algo, tiny_config(2), tiny_spec()).unwrap())
            } else {
                Box::new(Td3Learner::new(algo, tiny_config(2), tiny_spec()).unwrap())
            };
            let mut buf = filled_buffer(&tiny_spec(), 128);
            for i in 0..4 {
                let mut b = Batch::new(buf.dims(), 16);
                agent.sample(&mut buf, &mut b).unwrap();
                let want = concrete.update(&b).unwrap();
                assert_eq!(agent.update(&b).unwrap(), want, "{name}: update {i}");
            }
            assert_eq!(agent.lambdas(), concrete.lambdas(), "{name}");
            assert_eq!(
                agent.policy_snapshot().unwrap(),
                concrete.policy_snapshot().unwrap(),
                "{name}"
            );
            assert!(
                agent.to_checkpoint().unwrap() == concrete.to_checkpoint().unwrap(),
                "{name}: checkpoints differ"
            );
        }
    }
}
