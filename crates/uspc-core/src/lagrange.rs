//! The Lagrange multiplier of one constraint, moved one of two ways:
//! - OmniSafe's `Lagrange` (`common/lagrange.py`): a scalar parameter trained by Adam on
//!   `-lambda * (J_c - h)`, then clamped to `[0, max]`;
//! - OmniSafe's `PIDLagrangian` (`common/pid_lagrange.py`, Stooke et al. 2020): a PID controller
//!   on the violation `J_c - h` (see [`PidGains`] and [`Lagrange::update`]).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::config::{LagrangeConfig, LagrangeMethod};

/// Multiplier state; all of it is saved in checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lagrange {
    /// Current value, >= 0.
    pub lambda: f64,
    /// Adam's learning rate (0 and unused for PID).
    pub lr: f64,
    /// Upper clamp of the Adam multiplier, if any (PID: `PidGains::penalty_max`).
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
    /// The PID controller; `None` is Adam, and what a checkpoint saved before the PID existed
    /// reads as (not written when `None`, so an Adam multiplier saves as it always did).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pid: Option<Pid>,
}

/// The constants of OmniSafe's `PIDLagrangian` (names without its `pid_` prefix).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PidGains {
    /// Proportional gain, on the EMA of the violation.
    pub kp: f64,
    /// Integral gain.
    pub ki: f64,
    /// Derivative gain, on the rise of the EMA cost over `d_delay` updates.
    pub kd: f64,
    /// Updates between the two EMA costs the derivative compares (>= 1).
    pub d_delay: usize,
    /// EMA rate of the P term's violation.
    pub delta_p_ema_alpha: f64,
    /// EMA rate of the D term's cost.
    pub delta_d_ema_alpha: f64,
    /// OmniSafe's `sum_norm`: in its `pid_update` it only turns the `penalty_max` clamp off.
    pub sum_norm: bool,
    /// OmniSafe's `diff_norm`: clamps the integral and lambda to `[0, 1]` (and turns the
    /// `penalty_max` clamp off).
    pub diff_norm: bool,
    /// Upper clamp of lambda when neither norm is set.
    pub penalty_max: f64,
}

/// PID controller state, OmniSafe's `PIDLagrangian` fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Pid {
    gains: PidGains,
    /// Integral term `_pid_i`.
    pid_i: f64,
    /// EMA of the violation `_delta_p`.
    delta_p: f64,
    /// EMA of J_c `_cost_d`.
    cost_d: f64,
    /// The last `d_delay` values of `cost_d`, oldest first (`_cost_ds`, starts as `[0]`).
    cost_ds: VecDeque<f64>,
}

impl Pid {
    /// OmniSafe's `pid_update(J_c)`, operation for operation; returns the new lambda.
    fn update(&mut self, jc: f64, cost_limit: f64) -> f64 {
        let g = &self.gains;
        let delta = jc - cost_limit;
        self.pid_i = (self.pid_i + delta * g.ki).max(0.0);
        if g.diff_norm {
            self.pid_i = self.pid_i.clamp(0.0, 1.0);
        }
        let a_p = g.delta_p_ema_alpha;
        self.delta_p = self.delta_p * a_p + (1.0 - a_p) * delta;
        let a_d = g.delta_d_ema_alpha;
        self.cost_d = self.cost_d * a_d + (1.0 - a_d) * jc;
        let oldest = self.cost_ds.front().copied().unwrap_or(0.0);
        let pid_d = (self.cost_d - oldest).max(0.0);
        let pid_o = g.kp * self.delta_p + self.pid_i + g.kd * pid_d;
        let mut penalty = pid_o.max(0.0);
        if g.diff_norm {
            penalty = penalty.min(1.0);
        }
        if !(g.diff_norm || g.sum_norm) {
            penalty = penalty.min(g.penalty_max);
        }
        // A deque of maxlen d_delay: the append drops the oldest once full.
        if self.cost_ds.len() >= g.d_delay {
            self.cost_ds.pop_front();
        }
        self.cost_ds.push_back(self.cost_d);
        penalty
    }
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
            pid: None,
        }
    }

    /// A PID multiplier. As OmniSafe's, `init` seeds the integral term and lambda starts at 0
    /// (its `_cost_penalty`), so lambda stays 0 until the first update.
    pub fn pid(gains: PidGains, init: f64, cost_limit: f64, window_len: usize) -> Self {
        let d_delay = gains.d_delay.max(1);
        let pid = Pid {
            gains: PidGains { d_delay, ..gains },
            pid_i: init,
            delta_p: 0.0,
            cost_d: 0.0,
            cost_ds: VecDeque::from([0.0]),
        };
        Self {
            pid: Some(pid),
            ..Self::new(0.0, 0.0, None, cost_limit, window_len)
        }
    }

    /// The multiplier `cfg.method` selects, starting from `init` (the TD3 learner passes 0 for
    /// unconstrained TD3).
    pub fn from_config(cfg: &LagrangeConfig, init: f64, cost_limit: f64) -> Self {
        match cfg.method {
            LagrangeMethod::Adam => Self::new(init, cfg.lr, cfg.max, cost_limit, cfg.cost_window),
            LagrangeMethod::Pid => Self::pid(cfg.pid_gains(), init, cost_limit, cfg.cost_window),
        }
    }

    /// Which update this multiplier runs.
    pub fn method(&self) -> LagrangeMethod {
        match self.pid {
            Some(_) => LagrangeMethod::Pid,
            None => LagrangeMethod::Adam,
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

    /// One step of the method on J_c; no-op before the first episode.
    pub fn update(&mut self) {
        let Some(jc) = self.mean_episode_cost() else {
            return;
        };
        match self.pid.as_mut() {
            Some(pid) => self.lambda = pid.update(jc, self.cost_limit),
            None => self.adam_step(jc),
        }
    }

    /// One Adam step on `-lambda * (J_c - h)`, then the clamp to `[0, max]`.
    fn adam_step(&mut self, jc: f64) {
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
mod tests;
