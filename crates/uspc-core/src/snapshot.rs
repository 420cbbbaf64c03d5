//! [`InferenceSnapshot`]: a gradient-free copy of everything acting and safety queries need
//! (the actor, each constraint's critic ensemble and safe set network), taken from a learner
//! between updates. A service publishes one after updates and answers queries from it, so a
//! query never waits for a training step and never sees a half-updated network.

use crate::config::SurrogateKind;
use crate::error::{Error, Result};
use crate::nn::ensemble_stats_host;
use crate::nn::host::HostMlp;
use crate::surrogate::CostHead;
use crate::problem::Scores;
use crate::td3lag::PolicySnapshot;

/// One constraint's networks as host arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadSnapshot {
    /// Which surrogate the learner optimises against.
    pub kind: SurrogateKind,
    /// The cost critic ensemble (one member for `critic`).
    pub members: Vec<HostMlp>,
    /// S(s, a), for `ssn`.
    pub ssn: Option<HostMlp>,
    /// UCB's beta.
    pub beta: f32,
    /// std floor.
    pub eps: f32,
    /// h_q, the Q-value threshold.
    pub threshold_q: f32,
}

impl HeadSnapshot {
    /// Copies `head`'s online networks.
    pub fn of(head: &CostHead) -> Result<Self> {
        Ok(Self {
            kind: head.cfg.kind,
            members: head.critics.to_host()?,
            ssn: match &head.ssn {
                Some(s) => Some(s.net.to_host()?),
                None => None,
            },
            beta: head.cfg.target.beta,
            eps: head.cfg.target.eps,
            threshold_q: head.cfg.target.h_q,
        })
    }

    /// The surrogate's value the learner constrains: S, UCB or the critic.
    pub fn surrogate_value(&self, s: &Scores, row: usize) -> f32 {
        match (self.kind, &s.ssn) {
            (SurrogateKind::Ssn, Some(v)) => v[row],
            (SurrogateKind::Ucb, _) => s.ucb[row],
            _ => s.mean[row],
        }
    }
}

/// What `Act` and `ScoreAction` read: the policy and every head at one update step.
#[derive(Debug, Clone, PartialEq)]
pub struct InferenceSnapshot {
    /// Learner updates done when it was taken (the model version).
    pub version: u64,
    /// Observation size.
    pub obs_dim: usize,
    /// The actor.
    pub policy: PolicySnapshot,
    /// One per constraint.
    pub heads: Vec<HeadSnapshot>,
}

impl InferenceSnapshot {
    /// Action size.
    pub fn act_dim(&self) -> usize {
        self.policy.low.len()
    }

    /// Per constraint, ensemble mean, std, UCB and (for `ssn`) S at `k` candidate actions for
    /// each of `[N, obs]` observations: `acts` is `[N * k, act]` (rows grouped by state).
    /// The state half of each first layer is computed once per observation.
    pub fn score(&self, obs: &[f32], acts: &[f32], k: usize) -> Result<Vec<Scores>> {
        let (od, ad) = (self.obs_dim, self.act_dim());
        if od == 0 || k == 0 || obs.is_empty() || obs.len() % od != 0 {
            return Err(Error::Input(format!(
                "score: observations must be a non-empty multiple of obs_dim {od}"
            )));
        }
        let n = obs.len() / od;
        if acts.len() != n * k * ad {
            return Err(Error::Input(format!(
                "score: expected {n} x {k} actions of size {ad} ({} floats), got {}",
                n * k * ad,
                acts.len()
            )));
        }
        let rows = n * k;
        let idx: Vec<u32> = (0..rows).map(|r| (r / k) as u32).collect();
        let run = |net: &HostMlp, out: &mut [f32]| -> Result<()> {
            net.forward_split(&net.state_part(obs, n)?, &idx, acts, out)
        };
        self.heads
            .iter()
            .map(|h| {
                let m = h.members.len();
                let mut vals = vec![0f32; m * rows];
                for (net, dst) in h.members.iter().zip(vals.chunks_mut(rows)) {
                    run(net, dst)?;
                }
                let (mut mean, mut std, mut ucb) =
                    (vec![0f32; rows], vec![0f32; rows], vec![0f32; rows]);
                for r in 0..rows {
                    let (a, b, c) =
                        ensemble_stats_host((0..m).map(|j| vals[j * rows + r]), h.beta, h.eps);
                    (mean[r], std[r], ucb[r]) = (a, b, c);
                }
                let ssn = match &h.ssn {
                    Some(net) => {
                        let mut s = vec![0f32; rows];
                        run(net, &mut s)?;
                        Some(s)
                    }
                    None => None,
                };
                Ok(Scores {
                    mean,
                    std,
                    ucb,
                    ssn,
                    threshold_q: h.threshold_q,
                })
            })
            .collect()
    }
}
