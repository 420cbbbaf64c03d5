//! OmniSafe's running observation normaliser (`omnisafe/common/normalizer.py`), with its
//! statistics frozen into an [`ObsScale`] for each policy version.
//!
//! OmniSafe pushes every observation into the running mean and variance as the environment
//! produces it. Here the normaliser is part of the policy that the service publishes, so its
//! statistics move only between versions: the learner pushes an epoch's observations after
//! that epoch's update, and every action of one version sees one normalisation.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::snapshot::ObsScale;

/// Floor of the running std (OmniSafe: `max(std, 1e-2)`).
const STD_FLOOR: f64 = 1e-2;

/// Running per-dimension mean and sum of squared deviations (Chan et al.'s parallel merge, as
/// OmniSafe's `_push`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    mean: Vec<f64>,
    sumsq: Vec<f64>,
    count: u64,
    clip: f64,
}

impl ObsNormalizer {
    /// No data yet, for `dim`-wide observations clipped at `clip` once normalised.
    pub fn new(dim: usize, clip: f64) -> Self {
        Self {
            mean: vec![0.0; dim],
            sumsq: vec![0.0; dim],
            count: 0,
            clip,
        }
    }

    /// Observations pushed so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Merges `[rows, dim]` observations into the statistics.
    pub fn push(&mut self, obs: &[f32]) -> Result<()> {
        let d = self.mean.len();
        if d == 0 || obs.len() % d != 0 {
            return Err(Error::Input(format!(
                "normaliser: {} values are not rows of {d}",
                obs.len()
            )));
        }
        let rows = obs.len() / d;
        if rows == 0 {
            return Ok(());
        }
        let n = rows as f64;
        for j in 0..d {
            let col = obs.iter().skip(j).step_by(d).map(|&x| x as f64);
            let batch_mean = col.clone().sum::<f64>() / n;
            let batch_sumsq: f64 = col.map(|x| (x - batch_mean).powi(2)).sum();
            if self.count == 0 {
                self.mean[j] = batch_mean;
                self.sumsq[j] = batch_sumsq;
                continue;
            }
            let old = self.count as f64;
            let total = old + n;
            let delta = batch_mean - self.mean[j];
            self.mean[j] += delta * n / total;
            self.sumsq[j] += batch_sumsq + delta * delta * old * n / total;
        }
        self.count += rows as u64;
        Ok(())
    }

    /// The frozen normalisation, or `None` while at most one observation has been seen
    /// (OmniSafe then passes observations through unchanged).
    pub fn scale(&self) -> Option<ObsScale> {
        if self.count <= 1 {
            return None;
        }
        let var = |s: &f64| s / (self.count - 1) as f64;
        Some(ObsScale {
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            std: self
                .sumsq
                .iter()
                .map(|s| var(s).sqrt().max(STD_FLOOR) as f32)
                .collect(),
            clip: self.clip as f32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_pushes_match_the_sample_statistics() {
        let data: Vec<f32> = (0..40).map(|i| ((i * 7) % 11) as f32 * 0.5 - 2.0).collect();
        let mut whole = ObsNormalizer::new(2, 5.0);
        whole.push(&data).unwrap();
        let mut parts = ObsNormalizer::new(2, 5.0);
        for chunk in data.chunks(6) {
            parts.push(chunk).unwrap();
        }
        let (a, b) = (whole.scale().unwrap(), parts.scale().unwrap());
        for j in 0..2 {
            let col: Vec<f64> = data.iter().skip(j).step_by(2).map(|&x| x as f64).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let sd =
                (col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (col.len() - 1) as f64).sqrt();
            for (name, s) in [("one push", &a), ("pushes of 3 rows", &b)] {
                assert!((s.mean[j] as f64 - m).abs() < 1e-5, "{name}: mean {j}");
                assert!((s.std[j] as f64 - sd).abs() < 1e-5, "{name}: std {j}");
            }
        }
    }

    #[test]
    fn one_observation_is_no_normalisation_and_std_has_a_floor() {
        let mut n = ObsNormalizer::new(1, 5.0);
        n.push(&[3.0]).unwrap();
        assert_eq!(n.scale(), None);
        n.push(&[3.0]).unwrap();
        let s = n.scale().unwrap();
        assert_eq!((s.mean[0], s.std[0]), (3.0, 0.01));
        assert_eq!(s.apply(&[4.0]), vec![5.0], "clipped at 5");
        assert!(n.push(&[1.0, 2.0, 3.0]).is_ok(), "rows of one");
        assert!(ObsNormalizer::new(2, 5.0).push(&[1.0]).is_err());
    }
}
