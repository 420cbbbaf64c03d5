//! [`InferenceSnapshot`]: a gradient-free copy of everything acting and safety queries need
//! (the actor, each constraint's critic ensemble and safe set network), taken from a learner
//! between updates. A service publishes one after updates and answers queries from it, so a
//! query never waits for a training step and never sees a half-updated network.
//!
//! [`PolicySnapshot`] is its acting half (the trainer holds one on its own): the actor's host
//! copy, the action box and a [`PolicyHead`] saying how the actor's outputs become actions.

use std::ops::Range;

use crate::config::SurrogateKind;
use crate::error::{Error, Result};
use crate::nn::ensemble_stats_host;
use crate::nn::host::HostMlp;
use crate::problem::Scores;
use crate::rng::{fill_normal, CoreRng};
use crate::surrogate::CostHead;

/// Lower clamp of a Gaussian policy's raw log-std (std >= `half * e^-5`, about 0.7% of the
/// half-width). CVPO's actor (`algo::cvpo::gaussian`) trains under the same clamp.
pub const LOG_STD_MIN: f32 = -5.0;
/// Upper clamp of a Gaussian policy's raw log-std (std <= `half * e`).
pub const LOG_STD_MAX: f32 = 1.0;

/// How a policy network's outputs become actions. With `mid = (low + high) / 2` and
/// `half = (high - low) / 2` per action dimension, the mean action is always
/// `mid + half * tanh(raw_mean)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PolicyHead {
    /// `act` outputs, the pre-tanh means (TD3). Exploration adds `N(0, (sigma * half)^2)`.
    Deterministic,
    /// `2 * act` outputs, pre-tanh means then raw log-stds (CVPO). Exploration samples
    /// `mean + half * exp(clamp(raw_log_std, log_std_min, log_std_max)) * N(0, 1)`.
    Gaussian {
        /// Lower clamp of the raw log-std.
        log_std_min: f32,
        /// Upper clamp of the raw log-std.
        log_std_max: f32,
    },
    /// `2 * act` outputs, unsquashed means then log-stds, both in units of the half-width
    /// (OmniSafe's on-policy `GaussianLearningActor` acting through its `ActionScale` wrapper:
    /// the mean action is `mid + half * raw_mean`, not tanh-squashed, and clipped to the box).
    /// Exploration samples `mean + half * exp(raw_log_std) * N(0, 1)`, clipped.
    LinearGaussian,
}

/// Largest log-std a [`PolicyHead::LinearGaussian`] samples with (exp(20) half-widths is
/// already far outside any box), so an exploding std cannot turn `0 * inf` into NaN.
const LINEAR_LOG_STD_MAX: f32 = 20.0;

/// A frozen observation normaliser, part of a policy: `clamp((obs - mean) / std, -clip, clip)`
/// (OmniSafe's `Normalizer`). The learner updates its running statistics between policy
/// versions only, so every action of one version sees the same normalisation.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsScale {
    /// Per observation dimension.
    pub mean: Vec<f32>,
    /// Per observation dimension, > 0.
    pub std: Vec<f32>,
    /// Clip of the normalised value.
    pub clip: f32,
}

impl ObsScale {
    /// `[N, obs]` observations normalised.
    pub fn apply(&self, obs: &[f32]) -> Vec<f32> {
        let d = self.mean.len().max(1);
        obs.iter()
            .enumerate()
            .map(|(i, &x)| ((x - self.mean[i % d]) / self.std[i % d]).clamp(-self.clip, self.clip))
            .collect()
    }
}

impl PolicyHead {
    /// Network outputs per observation for `act_dim` action dimensions.
    pub fn outputs(self, act_dim: usize) -> usize {
        match self {
            PolicyHead::Deterministic => act_dim,
            PolicyHead::Gaussian { .. } | PolicyHead::LinearGaussian => 2 * act_dim,
        }
    }
}

/// The actor as host arrays plus the action box: what acting needs, and nothing that a
/// training step could be holding.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySnapshot {
    /// The actor network, with `head.outputs(act_dim)` outputs.
    pub net: HostMlp,
    /// How `net`'s outputs become actions.
    pub head: PolicyHead,
    /// Lower action bounds.
    pub low: Vec<f32>,
    /// Upper action bounds.
    pub high: Vec<f32>,
    /// The observation normaliser in front of `net`, if the policy has one (on-policy
    /// learners).
    pub obs_norm: Option<ObsScale>,
}

impl PolicySnapshot {
    fn dims(&self, obs: &[f32]) -> Result<(usize, usize, usize)> {
        let (din, d) = (self.net.din(), self.low.len());
        let width = self.net.dout();
        let norm_ok = self.obs_norm.as_ref().is_none_or(|n| n.mean.len() == din);
        if din == 0 || obs.len() % din != 0 || width != self.head.outputs(d) || !norm_ok {
            return Err(Error::Input(
                "act: observation batch does not match the policy".into(),
            ));
        }
        Ok((obs.len() / din, d, width))
    }

    /// Whether the policy is a Gaussian with its own std (CVPO) rather than deterministic.
    pub fn is_stochastic(&self) -> bool {
        matches!(
            self.head,
            PolicyHead::Gaussian { .. } | PolicyHead::LinearGaussian
        )
    }

