//! PPO's epoch update (OmniSafe's `PolicyGradient._update` with `PPO._loss_pi`): up to
//! `update_iters` shuffled passes of minibatches; per minibatch one step of each critic and
//! one of the actor on the clipped surrogate `-min(r A, clip(r, 1 - e, 1 + e) A)` minus the
//! entropy bonus; after each pass the epoch's KL from the old policy, stopping past
//! `target_kl` when `kl_early_stop`.

use candle_core::Tensor;

use super::actor::{self, kl_per_state};
use super::learner::{EpochData, EpochStats, OnPolicyLearner};
use crate::error::Result;

/// The clipped PPO loss of minibatch rows `idx` under the current actor.
fn loss_pi(l: &OnPolicyLearner, d: &EpochData, adv: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let o = &l.base.cfg.onpolicy;
    let obs = d.obs.index_select(idx, 0)?;
    let dist = l.actor.dist(&obs)?;
    let logp = actor::log_prob(&dist, &d.act.index_select(idx, 0)?)?;
    let ratio = (logp - d.logp.index_select(idx, 0)?)?.exp()?;
    let adv = adv.index_select(idx, 0)?;
    let clipped = ratio.clamp(1.0 - o.clip, 1.0 + o.clip)?;
    let surr = (&ratio * &adv)?.minimum(&(clipped * &adv)?)?;
    let mut loss = surr.mean_all()?.neg()?;
    if o.entropy_coef != 0.0 {
        loss = (loss - (actor::entropy(&dist)? * o.entropy_coef)?)?;
    }
    Ok(loss)
}

/// The PPO family's epoch: critics and actor together, pass by pass.
pub(crate) fn update(l: &mut OnPolicyLearner, d: &EpochData) -> Result<EpochStats> {
    let adv = l.surrogate_adv(&d.adv_r, &d.adv_c)?;
    let (iters, size) = (
        l.base.cfg.onpolicy.update_iters,
        l.base.cfg.onpolicy.batch_size,
    );
    let mut stats = EpochStats::default();
    for _ in 0..iters {
        for idx in l.minibatches(d.n, size)? {
            let (r, c) = l.critic_step(d, &idx)?;
            let loss = loss_pi(l, d, &adv, &idx)?;
            let grads = loss.backward()?;
            l.actor_opt.step(&grads)?;
            (stats.reward_loss, stats.cost_losses) = (r, c);
            stats.actor_loss = loss.to_scalar::<f32>()?;
        }
        let new = l.actor.dist(&d.obs)?;
        let kl = kl_per_state(&d.old, &new)?.to_scalar::<f32>()? as f64;
        let o = &l.base.cfg.onpolicy;
        if o.kl_early_stop && kl > o.target_kl {
            break;
        }
    }
    Ok(stats)
}
