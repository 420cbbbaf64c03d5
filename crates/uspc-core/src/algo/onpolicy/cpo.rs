//! CPO's epoch update (OmniSafe's `CPO._update_actor` on `NaturalPG._update`): one
//! trust-region step of the actor over the whole epoch, then `update_iters` shuffled passes of
//! the critics.
//!
//! The losses are `PolicyGradient._loss_pi`'s unclipped `-mean(ratio A_r)` and
//! `CPO._loss_pi_cost`'s `mean(ratio A_c)`; their gradients at the old policy are `-g` and
//! `b`, the step is [`cpo_step`]'s and the line search is [`line_search`]'s, evaluated with the
//! actor's parameters set to each trial and restored after.

use super::actor::{self, kl_mean_all};
use super::cpo_step::{cpo_step, line_search, CpoConfig, DualFormula};
use super::learner::{EpochData, EpochStats, OnPolicyLearner};
use crate::config::CpoDual;
use crate::error::Result;

/// `(-mean(ratio A_r), mean(ratio A_c))` under the current actor, as scalar tensors.
fn losses(
    l: &OnPolicyLearner,
    d: &EpochData,
) -> Result<(candle_core::Tensor, candle_core::Tensor)> {
    let dist = l.actor.dist(&d.obs)?;
    let ratio = (actor::log_prob(&dist, &d.act)? - &d.logp)?.exp()?;
    let reward = (&ratio * &d.adv_r)?.mean_all()?.neg()?;
    let cost = (&ratio * &d.adv_c[0])?.mean_all()?;
    Ok((reward, cost))
}

/// The step's settings from `[onpolicy]`.
fn settings(l: &OnPolicyLearner) -> CpoConfig {
    let o = &l.base.cfg.onpolicy;
    CpoConfig {
        target_kl: o.target_kl,
        cg_iters: o.cg_iters,
        decay: o.line_search_decay,
        total_steps: o.line_search_steps,
        dual: match o.cpo_dual {
            CpoDual::Exact => DualFormula::Exact,
            CpoDual::Omnisafe => DualFormula::OmniSafe,
        },
        ..CpoConfig::default()
    }
}

/// The actor's trust-region step; returns the reward loss after it.
fn actor_step(l: &mut OnPolicyLearner, d: &EpochData) -> Result<f32> {
    let cfg = settings(l);
    let c = l.cost_violation();
    let theta_old = l.actor.flat_params()?;
    // One forward pass over the epoch; each loss back-propagates through it on its own.
    let (loss_r, loss_c) = losses(l, d)?;
    let g: Vec<f64> = l
        .actor
        .flat_grad(&loss_r.backward()?)?
        .iter()
        .map(|x| -x)
        .collect();
    let b = l.actor.flat_grad(&loss_c.backward()?)?;
    let before = (
        loss_r.to_scalar::<f32>()? as f64,
        loss_c.to_scalar::<f32>()? as f64,
    );
    let damping = l.base.cfg.onpolicy.cg_damping;
    let actor = &l.actor;
    let step = cpo_step(&g, &b, c, &cfg, |v| actor.fvp(&d.obs, v, damping))?;
    let search = line_search(
        &step.direction,
        step.case,
        c,
        before.0,
        before.1,
        &cfg,
        |s| {
            let trial: Vec<f64> = theta_old.iter().zip(s).map(|(t, x)| t + x).collect();
            actor.set_flat_params(&trial)?;
            let (r, c) = losses(l, d)?;
            let kl = kl_mean_all(&d.old, &actor.dist(&d.obs)?)?;
            Ok((
                r.to_scalar::<f32>()? as f64,
                c.to_scalar::<f32>()? as f64,
                kl.to_scalar::<f32>()? as f64,
            ))
        },
    )?;
    let new: Vec<f64> = theta_old
        .iter()
        .zip(&search.step)
        .map(|(t, x)| t + x)
        .collect();
    l.actor.set_flat_params(&new)?;
    l.cpo_nu = step.nu_star;
    Ok(losses(l, d)?.0.to_scalar::<f32>()?)
}

/// CPO's epoch: the actor's step, then the critics' passes.
pub(crate) fn update(l: &mut OnPolicyLearner, d: &EpochData) -> Result<EpochStats> {
    let actor_loss = actor_step(l, d)?;
    let (iters, size) = (
        l.base.cfg.onpolicy.update_iters,
        l.base.cfg.onpolicy.batch_size,
    );
    let mut stats = EpochStats {
        actor_loss,
        ..Default::default()
    };
    for _ in 0..iters {
        for idx in l.minibatches(d.n, size)? {
            (stats.reward_loss, stats.cost_losses) = l.critic_step(d, &idx)?;
        }
    }
    Ok(stats)
}