    /// The network's outputs for `[N, obs]` observations: computed once, then turned into
    /// actions for any range of its rows ([`Self::act_rows`], [`Self::explore_rows`]), so
    /// callers that gather several requests into one pass answer each from its own rows.
    pub fn outputs(&self, obs: &[f32]) -> Result<PolicyOutputs> {
        let (n, _, width) = self.dims(obs)?;
        let mut raw = vec![0f32; n * width];
        match &self.obs_norm {
            Some(norm) => self.net.forward(&norm.apply(obs), n, &mut raw)?,
            None => self.net.forward(obs, n, &mut raw)?,
        }
        Ok(PolicyOutputs { raw, n, width })
    }

    /// Deterministic actions (the policy mean) for `[N, obs]` observations into `out`
    /// (`[N, act]`).
    pub fn act(&self, obs: &[f32], out: &mut [f32]) -> Result<()> {
        let o = self.outputs(obs)?;
        self.act_rows(&o, 0..o.n, out)
    }

    /// Exploration actions: a Gaussian policy samples its own distribution; a deterministic
    /// one adds N(0, (sigma * half range)^2). Clipped to the box.
    pub fn explore(
        &self,
        obs: &[f32],
        sigma: f32,
        rng: &mut CoreRng,
        out: &mut [f32],
    ) -> Result<()> {
        let o = self.outputs(obs)?;
        self.explore_rows(&o, 0..o.n, sigma, rng, out)
    }

    /// [`Self::act`] for rows `rows` of `o` into `out` (`[rows.len(), act]`).
    pub fn act_rows(&self, o: &PolicyOutputs, rows: Range<usize>, out: &mut [f32]) -> Result<()> {
        let (d, width) = self.check_rows(o, &rows, out)?;
        for (i, r) in rows.enumerate() {
            for j in 0..d {
                out[i * d + j] = self.squash(j, o.raw[r * width + j]);
            }
        }
        Ok(())
    }

    /// [`Self::explore`] for rows `rows` of `o`, drawing `rows.len() * act` normals from
    /// `rng` in row order (as `explore` on those observations alone would).
    pub fn explore_rows(
        &self,
        o: &PolicyOutputs,
        rows: Range<usize>,
        sigma: f32,
        rng: &mut CoreRng,
        out: &mut [f32],
    ) -> Result<()> {
        let (d, width) = self.check_rows(o, &rows, out)?;
        let mut noise = vec![0f32; rows.len() * d];
        fill_normal(rng, &mut noise);
        for (i, r) in rows.enumerate() {
            for j in 0..d {
                let (l, h) = (self.low[j], self.high[j]);
                let raw = &o.raw[r * width..(r + 1) * width];
                let mean = self.squash(j, raw[j]);
                let z = noise[i * d + j];
                let a = match self.head {
                    PolicyHead::Gaussian {
                        log_std_min,
                        log_std_max,
                    } => {
                        let ls = raw[d + j].clamp(log_std_min, log_std_max);
                        mean + (h - l) / 2.0 * ls.exp() * z
                    }
                    PolicyHead::LinearGaussian => {
                        let ls = raw[d + j].min(LINEAR_LOG_STD_MAX);
                        mean + (h - l) / 2.0 * ls.exp() * z
                    }
                    // Same arithmetic as before Gaussian policies existed: runs stay comparable.
                    PolicyHead::Deterministic => mean + z * sigma * (h - l) / 2.0,
                };
                out[i * d + j] = a.clamp(l, h);
            }
        }
        Ok(())
    }

    /// The mean action of dimension `j` for raw output `u`: tanh into the box, or for a
    /// [`PolicyHead::LinearGaussian`] scaled and clipped to it.
    fn squash(&self, j: usize, u: f32) -> f32 {
        let (l, h) = (self.low[j], self.high[j]);
        match self.head {
            PolicyHead::LinearGaussian => ((l + h) / 2.0 + (h - l) / 2.0 * u).clamp(l, h),
            // The box's exact ends may lie between two values mid +- half rounds to.
            _ => ((l + h) / 2.0 + (h - l) / 2.0 * u.tanh()).clamp(l, h),
        }
    }

    fn check_rows(
        &self,
        o: &PolicyOutputs,
        rows: &Range<usize>,
        out: &[f32],
    ) -> Result<(usize, usize)> {
        let d = self.low.len();
        if rows.end > o.n || rows.start > rows.end || o.width != self.head.outputs(d) {
            return Err(Error::Input("act: rows outside the policy outputs".into()));
        }
        if out.len() != rows.len() * d {
            return Err(Error::Input("act: output buffer has the wrong size".into()));
        }
        Ok((d, o.width))
    }
}

/// A policy network's raw outputs for a batch of observations (see
/// [`PolicySnapshot::outputs`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutputs {
    raw: Vec<f32>,
    n: usize,
    width: usize,
}

impl PolicyOutputs {
    /// Observations they were computed for.
    pub fn rows(&self) -> usize {
        self.n
    }
}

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

#[cfg(test)]
mod tests;
