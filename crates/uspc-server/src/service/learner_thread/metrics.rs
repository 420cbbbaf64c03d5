//! The learner's metrics: losses, multipliers, rates and the surrogate's spread on a fresh
//! minibatch, written to the store about once a second with the run's counters.

use std::time::Instant;

use uspc_core::replay::{Batch, ReplayDims};
use uspc_core::{HeadStats, UpdateStats};

use super::{Clock, LearnerThread};
use crate::service::error::ServiceResult;

impl LearnerThread {
    pub(super) fn write_metrics(
        &mut self,
        clock: &mut Clock,
        stats: Option<&UpdateStats>,
    ) -> ServiceResult<()> {
        let elapsed = clock.metrics_at.elapsed().as_secs_f64().max(1e-9);
        let (steps, replay, stale) = {
            let d = self.run.lock_ingest();
            (d.env_steps, d.buffer.len(), d.epoch.map(|e| e.stale))
        };
        let updates = self.total_updates();
        let sps = (steps - clock.metrics_steps.min(steps)) as f64 / elapsed;
        let ups = (updates - clock.metrics_updates.min(updates)) as f64 / elapsed;
        clock.metrics_at = Instant::now();
        clock.metrics_steps = steps;
        clock.metrics_updates = updates;
        let last = stats.cloned().or_else(|| self.run.live().last.clone());
        let lag = {
            let mut live = self.run.live();
            live.env_steps_per_sec = sps;
            live.updates_per_sec = ups;
            live.lag = std::mem::take(&mut live.lag_window);
            live.lag
        };
        let mut values = serde_json::json!({
            "lambdas": self.agent.lambdas(),
            "replay_size": replay,
            "env_steps_per_sec": sps,
            "updates_per_sec": ups,
        });
        if let Some(s) = &last {
            add_update_stats(&mut values, s);
        }
        if let Some(stale) = stale {
            values["stale_transitions"] = stale.into();
        }
        if let Some(mean) = lag.mean() {
            values["policy_lag_mean"] = mean.into();
            values["policy_lag_max"] = lag.max.into();
        }
        if let Some((ucb, std)) = self.batch_ucb_std() {
            values["mean_ucb"] = ucb.into();
            values["mean_std"] = std.into();
        }
        let store = &self.store;
        self.rt.block_on(async {
            store
                .record_metrics(self.run.id, updates, steps, &values)
                .await?;
            store.update_counters(self.run.id, steps, updates).await
        })?;
        self.run
            .updates_recorded
            .fetch_max(updates, std::sync::atomic::Ordering::AcqRel);
        Ok(())
    }

    /// Mean UCB and ensemble std per constraint on a fresh minibatch (the buffer's actions).
    fn batch_ucb_std(&mut self) -> Option<(Vec<f32>, Vec<f32>)> {
        let spec = self.agent.spec().clone();
        let dims = ReplayDims {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim(),
            num_costs: spec.num_costs,
        };
        let mut b = Batch::new(&dims, 256);
        {
            let mut d = self.run.lock_ingest();
            if d.buffer.is_empty() {
                return None;
            }
            d.buffer.sample_into(&mut b).ok()?;
        }
        let snap = self.run.snapshot.load();
        let scores = snap.score(&b.obs, &b.act, 1).ok()?;
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        Some((
            scores.iter().map(|s| mean(&s.ucb)).collect(),
            scores.iter().map(|s| mean(&s.std)).collect(),
        ))
    }
}

/// The losses and SSN figures of the latest update, added to a metrics row's `values`.
fn add_update_stats(values: &mut serde_json::Value, s: &UpdateStats) {
    values["reward_loss"] = s.reward_loss.into();
    values["actor_loss"] = s.actor_loss.map(f64::from).into();
    // One list entry per constraint head, in head order.
    let per_head = |f: fn(&HeadStats) -> f32| -> serde_json::Value {
        s.heads.iter().map(f).collect::<Vec<_>>().into()
    };
    values["cost_loss"] = per_head(|h| h.critic_loss);
    values["ssn_loss"] = per_head(|h| h.ssn_loss);
    values["mean_s"] = per_head(|h| h.mean_s);
    // USPC heads only: how much of Algorithm 1's anchor work S_target let through.
    let shares: Vec<f64> = s
        .heads
        .iter()
        .filter_map(|h| h.targets.as_ref().map(|t| t.safe_share()))
        .collect();
    if !shares.is_empty() {
        values["safe_anchor_share"] = shares.into();
        // And how much of it was corner twins, computed once.
        let twins: Vec<f64> = (s.heads.iter())
            .filter_map(|h| h.targets.as_ref().map(|t| t.duplicate_share()))
            .collect();
        values["duplicate_anchor_share"] = twins.into();
    }
}
