//! Evaluation rounds: `eval_episodes` deterministic episodes side by side on their own
//! environment instances, and the wait for a finished run's learner before the final round.

use std::time::Duration;

use tokio::sync::watch;
use tonic::Status;
use uspc_core::config::Config;
use uspc_core::env::make;

use super::stream::{Columns, EnvSlot, Sender};
use super::{Client, WorkerError, WorkerOptions, WorkerReport};
use crate::proto;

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
pub(super) async fn evaluate(
    opts: &WorkerOptions,
    client: &mut Client,
    sender: &mut Sender,
    run: &proto::Run,
    cfg: &Config,
    episode_counter: &mut u64,
    report: &mut WorkerReport,
) -> Result<(), Status> {
    let n = cfg.train.eval_episodes.max(1) as usize;
    let mut slots = Vec::with_capacity(n);
    for i in 0..n {
        let seed = opts.seed ^ 0xE7A1 ^ (*episode_counter << 8) ^ i as u64;
        let mut env = make(&opts.env, seed).map_err(|e| Status::internal(e.to_string()))?;
        let obs = env.reset();
        *episode_counter += 1;
        slots.push(Some(EnvSlot {
            env,
            obs,
            episode: *episode_counter,
        }));
    }
    let mut cols = Columns::new(&run.name, &opts.worker_id);
    while slots.iter().any(Option::is_some) {
        let live: Vec<usize> = (0..n).filter(|&i| slots[i].is_some()).collect();
        let obs: Vec<f32> = live
            .iter()
            .filter_map(|&i| slots[i].as_ref())
            .flat_map(|s| s.obs.iter().copied())
            .collect();
        let acts = client
            .act(proto::ActRequest {
                run: run.name.clone(),
                obs,
                explore: false,
            })
            .await?
            .into_inner()
            .actions;
        let ad = run.env.as_ref().map_or(0, |e| e.act_low.len());
        check_actions(&acts, live.len() * ad).map_err(|e| Status::internal(e.to_string()))?;
        for (k, &i) in live.iter().enumerate() {
            let Some(slot) = slots[i].as_mut() else {
                continue;
            };
            let a = &acts[k * ad..(k + 1) * ad];
            let step = slot
                .env
                .step(a)
                .map_err(|e| Status::internal(e.to_string()))?;
            cols.push(slot.episode, &slot.obs, a, &step, true);
            if step.terminated || step.truncated {
                slots[i] = None;
                report.eval_episodes += 1;
            } else {
                slot.obs = step.obs;
            }
        }
        sender.send(cols.take()).await?;
    }
    Ok(())
}
