//! Transition ingest: one `StreamTransitions` call's loop ([`serve_stream`]), which paces the
//! worker by the rate limiter and acks each batch only after its finished episodes are in
//! SQLite; [`validate`] checks a batch and [`apply`] stores it, all or nothing.

mod apply;
mod validate;

#[cfg(test)]
mod tests;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tonic::{Status, Streaming};

pub use self::apply::{apply, apply_to, Applied};
pub use self::validate::{validate, MAX_BATCH_TRANSITIONS, MAX_WORKER_CHARS};
use super::error::{ServiceError, ServiceResult};
use super::registry::Registry;
use super::run::LiveRun;
use crate::proto;
use uspc_store::RunStatus;

/// Maps tonic's "message too large" decode error to the status gRPC specifies for it.
pub fn decode_status(s: Status) -> Status {
    if s.code() == tonic::Code::OutOfRange && s.message().contains("message length too large") {
        Status::resource_exhausted(s.message().to_string())
    } else {
        s
    }
}

fn shutting_down() -> ServiceError {
    ServiceError::Unavailable("server is shutting down".into())
}

/// Waits until the rate limiter admits more transitions for `run` (or its status changes).
async fn wait_for_room(run: &LiveRun, shutdown: &mut watch::Receiver<bool>) -> ServiceResult<()> {
    if *shutdown.borrow() {
        return Err(shutting_down());
    }
    tokio::select! {
        _ = run.wait_while(|r| r.status() == RunStatus::Running && !r.insert_allowed()) => Ok(()),
        // The only change is to true; a dropped sender also means the server is going.
        _ = shutdown.changed() => Err(shutting_down()),
    }
}

/// The run a batch is for: the stream's run once bound (a stream carries one run).
async fn run_for(
    reg: &Registry,
    bound: &Option<Arc<LiveRun>>,
    batch: &proto::TransitionBatch,
) -> ServiceResult<Arc<LiveRun>> {
    match bound {
        Some(r) if r.plan.name == batch.run => Ok(r.clone()),
        Some(r) => Err(ServiceError::InvalidArgument(format!(
            "this stream carries run {:?}; batch names {:?}",
            r.plan.name, batch.run
        ))),
        None => Ok(reg.require_loaded(&batch.run).await?.shared.clone()),
    }
}

/// Refuses training transitions for a run that is not running or has its steps. Evaluation
/// episodes are only accounted, never learned from, so a paused or finished run still takes
/// them (the final policy's evaluation round).
fn check_accepts(run: &LiveRun, batch: &proto::TransitionBatch) -> ServiceResult<()> {
    let trains = batch.eval.is_empty() || batch.eval.iter().any(|e| !e);
    if !trains {
        return Ok(());
    }
    let s = run.status();
    if s != RunStatus::Running {
        return Err(ServiceError::FailedPrecondition(format!(
            "run {:?} is {} and takes no training transitions",
            run.plan.name,
            s.as_str()
        )));
    }
    if run.budget_reached(run.lock_ingest().env_steps) {
        return Err(ServiceError::FailedPrecondition(format!(
            "run {:?} has collected its {} steps",
            run.plan.name, run.plan.config.train.steps
        )));
    }
    Ok(())
}

/// Applies one batch, waits for its log record to reach the disk (with `--durability ack`)
/// and records its finished episodes with the step counter; the ack to send.
pub(crate) async fn ingest_batch(
    reg: &Registry,
    run: &Arc<LiveRun>,
    batch: proto::TransitionBatch,
) -> ServiceResult<proto::TransitionAck> {
    check_not_failed(run)?;
    if is_resend(run, &batch) {
        return resend_ack(run, batch).await;
    }
    check_accepts(run, &batch)?;
    let trains = batch.eval.is_empty() || batch.eval.iter().any(|e| !e);
    let version = batch.model_version.filter(|_| trains);
    let seq = batch.seq;
    let r = run.clone();
    let started = Instant::now();
    let applied = tokio::task::spawn_blocking(move || apply(&r, &batch))
        .await
        .map_err(|e| ServiceError::internal("ingest", e))?;
    let applied = match applied {
        Ok(a) => a,
        Err(e) => return Err(record_failure(reg, run, e).await),
    };
    let applied_in = started.elapsed();
    if let (Some(v), false) = (version, applied.duplicate) {
        let lag = run.updates.load(Ordering::Acquire).saturating_sub(v);
        run.live().lag_window.record(lag);
    }
    // The log flush and the episodes' SQLite commit are independent: both must finish
    // before the ack, neither needs the other (a crash between them leaves the batch
    // unacknowledged, and its resend is applied or skipped by seq, its episodes by key).
    let ((synced, flushed_in), (stored, stored_in)) = tokio::join!(
        timed(started, flush(run, applied.lsn)),
        timed(started, record(reg, run, &applied))
    );
    if started.elapsed() >= SLOW_ACK {
        // Where a slow ack's time went (each stage's end, from the batch's start).
        tracing::debug!(
            run = run.id,
            seq,
            rows = applied.accepted,
            ?applied_in,
            ?flushed_in,
            ?stored_in,
            "slow ack"
        );
    }
    // Applied and logged, so a resend would be acked as a duplicate: episodes the store did
    // not take are kept for the next checkpoint to record.
    run.lock_ingest()
        .end_recording(applied.ticket, stored.is_ok());
    if let Err(e) = synced {
        return Err(record_failure(reg, run, e).await);
    }
    stored?;
    Ok(proto::TransitionAck {
        accepted: applied.accepted,
        episodes_finished: applied.finished.len() as u64,
        env_steps: applied.env_steps,
        updates: run.updates_recorded.load(Ordering::Acquire),
        done: run.budget_reached(applied.env_steps),
        duplicate: applied.duplicate,
        seq,
    })
}

