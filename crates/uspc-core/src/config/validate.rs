//! [`Config::validate`]: every value against its valid range, section by section, the first
//! failure reported as `"<section>.<key>: <why>"`.

use super::*;

const MAX_WIDTH: usize = 8192;
const MAX_LAYERS: usize = 8;
const MAX_BATCH: usize = 65_536;
const MAX_BUFFER: usize = 50_000_000;
const MAX_MEMBERS: usize = 64;
const MAX_ANCHORS: usize = 4096;

impl Config {
    /// Checks every value against its valid range.
    ///
    /// The checks run in a fixed order and the first failure is reported, as
    /// `"<section>.<key>: <why>"`.
    pub fn validate(&self) -> Result<()> {
        let (t, d, l, u) = (&self.train, &self.td3, &self.lagrange, &self.uspc);
        check_train(t)?;
        check_hidden_layers(d, u)?;
        check_td3_schedule(d)?;
        check_rates(d, l, u)?;
        check_lagrange(l)?;
        check_cvpo(&self.cvpo)?;
        check_onpolicy(&self.onpolicy)?;
        check_uspc(u)?;
        check_thresholds(l, u)
    }
}

/// A refusal of config key `key`.
fn bad(key: &str, why: &str) -> Result<()> {
    Err(Error::Config(format!("{key}: {why}")))
}

/// Finite and in `[0, 1]`.
fn unit(x: f64) -> bool {
    x.is_finite() && (0.0..=1.0).contains(&x)
}

