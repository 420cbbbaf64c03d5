//! The Lagrange multiplier of one constraint, as OmniSafe's `Lagrange`: a scalar parameter
//! trained by Adam on `-lambda * (J_c - h)`, then clamped to `[0, max]`.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Multiplier state; all of it is saved in checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lagrange {
    /// Current value, >= 0.
    pub lambda: f64,
    /// Adam's learning rate.
    pub lr: f64,
    /// Upper clamp, if any.
    pub max: Option<f64>,
    /// Episode cost limit h.
    pub cost_limit: f64,
    /// Adam first moment.
    m: f64,
    /// Adam second moment.
    v: f64,
    /// Adam steps taken.
    step: u64,
    /// Recent episode cost returns; their mean is J_c.
    window: VecDeque<f64>,
    /// How many episodes J_c averages over (OmniSafe: 10).
    window_len: usize,
}

impl Lagrange {
    /// A multiplier starting at `init`.
    pub fn new(init: f64, lr: f64, max: Option<f64>, cost_limit: f64, window_len: usize) -> Self {
        Self {
            lambda: init.max(0.0),
            lr,
            max,
            cost_limit,
            m: 0.0,
            v: 0.0,
            step: 0,
            window: VecDeque::with_capacity(window_len),
            window_len: window_len.max(1),
        }
    }

    /// Records the cost return of a finished episode.
    pub fn record_episode(&mut self, cost_return: f64) {
        if self.window.len() == self.window_len {
            self.window.pop_front();
        }
        self.window.push_back(cost_return);
    }

    /// J_c: the mean cost return of the recent episodes, if any finished yet.
    pub fn mean_episode_cost(&self) -> Option<f64> {
        (!self.window.is_empty())
            .then(|| self.window.iter().sum::<f64>() / self.window.len() as f64)
    }

    /// One Adam step on `-lambda * (J_c - h)`; no-op before the first episode.
    pub fn update(&mut self) {
        let Some(jc) = self.mean_episode_cost() else {
            return;
        };
        let g = -(jc - self.cost_limit);
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        self.step += 1;
        self.m = b1 * self.m + (1.0 - b1) * g;
        self.v = b2 * self.v + (1.0 - b2) * g * g;
        let t = self.step as i32;
        let denom = (self.v / (1.0 - b2.powi(t))).sqrt() + eps;
        self.lambda -= self.lr / (1.0 - b1.powi(t)) * self.m / denom;
        self.lambda = self.lambda.max(0.0);
        if let Some(max) = self.max {
            self.lambda = self.lambda.min(max);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_rises_when_cost_exceeds_limit_and_falls_back_to_zero() {
        let mut l = Lagrange::new(0.0, 0.1, None, 10.0, 10);
        l.update();
        assert_eq!(l.lambda, 0.0, "no episode yet: no update");
        l.record_episode(30.0);
        for _ in 0..20 {
            l.update();
        }
        // Adam moves ~lr per step in the sign of the violation.
        assert!((l.lambda - 2.0).abs() < 0.05, "lambda = {}", l.lambda);
        for _ in 0..10 {
            l.record_episode(0.0);
        }
        for _ in 0..200 {
            l.update();
        }
        assert_eq!(l.lambda, 0.0, "clamped at zero");
    }

    #[test]
    fn window_keeps_only_recent_episodes_and_max_clamps() {
        let mut l = Lagrange::new(5.0, 1.0, Some(5.5), 0.0, 3);
        for c in [100.0, 1.0, 2.0, 3.0] {
            l.record_episode(c);
        }
        assert_eq!(l.mean_episode_cost(), Some(2.0));
        l.update();
        l.update();
        assert_eq!(l.lambda, 5.5);
    }
}
