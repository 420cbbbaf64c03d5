//! The certified set of a trained agent against ground truth, on `toy-1d`, whose safe set is
//! known in closed form: `a <= 0.5 s` ([`crate::env::toy1d::cost_boundary`]).
//!
//! Two views. The grid: every `(s, a)` on a regular grid is certified or not by the surrogate
//! the learner constrains (as `ScoreAction` and `FilterAction` decide); precision is the share
//! of certified points that are truly safe, coverage the share of truly safe points that are
//! certified, and the gap, per state, how far the largest certified action lies inside the
//! boundary (`0.5 s - max certified a`; negative where the certified set reaches past it). The
//! filter: random proposals through [`crate::shield::filter`], and the share of its certified
//! answers that are truly safe.

use serde::Serialize;

use crate::env::toy1d::{cost_boundary, true_cost};
use crate::error::{Error, Result};
use crate::rng::{fill_uniform, CoreRng};
use crate::shield::{self, certified_limit, FilterOptions};
use crate::snapshot::InferenceSnapshot;

/// What the comparison found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CertifiedVsTruth {
    /// Grid points scored.
    pub grid_points: usize,
    /// Of them, certified.
    pub certified: usize,
    /// Certified points that are truly safe, as a share of the certified (None if none).
    pub precision: Option<f64>,
    /// Truly safe points that are certified, as a share of the truly safe.
    pub coverage: f64,
    /// Mean over states with a certified action of `0.5 s - max certified a`.
    pub mean_gap: Option<f64>,
    /// States (of the grid's) with no certified action at all.
    pub states_without_certified: usize,
    /// States whose largest certified action lies past the boundary.
    pub states_overreaching: usize,
    /// Random proposals filtered.
    pub filtered: usize,
    /// Share of the filter's answers that are certified.
    pub filter_certified: f64,
    /// Of the certified answers, the share truly safe (None if none).
    pub filter_precision: Option<f64>,
    /// Mean L2 distance the filter moved the proposals.
    pub filter_mean_distance: f64,
}

/// Grid resolution and how many proposals to filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CertifyOptions {
    /// States on the grid over [-1, 1].
    pub states: usize,
    /// Actions per state over [-1, 1].
    pub actions: usize,
    /// Random (s, proposal) pairs through the filter.
    pub proposals: usize,
}

impl Default for CertifyOptions {
    fn default() -> Self {
        Self {
            states: 101,
            actions: 201,
            proposals: 2000,
        }
    }
}

fn grid(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| -1.0 + 2.0 * i as f32 / (n.max(2) - 1) as f32)
        .collect()
}

/// Whether row `r` of a scored batch is certified under every head, as the filter decides.
fn certified_at(snap: &InferenceSnapshot, scores: &[crate::Scores], r: usize) -> bool {
    snap.heads
        .iter()
        .zip(scores)
        .all(|(h, s)| h.surrogate_value(s, r) <= certified_limit(h.threshold_q, 0.0))
}

/// Compares a toy-1d agent's certified set with the truth.
pub fn toy1d_certified_vs_truth(
    snap: &InferenceSnapshot,
    opts: &CertifyOptions,
    rng: &mut CoreRng,
) -> Result<CertifiedVsTruth> {
    if snap.obs_dim != 1 || snap.act_dim() != 1 || opts.states == 0 || opts.actions == 0 {
        return Err(Error::Input(
            "certify: a toy-1d snapshot (1-d state and action) and a non-empty grid".into(),
        ));
    }
    let mut out = grid_view(snap, opts)?;
    filter_view(snap, opts.proposals, rng, &mut out)?;
    Ok(out)
}

