//! The transition stream of a worker: batches built column by column, sent on one
//! bidirectional `StreamTransitions` call, each send waiting for its ack (so the server's
//! back-pressure paces the environments); numbered per worker id, and the unacknowledged
//! batch resent after a reconnect (exactly once: the server skips a `seq` it has applied).

use std::sync::{Arc, Mutex};

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};
use uspc_core::env::Env;

use super::replay::ReplayQueue;
use super::Client;
use uspc_server::proto;

/// The batch numbering of one worker id, and the batch sent but not yet acknowledged, kept
/// across reconnections: a batch whose ack was lost is sent again, with its `seq`, and the
/// server applies it at most once. Episode replays not yet stored wait here too.
#[derive(Debug, Default)]
pub(super) struct Outbox {
    last_seq: u64,
    unacked: Option<proto::TransitionBatch>,
    /// Episode replays to upload (`replay.rs`), oldest first.
    pub(super) replays: ReplayQueue,
}

/// The outbox of a worker, shared by its successive streams.
pub(super) type SharedOutbox = Arc<Mutex<Outbox>>;

pub(super) fn relock(o: &SharedOutbox) -> std::sync::MutexGuard<'_, Outbox> {
    o.lock().unwrap_or_else(|p| p.into_inner())
}

/// A bidirectional transition stream with one ack per batch.
pub(super) struct Sender {
    tx: mpsc::Sender<proto::TransitionBatch>,
    acks: Streaming<proto::TransitionAck>,
    outbox: SharedOutbox,
}

impl Sender {
    /// Opens a stream and first resends the batch the last one left unacknowledged; the
    /// training steps that resend delivered, if any.
    pub(super) async fn open(
        client: &mut Client,
        outbox: &SharedOutbox,
    ) -> Result<(Self, u64), Status> {
        let (tx, rx) = mpsc::channel(2);
        let acks = client
            .stream_transitions(ReceiverStream::new(rx))
            .await?
            .into_inner();
        let mut s = Self {
            tx,
            acks,
            outbox: outbox.clone(),
        };
        let pending = relock(outbox).unacked.clone();
        let Some(batch) = pending else {
            return Ok((s, 0));
        };
        let steps = batch.eval.iter().filter(|e| !**e).count() as u64
            + if batch.eval.is_empty() {
                batch.episode_id.len() as u64
            } else {
                0
            };
        s.deliver(batch).await?;
        Ok((s, steps))
    }

    /// Numbers `batch` and sends it; returns its ack.
    pub(super) async fn send(
        &mut self,
        mut batch: proto::TransitionBatch,
    ) -> Result<proto::TransitionAck, Status> {
        {
            let mut o = relock(&self.outbox);
            o.last_seq += 1;
            batch.seq = o.last_seq;
            o.unacked = Some(batch.clone());
        }
        let ack = self.deliver(batch).await?;
        if ack.duplicate {
            // A batch sent for the first time cannot have been applied: another worker (or
            // an earlier life of this one) used the same id.
            return Err(Status::already_exists(
                "the server had applied this batch number from this worker id already: \
                 worker ids must not be reused (pick a fresh --worker-id)",
            ));
        }
        Ok(ack)
    }

    async fn deliver(
        &mut self,
        batch: proto::TransitionBatch,
    ) -> Result<proto::TransitionAck, Status> {
        let seq = batch.seq;
        if self.tx.send(batch).await.is_err() {
            // The call ended: its status says why.
            return Err(match self.acks.message().await {
                Err(s) => s,
                Ok(_) => Status::unavailable("transition stream closed"),
            });
        }
        match self.acks.message().await? {
            Some(ack) => {
                let mut o = relock(&self.outbox);
                if o.unacked.as_ref().is_some_and(|b| b.seq == seq) {
                    o.unacked = None;
                }
                Ok(ack)
            }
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