/// Finite and `> 0`.
pub(super) fn pos(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

/// Finite and `>= 0`.
fn nonneg(x: f64) -> bool {
    x.is_finite() && x >= 0.0
}

/// Loop lengths, ratio and sizes of `[train]`.
fn check_train(t: &TrainConfig) -> Result<()> {
    if t.steps == 0 {
        return bad("train.steps", "must be at least 1");
    }
    if t.update_every == 0 {
        return bad("train.update_every", "must be at least 1");
    }
    if !pos(t.utd_ratio) || t.utd_ratio > 1000.0 {
        return bad("train.utd_ratio", "must be in (0, 1000]");
    }
    if t.batch_size == 0 || t.batch_size > MAX_BATCH {
        return bad("train.batch_size", &format!("must be in 1..={MAX_BATCH}"));
    }
    if t.buffer_capacity == 0 || t.buffer_capacity > MAX_BUFFER {
        return bad(
            "train.buffer_capacity",
            &format!("must be in 1..={MAX_BUFFER}"),
        );
    }
    Ok(())
}

/// Hidden sizes of the TD3 networks and of the safe set network.
fn check_hidden_layers(d: &Td3Config, u: &UspcConfig) -> Result<()> {
    for (key, sizes) in [
        ("td3.hidden", &d.hidden),
        ("uspc.ssn_hidden", &u.ssn_hidden),
    ] {
        if sizes.is_empty() || sizes.len() > MAX_LAYERS {
            return bad(key, &format!("needs 1..={MAX_LAYERS} hidden layers"));
        }
        if sizes.iter().any(|&h| h == 0 || h > MAX_WIDTH) {
            return bad(key, &format!("every width must be in 1..={MAX_WIDTH}"));
        }
    }
    Ok(())
}

/// TD3's discount, target rate and policy delay.
fn check_td3_schedule(d: &Td3Config) -> Result<()> {
    if !(d.gamma.is_finite() && (0.0..1.0).contains(&d.gamma)) {
        return bad("td3.gamma", "must be in [0, 1)");
    }
    if !(unit(d.polyak) && d.polyak > 0.0) {
        return bad("td3.polyak", "must be in (0, 1]");
    }
    if d.policy_delay == 0 {
        return bad("td3.policy_delay", "must be at least 1");
    }
    Ok(())
}

/// Noise scales, learning rates and the other real-valued knobs of TD3, the multipliers and
/// USPC, which must be finite and non-negative or positive.
fn check_rates(d: &Td3Config, l: &LagrangeConfig, u: &UspcConfig) -> Result<()> {
    for (key, x) in [
        ("td3.exploration_noise", d.exploration_noise),
        ("td3.policy_noise", d.policy_noise),
        ("td3.noise_clip", d.noise_clip),
        ("uspc.beta", u.beta),
        ("uspc.lipschitz", u.lipschitz),
        ("lagrange.init", l.init),
        ("lagrange.lr", l.lr),
    ] {
        if !nonneg(x) {
            return bad(key, "must be finite and >= 0");
        }
    }
    for (key, x) in [
        ("td3.actor_lr", d.actor_lr),
        ("td3.critic_lr", d.critic_lr),
        ("uspc.ssn_lr", u.ssn_lr),
        ("uspc.std_eps", u.std_eps),
    ] {
        if !pos(x) {
            return bad(key, "must be finite and > 0");
        }
    }
    if let Some(g) = d.max_grad_norm {
        if !pos(g) {
            return bad("td3.max_grad_norm", "must be finite and > 0");
        }
    }
    Ok(())
}

/// The multiplier clamp and cost window of `[lagrange]` (its cost limits are checked with the
/// other thresholds).
fn check_lagrange(l: &LagrangeConfig) -> Result<()> {
    if let Some(m) = l.max {
        if !nonneg(m) {
            return bad("lagrange.max", "must be finite and >= 0");
        }
    }
    if l.cost_window == 0 || l.cost_window > 100_000 {
        return bad("lagrange.cost_window", "must be in 1..=100000");
    }
    if l.method == LagrangeMethod::Pid && l.max.is_some() {
        return bad(
            "lagrange.max",
            "clamps the adam multiplier only; method pid clamps with lagrange.pid_penalty_max",
        );
    }
    check_pid(l)
}

/// The `pid_*` keys of `[lagrange]`, checked whichever method runs (a preset carries them).
fn check_pid(l: &LagrangeConfig) -> Result<()> {
    for (key, x) in [
        ("lagrange.pid_kp", l.pid_kp),
        ("lagrange.pid_ki", l.pid_ki),
        ("lagrange.pid_kd", l.pid_kd),
        ("lagrange.pid_penalty_max", l.pid_penalty_max),
    ] {
        if !nonneg(x) {
            return bad(key, "must be finite and >= 0");
        }
    }
    for (key, a) in [
        ("lagrange.pid_delta_p_ema_alpha", l.pid_delta_p_ema_alpha),
        ("lagrange.pid_delta_d_ema_alpha", l.pid_delta_d_ema_alpha),
    ] {
        // 1 would freeze the average at its start, 0, for good.
        if !(a.is_finite() && (0.0..1.0).contains(&a)) {
            return bad(key, "must be in [0, 1)");
        }
    }
    if l.pid_d_delay == 0 || l.pid_d_delay > 100_000 {
        return bad("lagrange.pid_d_delay", "must be in 1..=100000");
    }
    Ok(())
}

/// Every value of `[cvpo]`.
fn check_cvpo(cv: &CvpoConfig) -> Result<()> {
    if cv.samples == 0 || cv.samples > MAX_ANCHORS {
        return bad("cvpo.samples", &format!("must be in 1..={MAX_ANCHORS}"));
    }
    if cv.n_step == 0 || cv.n_step > 64 {
        return bad("cvpo.n_step", "must be in 1..=64");
    }
    if !(1..=2).contains(&cv.reward_critics) {
        return bad("cvpo.reward_critics", "must be 1 or 2");
    }
    if cv.mstep_iterations == 0 || cv.mstep_iterations > 1000 {
        return bad("cvpo.mstep_iterations", "must be in 1..=1000");
    }
    if !(unit(cv.tau) && cv.tau > 0.0) {
        return bad("cvpo.tau", "must be in (0, 1]");
    }
    for (key, x) in [
        ("cvpo.estep_kl", cv.estep_kl),
        ("cvpo.mstep_kl_mean", cv.mstep_kl_mean),
        ("cvpo.mstep_kl_std", cv.mstep_kl_std),
        ("cvpo.mstep_alpha_lr", cv.mstep_alpha_lr),
        ("cvpo.actor_lr", cv.actor_lr),
        ("cvpo.critic_lr", cv.critic_lr),
    ] {
        if !pos(x) {
            return bad(key, "must be finite and > 0");
        }
    }
    if !nonneg(cv.mstep_alpha_max) {
        return bad("cvpo.mstep_alpha_max", "must be finite and >= 0");
    }
    if cv.hidden.is_empty()
        || cv.hidden.len() > MAX_LAYERS
        || cv.hidden.iter().any(|&h| h == 0 || h > MAX_WIDTH)
    {
        return bad(
            "cvpo.hidden",
            &format!("needs 1..={MAX_LAYERS} layers of width 1..={MAX_WIDTH}"),
        );
    }
    Ok(())
}

/// Every value of `[onpolicy]`.
fn check_onpolicy(o: &OnPolicyConfig) -> Result<()> {
    if o.steps_per_epoch == 0 || o.steps_per_epoch > MAX_BUFFER as u64 {
        return bad(
            "onpolicy.steps_per_epoch",
            &format!("must be in 1..={MAX_BUFFER}"),
        );
    }
    for (key, n, max) in [
        ("onpolicy.update_iters", o.update_iters, 10_000),
        ("onpolicy.batch_size", o.batch_size, MAX_BATCH),
        ("onpolicy.cg_iters", o.cg_iters, 1_000),
        ("onpolicy.line_search_steps", o.line_search_steps, 1_000),
    ] {
        if n == 0 || n > max {
            return bad(key, &format!("must be in 1..={max}"));
        }
    }
    for (key, x) in [
        ("onpolicy.gamma", o.gamma),
        ("onpolicy.lam", o.lam),
        ("onpolicy.lam_c", o.lam_c),
    ] {
        if !unit(x) {
            return bad(key, "must be in [0, 1]");
        }
    }
    for (key, x) in [
        ("onpolicy.target_kl", o.target_kl),
        ("onpolicy.clip", o.clip),
        ("onpolicy.actor_lr", o.actor_lr),
        ("onpolicy.critic_lr", o.critic_lr),
        ("onpolicy.max_grad_norm", o.max_grad_norm),
        ("onpolicy.obs_clip", o.obs_clip),
    ] {
        if !pos(x) {
            return bad(key, "must be finite and > 0");
        }
    }
    for (key, x) in [
        ("onpolicy.entropy_coef", o.entropy_coef),
        ("onpolicy.critic_norm_coef", o.critic_norm_coef),
        ("onpolicy.cg_damping", o.cg_damping),
    ] {
        if !nonneg(x) {
            return bad(key, "must be finite and >= 0");
        }
    }
    if !(o.line_search_decay > 0.0 && o.line_search_decay < 1.0) {
        return bad("onpolicy.line_search_decay", "must be in (0, 1)");
    }
    if o.hidden.is_empty()
        || o.hidden.len() > MAX_LAYERS
        || o.hidden.iter().any(|&h| h == 0 || h > MAX_WIDTH)
    {
        return bad(
            "onpolicy.hidden",
            &format!("needs 1..={MAX_LAYERS} layers of width 1..={MAX_WIDTH}"),
        );
    }
    Ok(())
}

/// Ensemble size, anchor counts and SSN rate of `[uspc]`.
fn check_uspc(u: &UspcConfig) -> Result<()> {
    if u.ensemble_size == 0 || u.ensemble_size > MAX_MEMBERS {
        return bad(
            "uspc.ensemble_size",
            &format!("must be in 1..={MAX_MEMBERS}"),
        );
    }
    if u.k_loc > MAX_ANCHORS || u.k_glob > MAX_ANCHORS {
        return bad(
            "uspc.k_loc / k_glob",
            &format!("must be at most {MAX_ANCHORS}"),
        );
    }
    if !(unit(u.ssn_alpha) && u.ssn_alpha > 0.0) {
        return bad("uspc.ssn_alpha", "must be in (0, 1]");
    }
    Ok(())
}

/// Explicit per-constraint limits: episode cost limits and Q-unit thresholds.
fn check_thresholds(l: &LagrangeConfig, u: &UspcConfig) -> Result<()> {
    for (key, v) in [
        ("lagrange.cost_limits", &l.cost_limits),
        ("uspc.threshold_q", &u.threshold_q),
    ] {
        if let Some(v) = v {
            if v.is_empty() || v.iter().any(|x| !nonneg(*x)) {
                return bad(key, "needs one finite value >= 0 per constraint");
            }
        }
    }
    Ok(())
}
