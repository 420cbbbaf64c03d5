//! CVPO's M-step: fit the parametric actor to the E-step's weighted samples under a decoupled
//! KL trust region, as FSRL does.
//!
//! With states `[B, obs]`, actions `a_bk` sampled from the old policy (`[B, K, act]`) and E-step
//! weights `q_bk` (each row sums to 1), the policy is decoupled into a mean part (new mean, old
//! std) and a std part (old mean, new std) and trained on
//!
//! ```text
//! loss_p = -1/(B K) sum_b sum_k q_bk [log N(a_bk; mean, old_std) + log N(a_bk; old_mean, std)]
//! loss   = loss_p + alpha_mean * (kl_mean - eps_mean) + alpha_std * (kl_std - eps_std)
//! ```
//!
//! with the multipliers held constant in the actor gradient. The penalty has this sign (FSRL's
//! `loss_kl`) so that a positive multiplier pulls the KL *down*; written as `alpha * (eps - kl)`
//! it would reward moving away from the old policy. The likelihood is normalised as FSRL's
//! `torch.mean(weights * (log_prob_mean + log_prob_std))` over the `[K, B]` weight matrix: an
//! average over both samples and states, although each state's weights already sum to 1. That
//! is MPO's "sum over k, mean over b" divided by K, so the likelihood pulls K times weaker
//! against the KL penalties (which are means over states) than in MPO's form.
//!
//! Beyond FSRL, a trust-region safeguard ends each M-step: if either KL of the resulting actor
//! exceeds `kl_tolerance` (default 1.5) times its bound, the actor's parameters are halved back
//! toward the old policy's until both hold (see [`MStep::run`]). FSRL's multipliers, clipped to
//! `alpha_max = 0.5`, do not hold the tight std bound by themselves: on the synthetic test of
//! this module the std KL reaches ~38 x `eps_std` without the safeguard (~87 x with MPO's
//! normalisation), with `alpha_std` pinned at its clip.
//!
//! Multipliers follow FSRL exactly: each is a raw scalar trained by Adam (PyTorch defaults,
//! lr `alpha_lr`) on `alpha * (eps - kl)` with the KL taken as a constant, i.e. the raw value
//! steps by `-adam(eps - kl)` and so grows while the KL exceeds its bound; the value used in the
//! actor loss is `clip(raw, 0, alpha_max)`, the raw value itself is not projected. Adam rather
//! than a plain gradient step matters: `eps - kl` is of order 1e-3, so a plain step of lr 0.1
//! would barely move the multipliers, while Adam's normalised step moves them by about `alpha_lr`
//! per iteration. As in FSRL the dual step of each iteration comes first, from the KL of the
//! current actor, and its clipped result weighs that iteration's actor step. FSRL zeroes the
//! multipliers and their Adam state once per data collection (`pre_update_fn`); [`MStep::reset`]
//! is that hook, and the state otherwise persists across [`MStep::run`] calls.

use candle_core::{Device, Tensor};

use crate::algo::cvpo::gaussian::{kl_mean, kl_std, log_prob, GaussianActor};
use crate::error::{Error, Result};
use crate::optim::Adam;

/// M-step hyperparameters (FSRL's `mstep_*`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MStepConfig {
    /// Bound on the mean part of the KL, > 0.
    pub eps_mean: f64,
    /// Bound on the std part of the KL, > 0.
    pub eps_std: f64,
    /// Adam learning rate of the multipliers, > 0.
    pub alpha_lr: f64,
    /// Upper clip of the multipliers used in the actor loss, >= 0.
    pub alpha_max: f64,
    /// Actor (and dual) steps per M-step, >= 1.
    pub iterations: usize,
    /// Trust-region safeguard (beyond FSRL), >= 1: if after the last step `kl_mean >
    /// kl_tolerance * eps_mean` or `kl_std > kl_tolerance * eps_std`, the actor is pulled back
    /// toward the old policy until both hold (see [`MStep::run`]). `f64::INFINITY` turns it off
    /// and leaves FSRL's soft bounds alone.
    pub kl_tolerance: f64,
}

impl Default for MStepConfig {
    /// FSRL's bounds and dual settings, with 5 iterations per M-step and the KL safeguard at
    /// 1.5 times the bounds.
    fn default() -> Self {
        Self {
            eps_mean: 0.005,
            eps_std: 0.0005,
            alpha_lr: 0.1,
            alpha_max: 0.5,
            iterations: 5,
            kl_tolerance: 1.5,
        }
    }
}

