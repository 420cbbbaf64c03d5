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

impl Scores {
    /// The scores of rows `rows` alone (a request's share of a gathered query).
    pub fn slice(&self, rows: std::ops::Range<usize>) -> Scores {
        Scores {
            mean: self.mean[rows.clone()].to_vec(),
            std: self.std[rows.clone()].to_vec(),
            ucb: self.ucb[rows.clone()].to_vec(),
            ssn: self.ssn.as_ref().map(|s| s[rows].to_vec()),
            threshold_q: self.threshold_q,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::ReplayDims;

    /// Changes a valid batch or spec in one named way.
    type Edit<T> = fn(&mut T);

    /// The learners' small test problem, with a zero second limit.
    fn spec() -> ProblemSpec {
        ProblemSpec {
            cost_limits: vec![5.0, 0.0],
            ..crate::algo::testing::tiny_spec()
        }
    }

    fn batch(size: usize) -> Batch {
        let s = spec();
        let dims = ReplayDims {
            obs_dim: s.obs_dim,
            act_dim: s.act_dim(),
            num_costs: s.num_costs,
        };
        Batch::new(&dims, size)
    }

    #[test]
    fn act_dim_counts_the_action_bounds() {
        assert_eq!(spec().act_dim(), 2);
    }

    #[test]
    fn check_batch_accepts_matching_sizes_and_refuses_each_wrong_one() {
        let s = spec();
        assert!(s.check_batch(&batch(4)).is_ok(), "a matching batch");
        let cases: [(&str, Edit<Batch>); 9] = [
            ("empty batch", |b| *b = batch(0)),
            ("size above the arrays", |b| b.size += 1),
            ("size below the arrays", |b| b.size -= 1),
            ("obs one short", |b| {
                b.obs.pop();
            }),
            ("next_obs one long", |b| b.next_obs.push(0.0)),
            ("act one short", |b| {
                b.act.pop();
            }),
            ("reward one short", |b| {
                b.reward.pop();
            }),
            ("costs for one constraint", |b| b.costs.truncate(4)),
            ("done one long", |b| b.done.push(0.0)),
        ];
        for (name, spoil) in cases {
            let mut b = batch(4);
            spoil(&mut b);
            match s.check_batch(&b) {
                Err(Error::Input(_)) => {}
                other => panic!("{name}: expected an input error, got {other:?}"),
            }
        }
    }

    #[test]
    fn validate_accepts_the_edges_and_refuses_each_inconsistency() {
        let ok: [(&str, Edit<ProblemSpec>); 5] = [
            ("as given (one zero limit)", |_| {}),
            ("obs_dim 65536", |s| s.obs_dim = 1 << 16),
            ("1024 actions", |s| {
                s.act_low = vec![-1.0; 1024];
                s.act_high = vec![1.0; 1024];
            }),
            ("64 constraints", |s| {
                s.num_costs = 64;
                s.cost_limits = vec![1.0; 64];
            }),
            ("episode length 1", |s| s.episode_len = 1),
        ];
        for (name, edit) in ok {
            let mut s = spec();
            edit(&mut s);
            if let Err(e) = s.validate() {
                panic!("{name}: refused: {e}");
            }
        }
        let bad: [(&str, Edit<ProblemSpec>); 16] = [
            ("obs_dim 0", |s| s.obs_dim = 0),
            ("obs_dim 65537", |s| s.obs_dim = (1 << 16) + 1),
            ("no action bounds", |s| {
                s.act_low.clear();
                s.act_high.clear();
            }),
            ("bound lists of different lengths", |s| s.act_high.push(3.0)),
            ("1025 actions", |s| {
                s.act_low = vec![-1.0; 1025];
                s.act_high = vec![1.0; 1025];
            }),
            ("low equal to high", |s| s.act_high[0] = s.act_low[0]),
            ("low above high", |s| s.act_low[1] = 3.0),
            ("infinite bound", |s| s.act_high[0] = f32::INFINITY),
            ("NaN bound", |s| s.act_low[0] = f32::NAN),
            ("no constraints", |s| {
                s.num_costs = 0;
                s.cost_limits.clear();
            }),
            ("65 constraints", |s| {
                s.num_costs = 65;
                s.cost_limits = vec![1.0; 65];
            }),
            ("one limit too many", |s| s.cost_limits.push(1.0)),
            ("negative limit", |s| s.cost_limits[0] = -0.5),
            ("NaN limit", |s| s.cost_limits[1] = f64::NAN),
            ("infinite limit", |s| s.cost_limits[0] = f64::INFINITY),
            ("episode length 0", |s| s.episode_len = 0),
        ];
        for (name, edit) in bad {
            let mut s = spec();
            edit(&mut s);
            match s.validate() {
                Err(Error::Config(_)) => {}
                other => panic!("{name}: expected a config error, got {other:?}"),
            }
        }
    }
}
