//! What one update measured, in the same shape for both learner families: [`UpdateStats`]
//! (reward-critic loss, actor loss, multipliers) with one [`HeadStats`] per constraint.

use crate::ssn::SsnTargets;

/// What one update measured.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateStats {
    /// Reward-critic TD loss (sum over the twins).
    pub reward_loss: f32,
    /// Actor loss, when the actor was updated this step.
    pub actor_loss: Option<f32>,
    /// Per constraint.
    pub heads: Vec<HeadStats>,
    /// Lambdas after the update.
    pub lambdas: Vec<f64>,
}

/// Losses and statistics of one head's update.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HeadStats {
    /// Sum over members of each member's TD MSE.
    pub critic_loss: f32,
    /// SSN regression loss (ssn only).
    pub ssn_loss: f32,
    /// Mean S(s_b, a_b) over the batch (ssn only).
    pub mean_s: f32,
    /// Algorithm 1 diagnostics (ssn only).
    pub targets: Option<SsnTargets>,
}

impl HeadStats {
    /// A head's statistics from [`crate::surrogate::CostHead::update_critics`]'s loss and,
    /// for `ssn`, [`crate::surrogate::CostHead::update_ssn`]'s `(loss, mean S, targets)`.
    pub(crate) fn of_update(critic_loss: f32, ssn: Option<(f32, f32, SsnTargets)>) -> Self {
        let mut hs = HeadStats {
            critic_loss,
            ..Default::default()
        };
        if let Some((loss, mean_s, t)) = ssn {
            hs.ssn_loss = loss;
            hs.mean_s = mean_s;
            hs.targets = Some(t);
        }
        hs
    }
}