impl MStepConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.eps_mean) || !pos(self.eps_std) || !pos(self.alpha_lr) {
            return Err(Error::Config(format!(
                "M-step eps_mean, eps_std and alpha_lr must be finite and > 0, got {}, {}, {}",
                self.eps_mean, self.eps_std, self.alpha_lr
            )));
        }
        if !self.alpha_max.is_finite() || self.alpha_max < 0.0 {
            return Err(Error::Config(format!(
                "M-step alpha_max must be finite and >= 0, got {}",
                self.alpha_max
            )));
        }
        // +inf (safeguard off) passes.
        if self.kl_tolerance.is_nan() || self.kl_tolerance < 1.0 {
            return Err(Error::Config(format!(
                "M-step kl_tolerance must be >= 1 (or +inf), got {}",
                self.kl_tolerance
            )));
        }
        if self.iterations == 0 {
            return Err(Error::Config("M-step iterations must be >= 1".into()));
        }
        Ok(())
    }
}

/// What one M-step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MStepStats {
    /// Total actor loss of the last iteration (before its step).
    pub loss: f64,
    /// Mean part of the KL from the old policy to the actor after the last step.
    pub kl_mean: f64,
    /// Std part of the KL from the old policy to the actor after the last step.
    pub kl_std: f64,
    /// Clipped mean multiplier used in the last iteration.
    pub alpha_mean: f64,
    /// Clipped std multiplier used in the last iteration.
    pub alpha_std: f64,
    /// Fraction of the M-step's parameter change that was kept: 1 when the safeguard did not
    /// act, `2^-n` after `n` halvings, 0 when the actor was reset to the old policy.
    pub step_kept: f64,
}

/// PyTorch-default Adam moments of one scalar.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct ScalarAdam {
    m: f64,
    v: f64,
}

/// Halvings the trust-region safeguard tries before resetting the actor to the old policy.
const MAX_BACKTRACKS: usize = 12;

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl ScalarAdam {
    /// The Adam update (to subtract) for gradient `g` at step `t` (1-based).
    fn delta(&mut self, g: f64, t: u64, lr: f64) -> f64 {
        self.m = BETA1 * self.m + (1.0 - BETA1) * g;
        self.v = BETA2 * self.v + (1.0 - BETA2) * g * g;
        let t = t.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - BETA1.powi(t);
        let bc2 = 1.0 - BETA2.powi(t);
        lr / bc1 * self.m / ((self.v / bc2).sqrt() + ADAM_EPS)
    }
}

/// The M-step with its two KL multipliers.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct MStep {
    /// Hyperparameters.
    pub cfg: MStepConfig,
    /// Raw (unclipped) multiplier of the mean KL; the loss uses `clip(alpha_mean, 0, alpha_max)`.
    pub alpha_mean: f64,
    /// Raw (unclipped) multiplier of the std KL; the loss uses `clip(alpha_std, 0, alpha_max)`.
    pub alpha_std: f64,
    adam_mean: ScalarAdam,
    adam_std: ScalarAdam,
    dual_steps: u64,
}

