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
mod tests {
    use super::*;
    use crate::nn::tensor2;
    use crate::optim::AdamConfig;
    use crate::rng::{fill_uniform, rng_for};

    const OD: usize = 3;
    const AD: usize = 2;

    fn setup(seed: u64) -> (GaussianActor, GaussianActor, Adam) {
        let mut r = rng_for(seed, 0);
        let actor = GaussianActor::new(OD, &[32, 32], vec![-1.0; AD], vec![1.0; AD], &mut r)
            .expect("actor");
        let old = actor.duplicate().expect("dup");
        let opt = Adam::new(actor.vars(), AdamConfig::with_lr(5e-4)).expect("adam");
        (actor, old, opt)
    }

    fn obs_batch(b: usize, seed: u64) -> Vec<f32> {
        let mut v = vec![0f32; b * OD];
        fill_uniform(&mut rng_for(seed, 9), -1.0, 1.0, &mut v);
        v
    }

    /// Per-state softmax of `-|a - target|^2 / 0.01` over the k samples (max-shifted).
    fn target_weights(acts: &[f32], b: usize, k: usize, target: &[f32]) -> Vec<f32> {
        let mut w = vec![0f32; b * k];
        for s in 0..b {
            let logits: Vec<f64> = (0..k)
                .map(|j| {
                    let o = (s * k + j) * AD;
                    -(0..AD)
                        .map(|d| ((acts[o + d] - target[d]) as f64).powi(2))
                        .sum::<f64>()
                        / 0.01
                })
                .collect();
            let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = logits.iter().map(|l| (l - mx).exp()).sum();
            for j in 0..k {
                w[s * k + j] = ((logits[j] - mx).exp() / z) as f32;
            }
        }
        w
    }

