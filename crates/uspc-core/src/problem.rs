//! The problem a learner is built for and the values it reports about it: [`ProblemSpec`]
//! (observation size, action box, constraints and their limits, with the batch check both
//! learner families run before an update) and [`Scores`], a safety query's answer.

use crate::error::{Error, Result};
use crate::replay::Batch;

/// The shape of the problem a learner is built for.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ProblemSpec {
    /// Observation width.
    pub obs_dim: usize,
    /// Lower action bounds.
    pub act_low: Vec<f32>,
    /// Upper action bounds.
    pub act_high: Vec<f32>,
    /// Number of constraints C >= 1.
    pub num_costs: usize,
    /// Episode length T (for the default h_q).
    pub episode_len: usize,
    /// Episode cost limits h, one per constraint.
    pub cost_limits: Vec<f64>,
}

impl ProblemSpec {
    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_low.len()
    }

    /// Rejects a batch whose arrays do not match these dimensions.
    pub fn check_batch(&self, b: &Batch) -> Result<()> {
        let (od, ad, c, n) = (self.obs_dim, self.act_dim(), self.num_costs, b.size);
        if n == 0
            || b.obs.len() != n * od
            || b.next_obs.len() != n * od
            || b.act.len() != n * ad
            || b.reward.len() != n
            || b.costs.len() != n * c
            || b.done.len() != n
        {
            return Err(Error::Input(
                "batch does not match the learner's dimensions".into(),
            ));
        }
        Ok(())
    }

    /// Rejects empty or inconsistent problems.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.obs_dim == 0 || self.obs_dim > 1 << 16 {
            return bad(format!(
                "obs_dim must be in 1..=65536, got {}",
                self.obs_dim
            ));
        }
        if self.act_low.is_empty()
            || self.act_low.len() != self.act_high.len()
            || self.act_dim() > 1024
        {
            return bad("action bounds must be two equal-length lists of 1..=1024 values".into());
        }
        if self
            .act_low
            .iter()
            .zip(&self.act_high)
            .any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h))
        {
            return bad("every action bound must be finite with low < high".into());
        }
        if self.num_costs == 0 || self.num_costs > 64 || self.cost_limits.len() != self.num_costs {
            return bad(format!(
                "need 1..=64 constraints with one cost limit each, got {} and {}",
                self.num_costs,
                self.cost_limits.len()
            ));
        }
        if self
            .cost_limits
            .iter()
            .any(|h| !(h.is_finite() && *h >= 0.0))
        {
            return bad("cost limits must be finite and >= 0".into());
        }
        if self.episode_len == 0 {
            return bad("episode length must be at least 1".into());
        }
        Ok(())
    }
}

/// Per-member values at N rows: `[M][N]`.
pub type MemberValues = Vec<Vec<f32>>;

/// One constraint's values at N state-action rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// Ensemble mean (the critic itself for `critic`).
    pub mean: Vec<f32>,
    /// Ensemble std (eps for a single critic).
    pub std: Vec<f32>,
    /// mean + beta * std.
    pub ucb: Vec<f32>,
    /// S(s, a), for `ssn`.
    pub ssn: Option<Vec<f32>>,
    /// h_q.
    pub threshold_q: f32,
}