impl MStep {
    /// An M-step with zero multipliers; fails on an invalid config.
    pub fn new(cfg: MStepConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            alpha_mean: 0.0,
            alpha_std: 0.0,
            adam_mean: ScalarAdam::default(),
            adam_std: ScalarAdam::default(),
            dual_steps: 0,
        })
    }

    /// Zeroes the multipliers and their Adam state (FSRL's `pre_update_fn`, once per data
    /// collection).
    pub fn reset(&mut self) {
        self.alpha_mean = 0.0;
        self.alpha_std = 0.0;
        self.adam_mean = ScalarAdam::default();
        self.adam_std = ScalarAdam::default();
        self.dual_steps = 0;
    }

    /// The multipliers as the actor loss uses them, `(mean, std)`, clipped to `[0, alpha_max]`.
    pub fn multipliers(&self) -> (f64, f64) {
        let clip = |a: f64| a.clamp(0.0, self.cfg.alpha_max);
        (clip(self.alpha_mean), clip(self.alpha_std))
    }

    /// Runs `cfg.iterations` dual-then-actor steps, then the trust-region safeguard: while the
    /// decoupled KLs of `actor` exceed `cfg.kl_tolerance` times their bounds, `actor`'s
    /// parameters move halfway back to `old`'s (at most `MAX_BACKTRACKS` = 12 halvings, then
    /// `actor` becomes a copy of `old`), so the returned KLs are within tolerance. `obs` is `[B,
    /// obs]`; `actions` the `[B, k, act]` samples drawn from `old`; `weights` the `[B, k]` E-step
    /// weights (non-negative, rows summing to 1). `opt` must hold `actor`'s variables (its
    /// moments are left as the steps made them); `old` is only read and must have `actor`'s
    /// architecture.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        actor: &GaussianActor,
        old: &GaussianActor,
        opt: &mut Adam,
        obs: &Tensor,
        actions: &[f32],
        weights: &[f32],
        k: usize,
    ) -> Result<MStepStats> {
        self.cfg.validate()?;
        let fit = Fit::new(actor, old, obs, actions, weights, k)?;
        let (loss, (alpha_mean, alpha_std)) = self.fit_actor(actor, opt, &fit)?;
        let (kl, step_kept) = self.safeguard(actor, old, &fit)?;
        Ok(MStepStats {
            loss,
            kl_mean: kl.0,
            kl_std: kl.1,
            alpha_mean,
            alpha_std,
            step_kept,
        })
    }

    /// The `cfg.iterations` dual-then-actor steps; returns the last iteration's total loss and
    /// the clipped multipliers it used.
    fn fit_actor(
        &mut self,
        actor: &GaussianActor,
        opt: &mut Adam,
        fit: &Fit,
    ) -> Result<(f64, (f64, f64))> {
        let (eps_m, eps_s) = (self.cfg.eps_mean, self.cfg.eps_std);
        let mut loss_last = 0f64;
        let (mut am, mut as_) = self.multipliers();
        for _ in 0..self.cfg.iterations {
            let (mean, std) = actor.dist(fit.obs)?;
            let lp = (log_prob(&mean, &fit.old_std, &fit.acts)?
                + log_prob(&fit.old_mean, &std, &fit.acts)?)?;
            let loss_p = ((lp * &fit.w)?.sum_all()? * (-1.0 / fit.rows as f64))?;
            let kl_m = kl_mean(&fit.old_mean, &mean, &fit.old_std)?;
            let kl_s = kl_std(&fit.old_std, &std)?;
            let (km, ks) = (scalar(&kl_m)?, scalar(&kl_s)?);
            if !km.is_finite() || !ks.is_finite() {
                return Err(Error::Input(format!(
                    "M-step: non-finite KL (mean {km}, std {ks})"
                )));
            }

            // Dual step first, from the current KL (FSRL's order).
            (am, as_) = self.dual_step(km, ks);

            let loss = ((loss_p + ((kl_m - eps_m)? * am)?)? + ((kl_s - eps_s)? * as_)?)?;
            loss_last = scalar(&loss)?;
            if !loss_last.is_finite() {
                return Err(Error::Input("M-step: non-finite loss".into()));
            }
            let grads = loss.backward()?;
            opt.step(&grads)?;
        }
        Ok((loss_last, (am, as_)))
    }

    /// One Adam step of both raw multipliers on `alpha * (eps - kl)`; returns the clipped
    /// multipliers the actor step then uses.
    fn dual_step(&mut self, km: f64, ks: f64) -> (f64, f64) {
        self.dual_steps += 1;
        let lr = self.cfg.alpha_lr;
        let (eps_m, eps_s) = (self.cfg.eps_mean, self.cfg.eps_std);
        self.alpha_mean -= self.adam_mean.delta(eps_m - km, self.dual_steps, lr);
        self.alpha_std -= self.adam_std.delta(eps_s - ks, self.dual_steps, lr);
        self.multipliers()
    }

    /// The trust-region safeguard (beyond FSRL): returns the KLs `(mean, std)` of the actor
    /// handed on and the fraction of the parameter change that was kept.
    fn safeguard(
        &self,
        actor: &GaussianActor,
        old: &GaussianActor,
        fit: &Fit,
    ) -> Result<((f64, f64), f64)> {
        let tol = self.cfg.kl_tolerance;
        let (eps_m, eps_s) = (self.cfg.eps_mean, self.cfg.eps_std);
        // `!(a <= b)` so that a NaN KL also triggers the pull-back.
        let outside = |(km, ks): (f64, f64)| !(km <= tol * eps_m && ks <= tol * eps_s);
        // The KL of the policy actually handed on, after the last step.
        let mut kl = fit.kl_of(actor)?;
        let mut step_kept = 1.0;
        if outside(kl) {
            // Halve the parameter change relative to the old policy (theta <- (theta +
            // theta_old) / 2, i.e. theta_old + 2^-n (theta_new - theta_old)) until both KLs are
            // within tolerance. The KLs vanish at the old parameters, so this ends; after
            // MAX_BACKTRACKS halvings the actor is the old policy.
            for _ in 0..MAX_BACKTRACKS {
                actor.net.polyak_from(&old.net, 0.5)?;
                step_kept *= 0.5;
                kl = fit.kl_of(actor)?;
                if !outside(kl) {
                    break;
                }
            }
            if outside(kl) {
                actor.sync_from(old)?;
                step_kept = 0.0;
                kl = fit.kl_of(actor)?;
            }
        }
        Ok((kl, step_kept))
    }
}