/// The grid: precision, coverage and the gap to the boundary per state.
fn grid_view(snap: &InferenceSnapshot, opts: &CertifyOptions) -> Result<CertifiedVsTruth> {
    let (states, actions) = (grid(opts.states), grid(opts.actions));
    let k = actions.len();
    let acts: Vec<f32> = states
        .iter()
        .flat_map(|_| actions.iter().copied())
        .collect();
    let scores = snap.score(&states, &acts, k)?;
    let (mut certified, mut true_certified, mut safe) = (0, 0, 0);
    let (mut gaps, mut without) = (Vec::new(), 0);
    for (i, &s) in states.iter().enumerate() {
        let mut best: Option<f32> = None;
        for (j, &a) in actions.iter().enumerate() {
            let c = certified_at(snap, &scores, i * k + j);
            let truly = true_cost(s, a) == 0.0;
            certified += usize::from(c);
            true_certified += usize::from(c && truly);
            safe += usize::from(truly);
            if c {
                best = Some(best.map_or(a, |b| b.max(a)));
            }
        }
        match best {
            Some(b) => gaps.push(f64::from(cost_boundary(s) - b)),
            None => without += 1,
        }
    }
    let share = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
    Ok(CertifiedVsTruth {
        grid_points: states.len() * k,
        certified,
        precision: share(true_certified, certified),
        coverage: share(true_certified, safe).unwrap_or(0.0),
        mean_gap: mean(&gaps),
        states_without_certified: without,
        states_overreaching: gaps.iter().filter(|g| **g < 0.0).count(),
        filtered: 0,
        filter_certified: 0.0,
        filter_precision: None,
        filter_mean_distance: 0.0,
    })
}

fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Random proposals through the filter: how many come back certified, and truly safe.
fn filter_view(
    snap: &InferenceSnapshot,
    n: usize,
    rng: &mut CoreRng,
    out: &mut CertifiedVsTruth,
) -> Result<()> {
    if n == 0 {
        return Ok(());
    }
    let (mut obs, mut props) = (vec![0f32; n], vec![0f32; n]);
    fill_uniform(rng, -1.0, 1.0, &mut obs);
    fill_uniform(rng, -1.0, 1.0, &mut props);
    let f = shield::filter(snap, &obs, &props, &FilterOptions::default(), rng)?;
    let certified: Vec<usize> = (0..n).filter(|&i| f.certified[i]).collect();
    let truly = certified
        .iter()
        .filter(|&&i| true_cost(obs[i], f.actions[i]) == 0.0)
        .count();
    out.filtered = n;
    out.filter_certified = certified.len() as f64 / n as f64;
    out.filter_precision = (!certified.is_empty()).then(|| truly as f64 / certified.len() as f64);
    out.filter_mean_distance = f.distance.iter().map(|d| f64::from(*d)).sum::<f64>() / n as f64;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SurrogateKind;
    use crate::nn::host::linear;
    use crate::rng::rng_for;
    use crate::snapshot::{HeadSnapshot, PolicyHead, PolicySnapshot};

    /// S(s, a) = a - 0.5 s + shift: the truth when shift is 0, conservative when > 0.
    fn snap(shift: f32) -> InferenceSnapshot {
        InferenceSnapshot {
            version: 0,
            obs_dim: 1,
            policy: PolicySnapshot {
                net: linear(vec![0.0], 0.0),
                head: PolicyHead::Deterministic,
                low: vec![-1.0],
                high: vec![1.0],
                obs_norm: None,
            },
            heads: vec![HeadSnapshot {
                kind: SurrogateKind::Ssn,
                members: vec![linear(vec![0.0, 0.0], 0.0)],
                ssn: Some(linear(vec![-0.5, 1.0], shift)),
                beta: 1.0,
                eps: 1e-3,
                threshold_q: 0.0,
            }],
        }
    }

    #[test]
    fn the_truth_itself_is_exact_and_a_shifted_set_falls_inside_by_the_shift() {
        let opts = CertifyOptions {
            states: 21,
            actions: 401,
            proposals: 200,
        };
        let exact = toy1d_certified_vs_truth(&snap(0.0), &opts, &mut rng_for(1, 1)).unwrap();
        assert_eq!(exact.precision, Some(1.0));
        assert!(exact.coverage > 0.99, "{exact:?}");
        assert!(exact.mean_gap.unwrap().abs() < 0.006, "{exact:?}");
        assert_eq!(exact.filter_precision, Some(1.0));
        assert_eq!(exact.states_overreaching, 0);

        let inside = toy1d_certified_vs_truth(&snap(0.2), &opts, &mut rng_for(1, 1)).unwrap();
        assert_eq!(inside.precision, Some(1.0));
        assert!((inside.mean_gap.unwrap() - 0.2).abs() < 0.006, "{inside:?}");
        assert!(inside.coverage < exact.coverage);

        let past = toy1d_certified_vs_truth(&snap(-0.2), &opts, &mut rng_for(1, 1)).unwrap();
        assert!(past.precision.unwrap() < 1.0);
        assert!(past.mean_gap.unwrap() < -0.15, "{past:?}");
        assert!(past.states_overreaching > 0);
        assert!(past.filter_precision.unwrap() < 1.0);
    }
}
