//! An on-policy run's loop turn: once its epoch is complete, one update on it, the new
//! version recorded in the store, then published with the epoch emptied under the ingest lock
//! (so every batch is judged against the version it could have been acted by); otherwise the
//! end of the run at its budget, or a wait for data. While the update runs the epoch stays
//! complete, so the run's streams are held and its exploring `Act` calls wait.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use uspc_core::Rollout;

use super::{Clock, Flow, LearnerThread};
use crate::service::error::ServiceResult;

impl LearnerThread {
    /// One turn of the on-policy loop (see the module docs).
    pub(super) fn epoch_turn(&mut self, clock: &mut Clock) -> ServiceResult<Flow> {
        let (rollout, costs, env_steps) = {
            let mut d = self.run.lock_ingest();
            let costs = std::mem::take(&mut d.pending_costs);
            let rollout = match d.epoch_full() {
                true => Some(Rollout::from_replay(&d.buffer)?),
                false => None,
            };
            (rollout, costs, d.env_steps)
        };
        for c in &costs {
            self.agent.record_episode_costs(c)?;
        }
        let Some(rollout) = rollout else {
            return self.finish_or_wait(clock, env_steps);
        };
        let stats = self.agent.update_epoch(&rollout)?;
        self.publish_version(clock, env_steps)?;
        self.periodic(clock, Some(stats))?;
        Ok(Flow::Continue)
    }

    /// Records the learner's new version, then publishes it and opens its epoch.
    fn publish_version(&mut self, clock: &mut Clock, env_steps: u64) -> ServiceResult<()> {
        let version = self.total_updates();
        // Recorded before any worker can see it: a restart never reuses a version.
        let store = &self.store;
        self.rt
            .block_on(store.update_counters(self.run.id, env_steps, version))?;
        self.run
            .updates_recorded
            .fetch_max(version, Ordering::AcqRel);
        self.run.updates.store(version, Ordering::Release);
        let mut snap = self.agent.inference_snapshot()?;
        snap.version = version;
        {
            let mut d = self.run.lock_ingest();
            d.buffer.clear();
            if let Some(e) = d.epoch.as_mut() {
                e.version = version;
            }
            self.run.snapshot.store(Arc::new(snap));
        }
        clock.published_at = Instant::now();
        clock.unpublished = false;
        self.run.wake_all();
        Ok(())
    }
}
