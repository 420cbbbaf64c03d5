//! Evaluation rounds: `eval_episodes` deterministic episodes side by side on their own
//! environment instances, each traced for its episode replay (`replay.rs`), and the wait for
//! a finished run's learner before the final round.

use std::time::Duration;

use tokio::sync::watch;
use tonic::Status;
use uspc_core::config::Config;
use uspc_core::env::make;

use super::replay::{RoundTrace, Trace};
use super::shield::maybe_filter;
use super::stream::{Columns, EnvSlot, Sender};
use super::{Client, WorkerError, WorkerOptions, WorkerReport};
use uspc_server::proto;

/// A server that answers `Act` with the wrong number of actions is refused, not trusted to
/// index by.
pub(super) fn check_actions(acts: &[f32], want: usize) -> Result<(), WorkerError> {
    if acts.len() == want {
        Ok(())
    } else {
        Err(WorkerError::Rpc(Status::internal(format!(
            "Act answered {} action values, expected {want}",
            acts.len()
        ))))
    }
}

/// Polls until the run is no longer running (bounded by `cancel`).
pub(super) async fn wait_until_finished(
    client: &mut Client,
    run: &str,
    cancel: &mut watch::Receiver<bool>,
) -> Result<(), Status> {
    loop {
        let r = client
            .get_run(proto::RunRef { run: run.into() })
            .await?
            .into_inner();
        if r.status != proto::RunStatus::Running as i32 || *cancel.borrow() {
            return Ok(());
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(20)) => {}
            _ = cancel.changed() => {}
        }
    }
}

/// One round of `eval_episodes` deterministic episodes, run side by side.
pub(super) struct EvalRound<'a> {
    pub opts: &'a WorkerOptions,
    pub run: &'a proto::Run,
    pub cfg: &'a Config,
    /// Actions go through the shield.
    pub shielded: bool,
    /// Environment seeds derive from this (the episode counter at the round's start), so a
    /// shielded and an unshielded round of one evaluation see the same episodes.
    pub seed_base: u64,
}

impl EvalRound<'_> {
    fn slots(&self, episode_counter: &mut u64) -> Result<Vec<Option<EnvSlot>>, Status> {
        let n = self.cfg.train.eval_episodes.max(1) as usize;
        (0..n)
            .map(|i| {
                // The seeds evaluation rounds had before shields existed, from the round's base.
                let k = self.seed_base + i as u64;
                let seed = self.opts.seed ^ 0xE7A1 ^ (k << 8) ^ i as u64;
                let mut env =
                    make(&self.opts.env, seed).map_err(|e| Status::internal(e.to_string()))?;
                let obs = env.reset();
                *episode_counter += 1;
                Ok(Some(EnvSlot {
                    env,
                    obs,
                    episode: *episode_counter,
                }))
            })
            .collect()
    }

    /// Runs the round; its episodes' traces, index by index.
    pub(super) async fn run(
        &self,
        client: &mut Client,
        sender: &mut Sender,
        episode_counter: &mut u64,
        report: &mut WorkerReport,
    ) -> Result<RoundTrace, Status> {
        let mut slots = self.slots(episode_counter)?;
        let mut trace = RoundTrace {
            shielded: self.shielded,
            model_version: 0,
            episodes: slots
                .iter()
                .flatten()
                .map(|s| Trace::start(s.env.as_ref()))
                .collect(),
        };
        let mut first_act = true;
        let run = &self.run.name;
        let ad = self.run.env.as_ref().map_or(0, |e| e.act_low.len());
        let mut cols = Columns::new(run, &self.opts.worker_id);
        while slots.iter().any(Option::is_some) {
            let live: Vec<usize> = (0..slots.len()).filter(|&i| slots[i].is_some()).collect();
            let obs: Vec<f32> = live
                .iter()
                .filter_map(|&i| slots[i].as_ref())
                .flat_map(|s| s.obs.iter().copied())
                .collect();
            let shield_obs = self.shielded.then(|| obs.clone());
            let req = proto::ActRequest {
                run: run.clone(),
                obs,
                explore: false,
            };
            let answer = client.act(req).await?.into_inner();
            if std::mem::take(&mut first_act) {
                trace.model_version = answer.model_version;
            }
            let acts = answer.actions;
            check_actions(&acts, live.len() * ad).map_err(|e| Status::internal(e.to_string()))?;
            let (acts, moves) = maybe_filter(client, run, shield_obs, acts).await?;
            for (k, &i) in live.iter().enumerate() {
                let Some(slot) = slots[i].as_mut() else {
                    continue;
                };
                let a = &acts[k * ad..(k + 1) * ad];
                let step = slot
                    .env
                    .step(a)
                    .map_err(|e| Status::internal(e.to_string()))?;
                let shield = moves.as_ref().map(|m| m[k]);
                trace.episodes[i].record(slot.env.as_ref(), a, &step);
                cols.push(slot.episode, &slot.obs, a, &step, true, shield);
                if step.terminated || step.truncated {
                    slots[i] = None;
                    report.eval_episodes += 1;
                } else {
                    slot.obs = step.obs;
                }
            }
            sender.send(cols.take()).await?;
        }
        Ok(trace)
    }
}
