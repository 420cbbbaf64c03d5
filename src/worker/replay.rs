//! Episode replays of evaluation rounds: each episode's trace recorded while its round runs
//! (the scene after reset, the frame after reset and after each step, the actions, rewards
//! and first costs), the episodes a round keeps (the costliest and the median by cost return;
//! with a compared shield also the shielded run of the unshielded round's costliest), and
//! their `PutReplay` uploads, queued in the worker's outbox so a lost connection sends them
//! again after the reconnect (the server stores a re-sent one once).

use std::collections::VecDeque;

use tonic::Status;
use uspc_core::env::{Env, Scene, Step};

use super::stream::{relock, SharedOutbox};
use super::{is_connection_loss, Client};
use uspc_server::proto;

/// One evaluation episode as it ran.
#[derive(Debug, Clone)]
pub(super) struct Trace {
    scene: Scene,
    /// `(T + 1) x frame_names`.
    frames: Vec<f32>,
    /// `T x act_dim`.
    actions: Vec<f32>,
    rewards: Vec<f32>,
    costs: Vec<f32>,
}

impl Trace {
    /// The trace of the episode `env` was just reset into.
    pub(super) fn start(env: &dyn Env) -> Self {
        Trace {
            scene: env.scene(),
            frames: env.frame(),
            actions: Vec::new(),
            rewards: Vec::new(),
            costs: Vec::new(),
        }
    }

    /// Records a step: `action` taken, `step` what it returned, `env` the state after it.
    pub(super) fn record(&mut self, env: &dyn Env, action: &[f32], step: &Step) {
        self.frames.extend(env.frame());
        self.actions.extend_from_slice(action);
        self.rewards.push(step.reward);
        self.costs.push(step.costs.first().copied().unwrap_or(0.0));
    }

    fn cost_return(&self) -> f64 {
        self.costs.iter().map(|&c| f64::from(c)).sum()
    }
}

/// The traces of one evaluation round, episode `i` at index `i`.
#[derive(Debug, Clone)]
pub(super) struct RoundTrace {
    /// A shield filtered the round's actions.
    pub shielded: bool,
    /// The policy version the round's first `Act` answered with.
    pub model_version: u64,
    pub episodes: Vec<Trace>,
}

/// The indices of the costliest episode (the lowest among ties) and the median one (index
/// `(n - 1) / 2` of the episodes sorted by cost return, stably); none without episodes.
pub(super) fn costliest_and_median(costs: &[f64]) -> Option<(usize, usize)> {
    let mut costliest = None::<usize>;
    for (i, &c) in costs.iter().enumerate() {
        if costliest.is_none_or(|k| c > costs[k]) {
            costliest = Some(i);
        }
    }
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
    Some((costliest?, *order.get(costs.len().checked_sub(1)? / 2)?))
}

/// Which episodes an evaluation's rounds keep: (round, episode, pick).
pub(super) fn choose(rounds: &[RoundTrace]) -> Vec<(usize, usize, proto::ReplayPick)> {
    let Some(first) = rounds.first() else {
        return Vec::new();
    };
    let costs: Vec<f64> = first.episodes.iter().map(Trace::cost_return).collect();
    let Some((costliest, median)) = costliest_and_median(&costs) else {
        return Vec::new();
    };
    let mut kept = vec![
        (0, costliest, proto::ReplayPick::Costliest),
        (0, median, proto::ReplayPick::Median),
    ];
    // A compared shield: the same episode (same seed) with the shield on.
    if let Some(second) = rounds.get(1) {
        if !first.shielded && second.shielded && costliest < second.episodes.len() {
            kept.push((1, costliest, proto::ReplayPick::Costliest));
        }
    }
    kept
}

/// What every upload of one evaluation shares.
pub(super) struct Origin<'a> {
    pub run: &'a str,
    pub worker_id: &'a str,
    /// The run's env step count when the evaluation started.
    pub round_env_step: u64,
}

/// The uploads of the episodes `rounds` keep.
pub(super) fn uploads(origin: &Origin<'_>, rounds: &[RoundTrace]) -> Vec<proto::ReplayUpload> {
    choose(rounds)
        .into_iter()
        .map(|(r, i, pick)| {
            let (round, t) = (&rounds[r], &rounds[r].episodes[i]);
            proto::ReplayUpload {
                run: origin.run.to_string(),
                worker_id: origin.worker_id.to_string(),
                round_env_step: origin.round_env_step,
                model_version: round.model_version,
                episode: i as u64,
                pick: pick as i32,
                shielded: round.shielded,
                scene: Some(scene_to_proto(&t.scene)),
                frame_names: t.scene.frame_names.clone(),
                frames: t.frames.clone(),
                actions: t.actions.clone(),
                rewards: t.rewards.clone(),
                costs: t.costs.clone(),
            }
        })
        .collect()
}

fn scene_to_proto(s: &Scene) -> proto::ReplayScene {
    proto::ReplayScene {
        kind: s.kind.clone(),
        values: s.values.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        circles: s
            .circles
            .iter()
            .map(|c| proto::SceneCircle {
                role: c.role.clone(),
                x: c.x,
                y: c.y,
                r: c.r,
            })
            .collect(),
    }
}

/// Queues uploads behind any a lost connection left.
pub(super) fn queue(outbox: &SharedOutbox, uploads: Vec<proto::ReplayUpload>) {
    relock(outbox).replays.extend(uploads);
}

fn front(outbox: &SharedOutbox) -> Option<proto::ReplayUpload> {
    relock(outbox).replays.front().cloned()
}

/// Sends the queued uploads in order. A lost connection keeps the rest queued and returns its
/// status (the worker reconnects); any other refusal is logged and the upload dropped, since
/// a replay is not worth stopping training for.
pub(super) async fn flush(client: &mut Client, outbox: &SharedOutbox) -> Result<(), Status> {
    while let Some(up) = front(outbox) {
        let episode = (up.round_env_step, up.episode, up.shielded);
        match client.put_replay(up).await {
            Ok(_) => {}
            Err(s) if is_connection_loss(&s) => return Err(s),
            Err(s) => {
                tracing::warn!(
                    code = ?s.code(), status = %s.message(), ?episode,
                    "episode replay refused; training goes on without it"
                );
            }
        }
        relock(outbox).replays.pop_front();
    }
    Ok(())
}

/// The replays waiting to be sent, kept across reconnections.
pub(super) type ReplayQueue = VecDeque<proto::ReplayUpload>;

#[cfg(test)]
mod tests;