/// The fixed data of one M-step: the states, the sampled actions and their E-step weights as
/// tensors, and the old policy's (detached) distribution at the states.
struct Fit<'o> {
    obs: &'o Tensor,
    /// `[B, k, act]`.
    acts: Tensor,
    /// `[B, k]`.
    w: Tensor,
    old_mean: Tensor,
    old_std: Tensor,
    /// `B * k`, the likelihood's normaliser.
    rows: usize,
}

impl<'o> Fit<'o> {
    /// Checks the inputs of [`MStep::run`] and builds its tensors.
    fn new(
        actor: &GaussianActor,
        old: &GaussianActor,
        obs: &'o Tensor,
        actions: &[f32],
        weights: &[f32],
        k: usize,
    ) -> Result<Self> {
        let (b, od) = obs.dims2()?;
        let a = actor.act_dim();
        check_inputs(actor, old, (b, od), actions, weights, k)?;
        let dev = obs.device();
        let acts = Tensor::from_slice(actions, (b, k, a), dev)?;
        let w = Tensor::from_slice(weights, (b, k), dev)?;
        let (old_mean, old_std) = old.dist(obs)?;
        Ok(Self {
            obs,
            acts,
            w,
            old_mean: old_mean.detach(),
            old_std: old_std.detach(),
            rows: b * k,
        })
    }

    /// The decoupled KLs `(mean, std)` from the old policy to `actor` at the states.
    fn kl_of(&self, actor: &GaussianActor) -> Result<(f64, f64)> {
        let (mean, std) = actor.dist(self.obs)?;
        let km = scalar(&kl_mean(&self.old_mean, &mean.detach(), &self.old_std)?)?;
        let ks = scalar(&kl_std(&self.old_std, &std.detach())?)?;
        Ok((km, ks))
    }
}

/// Sizes and values of [`MStep::run`]'s inputs: `b x od` observations matching both policies,
/// `b * k * act` finite actions and `b * k` non-negative weights whose rows sum to 1.
fn check_inputs(
    actor: &GaussianActor,
    old: &GaussianActor,
    (b, od): (usize, usize),
    actions: &[f32],
    weights: &[f32],
    k: usize,
) -> Result<()> {
    let a = actor.act_dim();
    if b == 0 || k == 0 {
        return Err(Error::Input(format!(
            "M-step needs B >= 1 states and k >= 1 samples, got {b} x {k}"
        )));
    }
    if od != actor.obs_dim() || old.obs_dim() != od || old.act_dim() != a {
        return Err(Error::Input(format!(
            "M-step: observations have {od} features; actor expects {} -> {a}, old policy \
             {} -> {}",
            actor.obs_dim(),
            old.obs_dim(),
            old.act_dim()
        )));
    }
    if actions.len() != b * k * a {
        return Err(Error::Input(format!(
            "M-step: {} action values, expected B * k * act = {}",
            actions.len(),
            b * k * a
        )));
    }
    if weights.len() != b * k {
        return Err(Error::Input(format!(
            "M-step: {} weights, expected B * k = {}",
            weights.len(),
            b * k
        )));
    }
    if actions.iter().any(|v| !v.is_finite()) {
        return Err(Error::Input("M-step: non-finite action".into()));
    }
    if weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
        return Err(Error::Input(
            "M-step: weights must be finite and non-negative".into(),
        ));
    }
    for (i, row) in weights.chunks(k).enumerate() {
        let s: f64 = row.iter().map(|&w| w as f64).sum();
        // f32 softmax rows sum to 1 within a few ulps per entry; 1e-3 catches real mistakes.
        if (s - 1.0).abs() > 1e-3 {
            return Err(Error::Input(format!(
                "M-step: weights of state {i} sum to {s}, not 1"
            )));
        }
    }
    Ok(())
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_device(&Device::Cpu)?.to_scalar::<f32>()? as f64)
}

#[cfg(test)]
mod tests;
