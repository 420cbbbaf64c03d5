//! The transition stream of a worker: batches built column by column, sent on one
//! bidirectional `StreamTransitions` call, each send waiting for its ack (so the server's
//! back-pressure paces the environments).

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};
use uspc_core::env::Env;

use super::Client;
use crate::proto;

/// A bidirectional transition stream with one ack per batch.
pub(super) struct Sender {
    tx: mpsc::Sender<proto::TransitionBatch>,
    acks: Streaming<proto::TransitionAck>,
}

impl Sender {
    pub(super) async fn open(client: &mut Client) -> Result<Self, Status> {
        let (tx, rx) = mpsc::channel(2);
        let acks = client
            .stream_transitions(ReceiverStream::new(rx))
            .await?
            .into_inner();
        Ok(Self { tx, acks })
    }

    pub(super) async fn send(
        &mut self,
        batch: proto::TransitionBatch,
    ) -> Result<proto::TransitionAck, Status> {
        if self.tx.send(batch).await.is_err() {
            // The call ended: its status says why.
            return Err(match self.acks.message().await {
                Err(s) => s,
                Ok(_) => Status::unavailable("transition stream closed"),
            });
        }
        match self.acks.message().await? {
            Some(ack) => Ok(ack),
            None => Err(Status::unavailable(
                "transition stream ended without an ack",
            )),
        }
    }
}

/// One environment of a pool and the episode it is in.
pub(super) struct EnvSlot {
    pub(super) env: Box<dyn Env>,
    pub(super) obs: Vec<f32>,
    pub(super) episode: u64,
}

/// Columns of a batch being built.
#[derive(Default)]
pub(super) struct Columns(proto::TransitionBatch);

impl Columns {
    pub(super) fn new(run: &str, worker: &str) -> Self {
        Columns(proto::TransitionBatch {
            run: run.to_string(),
            worker_id: worker.to_string(),
            ..Default::default()
        })
    }

    pub(super) fn push(
        &mut self,
        episode: u64,
        obs: &[f32],
        act: &[f32],
        step: &uspc_core::env::Step,
        eval: bool,
        shield: Option<(bool, f32)>,
    ) {
        self.push_shield(shield);
        let b = &mut self.0;
        b.episode_id.push(episode);
        b.obs.extend_from_slice(obs);
        b.action.extend_from_slice(act);
        b.reward.push(step.reward);
        b.costs.extend_from_slice(&step.costs);
        b.next_obs.extend_from_slice(&step.obs);
        b.terminated.push(step.terminated);
        b.truncated.push(step.truncated);
        b.eval.push(eval);
    }

    /// The shield columns stay empty until a shielded row arrives, then cover every row.
    fn push_shield(&mut self, shield: Option<(bool, f32)>) {
        let (n, b) = (self.0.episode_id.len(), &mut self.0);
        if shield.is_none() && b.shielded.is_empty() {
            return;
        }
        if b.shielded.is_empty() {
            b.shielded.resize(n, false);
            b.shield_modified.resize(n, false);
            b.shield_distance.resize(n, 0.0);
        }
        let (modified, distance) = shield.unwrap_or((false, 0.0));
        b.shielded.push(shield.is_some());
        b.shield_modified.push(modified);
        b.shield_distance.push(distance);
    }

    /// Records that `version` chose actions of this batch; the batch carries the oldest.
    pub(super) fn note_version(&mut self, version: u64) {
        let v = &mut self.0.model_version;
        *v = Some(v.map_or(version, |old| old.min(version)));
    }

    pub(super) fn len(&self) -> usize {
        self.0.episode_id.len()
    }

    pub(super) fn take(&mut self) -> proto::TransitionBatch {
        let run = self.0.run.clone();
        let worker = self.0.worker_id.clone();
        std::mem::replace(&mut self.0, Columns::new(&run, &worker).0)
    }
}