/// Refuses every batch, resends included, once the run has failed: its log may lack what its
/// state holds, so nothing may be acknowledged as on disk.
fn check_not_failed(run: &LiveRun) -> ServiceResult<()> {
    if run.status() != RunStatus::Failed {
        return Ok(());
    }
    let why = run.error().unwrap_or_else(|| "see the server's log".into());
    Err(ServiceError::FailedPrecondition(format!(
        "run {:?} has failed and takes no batches: {why}",
        run.plan.name
    )))
}

/// After an ingest error: a log that failed fails the run, in memory and in the store, so no
/// later ack and no restart treats what the log lacks as kept. Returns `e` for the caller.
async fn record_failure(reg: &Registry, run: &LiveRun, e: ServiceError) -> ServiceError {
    let Err(log) = run.wal.healthy() else {
        return e;
    };
    if run.status() != RunStatus::Failed {
        run.set_status(RunStatus::Failed, Some(log.to_string()));
    }
    tracing::error!(run = %run.plan.name, error = %log, "transition log failed; the run stops");
    if let Err(err) = reg.store().set_failed(run.id, &log.to_string()).await {
        tracing::error!(run = %run.plan.name, error = %err, "recording the failure");
    }
    e
}

/// An ack slower than this is logged (at debug) with the time of each stage.
const SLOW_ACK: Duration = Duration::from_millis(8);

/// `f`'s output and when it came, measured from `since`.
async fn timed<T>(since: Instant, f: impl std::future::Future<Output = T>) -> (T, Duration) {
    let out = f.await;
    (out, since.elapsed())
}

/// Waits until the log holds `lsn` on disk (nothing to wait for without a record).
async fn flush(run: &Arc<LiveRun>, lsn: Option<u64>) -> ServiceResult<()> {
    let Some(lsn) = lsn else {
        return Ok(());
    };
    let r = run.clone();
    tokio::task::spawn_blocking(move || r.wal.sync_through(lsn))
        .await
        .map_err(|e| ServiceError::internal("ingest", e))??;
    Ok(())
}

/// Records a batch's finished episodes with the step counter they were counted at.
async fn record(
    reg: &Registry,
    run: &LiveRun,
    applied: &Applied,
) -> Result<u64, uspc_store::StoreError> {
    if applied.finished.is_empty() {
        return Ok(0);
    }
    reg.store()
        .record_episodes_at(run.id, &applied.finished, applied.env_steps)
        .await
}

/// Whether this worker's `seq` was applied already (a resend after a reconnect).
fn is_resend(run: &LiveRun, b: &proto::TransitionBatch) -> bool {
    if b.seq == 0 {
        return false; // refused by validation
    }
    run.lock_ingest().applied_already(&b.worker_id, b.seq)
}

/// Acknowledges a (valid) resend without applying it, once everything logged so far is on
/// disk (the original may still be on its way there, on the stream the worker lost).
async fn resend_ack(
    run: &Arc<LiveRun>,
    batch: proto::TransitionBatch,
) -> ServiceResult<proto::TransitionAck> {
    let (r, seq) = (run.clone(), batch.seq);
    tokio::task::spawn_blocking(move || {
        validate(&batch, &r.plan.spec)?;
        if r.durable_acks {
            // A failed log acknowledges nothing, not even what it had synced.
            r.wal.healthy()?;
            r.wal.sync_through(r.wal.next_lsn().saturating_sub(1))?;
        }
        Ok::<_, ServiceError>(())
    })
    .await
    .map_err(|e| ServiceError::internal("ingest", e))??;
    let env_steps = run.lock_ingest().env_steps;
    Ok(proto::TransitionAck {
        env_steps,
        updates: run.updates_recorded.load(Ordering::Acquire),
        done: run.budget_reached(env_steps),
        duplicate: true,
        seq,
        ..Default::default()
    })
}

/// Serves one `StreamTransitions` call until the client ends it, an error ends it (sent to
/// the client as the call's status) or the server shuts down.
pub async fn serve_stream(
    reg: Arc<Registry>,
    mut inbound: Streaming<proto::TransitionBatch>,
    tx: mpsc::Sender<Result<proto::TransitionAck, Status>>,
) {
    if let Err(e) = ingest_loop(&reg, &mut inbound, &tx).await {
        let _ = tx.send(Err(e.into())).await;
    }
}

async fn ingest_loop(
    reg: &Registry,
    inbound: &mut Streaming<proto::TransitionBatch>,
    tx: &mpsc::Sender<Result<proto::TransitionAck, Status>>,
) -> ServiceResult<()> {
    let mut shutdown = reg.shutdown_signal();
    let mut bound: Option<Arc<LiveRun>> = None;
    loop {
        if let Some(run) = &bound {
            wait_for_room(run, &mut shutdown).await?;
        }
        let msg = tokio::select! {
            m = inbound.message() => m.map_err(|s| ServiceError::Wire(decode_status(s)))?,
            _ = shutdown.changed() => return Err(shutting_down()),
        };
        let Some(batch) = msg else {
            return Ok(());
        };
        let run = run_for(reg, &bound, &batch).await?;
        let ack = ingest_batch(reg, &run, batch).await?;
        if tx.send(Ok(ack)).await.is_err() {
            return Ok(());
        }
        bound = Some(run);
    }
}