    fn mean_dist_to(actor: &GaussianActor, obs: &Tensor, target: &[f32]) -> f64 {
        let (m, _) = actor.dist(obs).expect("dist");
        let m = m.to_vec2::<f32>().expect("vec");
        m.iter()
            .map(|row| {
                row.iter()
                    .zip(target)
                    .map(|(x, t)| ((x - t) as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .sum::<f64>()
            / m.len() as f64
    }

    /// Outcome of [`synthetic`]: start/end distance of the mean to the target, worst KL / eps
    /// ratios over the M-steps, and the largest multipliers used.
    #[derive(Debug)]
    struct Run {
        d0: f64,
        d1: f64,
        worst_m: f64,
        worst_s: f64,
        max_am: f64,
        max_as: f64,
        min_kept: f64,
        backtracked: usize,
    }

    /// 30 updates of a target 0.8 away (per dimension) from the initial mean, each with the old
    /// policy synced to the previous actor and fresh samples from it.
    fn synthetic(lr: f64, cfg: MStepConfig, updates: usize, sync_every: usize) -> Run {
        let (b, k) = (32, 16);
        let (actor, old, _) = setup(11);
        let mut opt = Adam::new(actor.vars(), AdamConfig::with_lr(lr)).expect("adam");
        let obs_h = obs_batch(b, 11);
        let obs = tensor2(&obs_h, b, OD, &Device::Cpu).expect("obs");
        let mut ms = MStep::new(cfg).expect("mstep");
        let (m0, _) = actor.dist(&obs).expect("dist");
        let m0 = m0.mean(0).expect("m").to_vec1::<f32>().expect("v");
        let target: Vec<f32> = m0.iter().map(|m| m + 0.8).collect();
        let d0 = mean_dist_to(&actor, &obs, &target);
        let mut rng = rng_for(12, 3);
        let mut acts = Vec::new();
        let mut r = Run {
            d0,
            d1: d0,
            worst_m: 0.0,
            worst_s: 0.0,
            max_am: 0.0,
            max_as: 0.0,
            min_kept: 1.0,
            backtracked: 0,
        };
        for u in 0..updates {
            if u % sync_every == 0 {
                old.sync_from(&actor).expect("sync");
            }
            old.sample(&obs_h, k, &mut rng, &mut acts).expect("sample");
            let w = target_weights(&acts, b, k, &target);
            let st = ms
                .run(&actor, &old, &mut opt, &obs, &acts, &w, k)
                .expect("run");
            r.worst_m = r.worst_m.max(st.kl_mean / cfg.eps_mean);
            r.worst_s = r.worst_s.max(st.kl_std / cfg.eps_std);
            r.max_am = r.max_am.max(st.alpha_mean);
            r.max_as = r.max_as.max(st.alpha_std);
            r.min_kept = r.min_kept.min(st.step_kept);
            r.backtracked += usize::from(st.step_kept < 1.0);
        }
        r.d1 = mean_dist_to(&actor, &obs, &target);
        r
    }

    #[test]
    fn moves_toward_target_within_both_kl_bounds() {
        let cfg = MStepConfig::default();
        let r = synthetic(5e-4, cfg, 30, 1);
        eprintln!("SYN {r:?}");
        // Measured (seeded, FSRL's 1/(B K) likelihood, safeguard at 1.5): d 1.137 -> 0.553,
        // worst KL_mean 0.18 x eps_mean, worst KL_std 1.43 x eps_std; the safeguard acted in
        // 29 of 30 M-steps, keeping at least 1/4 of the step. The std bound is the one that
        // binds: the mean and std share the network, so pulling the std back slows the mean.
        // With the safeguard holding the KLs, the clipped multipliers of the last iteration
        // stay at 0 here (the raw values, not reset between these M-steps, are <= 0).
        assert!(r.d1 < r.d0 - 0.4, "mean did not move toward target: {r:?}");
        assert!(r.worst_m <= 1.5, "KL_mean exceeded 1.5 x eps_mean: {r:?}");
        assert!(r.worst_s <= 1.5, "KL_std exceeded 1.5 x eps_std: {r:?}");
        assert!(
            r.min_kept > 0.0,
            "the safeguard fell back to the old policy: {r:?}"
        );
    }

    #[test]
    fn fsrl_multipliers_alone_do_not_hold_the_std_bound() {
        // The reason for the safeguard. Measured without it: d 1.137 -> 0.068, worst KL_mean
        // 1.19 x eps_mean but worst KL_std 37.7 x eps_std with alpha_std at its clip 0.5 (and
        // 87 x with MPO's sum-over-k likelihood instead of FSRL's mean).
        let cfg = MStepConfig {
            kl_tolerance: f64::INFINITY,
            ..MStepConfig::default()
        };
        let r = synthetic(5e-4, cfg, 30, 1);
        eprintln!("OFF {r:?}");
        assert!(r.d1 < r.d0 - 0.9, "{r:?}");
        assert!(r.worst_s > 10.0, "{r:?}");
        assert!(
            r.max_as > 0.0,
            "alpha_std must rise while the std bound binds: {r:?}"
        );
        assert_eq!((r.min_kept, r.backtracked), (1.0, 0), "{r:?}");
    }

    #[test]
    fn uniform_weights_barely_move() {
        let (b, k) = (64, 16);
        let (actor, old, mut opt) = setup(21);
        let obs_h = obs_batch(b, 21);
        let obs = tensor2(&obs_h, b, OD, &Device::Cpu).expect("obs");
        let mut acts = Vec::new();
        old.sample(&obs_h, k, &mut rng_for(22, 0), &mut acts)
            .expect("sample");
        let w = vec![1.0 / k as f32; b * k];
        let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
        let st = ms
            .run(&actor, &old, &mut opt, &obs, &acts, &w, k)
            .expect("run");
        eprintln!("{st:?}");
        // Five Adam steps of lr 5e-4 move the std to 2.5 x eps_std before any multiplier can
        // react; the safeguard halves the step once, leaving (measured) KL_mean 0.006 x
        // eps_mean and KL_std 0.62 x eps_std.
        assert_eq!(st.step_kept, 0.5, "{st:?}");
        assert!(st.kl_mean <= ms.cfg.eps_mean, "{st:?}");
        assert!(st.kl_std <= ms.cfg.eps_std, "{st:?}");
        assert!(
            st.kl_mean > 0.0 && st.kl_std > 0.0,
            "policy did not change: {st:?}"
        );
        // The returned KLs are those of the actor handed on.
        let (m_old, s_old) = old.dist(&obs).expect("dist");
        let (m, sd) = actor.dist(&obs).expect("dist");
        let km = scalar(&kl_mean(&m_old, &m, &s_old).expect("kl")).expect("s");
        let ks = scalar(&kl_std(&s_old, &sd).expect("kl")).expect("s");
        assert!((km - st.kl_mean).abs() <= 1e-12 && (ks - st.kl_std).abs() <= 1e-12);
        let (am, as_) = ms.multipliers();
        assert!(am <= 1e-9 && as_ <= 1e-9, "{am} {as_}");
    }

    #[test]
    fn safeguard_falls_back_to_the_old_policy() {
        // A bound no 2^-12 fraction of the step meets: the actor becomes the old policy.
        let (b, k) = (16, 8);
        let (actor, old, mut opt) = setup(41);
        let obs_h = obs_batch(b, 41);
        let obs = tensor2(&obs_h, b, OD, &Device::Cpu).expect("obs");
        let mut acts = Vec::new();
        old.sample(&obs_h, k, &mut rng_for(42, 0), &mut acts)
            .expect("sample");
        let mut w = vec![0f32; b * k];
        for row in w.chunks_mut(k) {
            row[0] = 1.0;
        }
        let cfg = MStepConfig {
            eps_mean: 1e-30,
            eps_std: 1e-30,
            kl_tolerance: 1.0,
            ..MStepConfig::default()
        };
        let mut ms = MStep::new(cfg).expect("mstep");
        let st = ms
            .run(&actor, &old, &mut opt, &obs, &acts, &w, k)
            .expect("run");
        assert_eq!(
            (st.step_kept, st.kl_mean, st.kl_std),
            (0.0, 0.0, 0.0),
            "{st:?}"
        );
        assert!(opt.step_count() > 0);
        let (m_old, _) = old.dist(&obs).expect("dist");
        let (m, _) = actor.dist(&obs).expect("dist");
        let diff = (m - m_old)
            .expect("d")
            .abs()
            .expect("a")
            .max_all()
            .expect("m");
        assert_eq!(diff.to_scalar::<f32>().expect("s"), 0.0);
    }

    #[test]
    fn dual_rule_is_fsrl_adam() {
        // A hand-run of two Adam steps on a raw multiplier from 0 with gradient eps - kl.
        let mut s = ScalarAdam::default();
        let d1 = s.delta(-0.01, 1, 0.1);
        // First Adam step is lr * sign(g) (up to eps): raw goes 0 -> +0.1.
        assert!((d1 + 0.1).abs() < 1e-6, "{d1}");
        let d2 = s.delta(-0.02, 2, 0.1);
        let m = 0.9 * (0.1 * -0.01) + 0.1 * -0.02;
        let v = 0.999 * (0.001 * 1e-4) + 0.001 * 4e-4;
        let want = 0.1 / (1.0 - 0.81) * m / ((v / (1.0 - 0.999f64.powi(2))).sqrt() + 1e-8);
        assert!((d2 - want).abs() < 1e-9, "{d2} vs {want}");
        let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
        ms.alpha_mean = 3.0;
        ms.alpha_std = -2.0;
        assert_eq!(ms.multipliers(), (0.5, 0.0));
        ms.reset();
        assert_eq!((ms.alpha_mean, ms.alpha_std), (0.0, 0.0));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (b, k) = (4, 3);
        let (actor, old, mut opt) = setup(31);
        let obs_h = obs_batch(b, 31);
        let obs = tensor2(&obs_h, b, OD, &Device::Cpu).expect("obs");
        let acts = vec![0.1f32; b * k * AD];
        let w = vec![1.0 / k as f32; b * k];
        let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
        let bad = |r: Result<MStepStats>| matches!(r, Err(Error::Input(_)));
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &w[1..], k)));
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts[1..], &w, k)));
        let mut wn = w.clone();
        wn[2] = f32::NAN;
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wn, k)));
        let mut an = acts.clone();
        an[0] = f32::INFINITY;
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &an, &w, k)));
        let mut wu = w.clone();
        wu[0] = 0.9;
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wu, k)));
        let mut wneg = w.clone();
        wneg[0] = -0.1;
        wneg[1] += 0.1;
        wneg[2] += 0.0;
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wneg, k)));
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &w, 0)));
        let obs_bad = tensor2(&obs_h[..b * 2], b, 2, &Device::Cpu).expect("obs");
        assert!(bad(ms.run(&actor, &old, &mut opt, &obs_bad, &acts, &w, k)));
        // Nothing was stepped by the rejected calls.
        assert_eq!(opt.step_count(), 0);
        let cfg = MStepConfig {
            iterations: 0,
            ..MStepConfig::default()
        };
        assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
        let cfg = MStepConfig {
            eps_std: -1.0,
            ..MStepConfig::default()
        };
        assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
        for tol in [0.5, f64::NAN] {
            let cfg = MStepConfig {
                kl_tolerance: tol,
                ..MStepConfig::default()
            };
            assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
        }
        let cfg = MStepConfig {
            kl_tolerance: f64::INFINITY,
            ..MStepConfig::default()
        };
        assert!(MStep::new(cfg).is_ok());
    }
}
