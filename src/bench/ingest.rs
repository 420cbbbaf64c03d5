//! `StreamTransitions` measured: throughput with batches in flight, and the latency of one
//! batch's ack (with `--durability ack` that includes its transition log flush).

use std::time::Instant;

use tokio_stream::wrappers::ReceiverStream;

use super::{latency, pseudo, BenchError, BenchSettings, Latency};
use crate::proto;
use crate::worker::Client;

/// Batch `b` of `n` transitions from `worker`, in episodes of 1000 steps.
fn make(s: &BenchSettings, worker: &str, n: usize, b: usize) -> proto::TransitionBatch {
    let first = b * n;
    proto::TransitionBatch {
        run: "bench".into(),
        worker_id: worker.into(),
        episode_id: (first..first + n).map(|i| (i / 1000) as u64).collect(),
        obs: (0..n * s.obs_dim).map(|i| pseudo(i + b)).collect(),
        action: (0..n * s.act_dim).map(|i| pseudo(i + 3 * b)).collect(),
        reward: (0..n).map(|i| pseudo(i + 5 * b)).collect(),
        costs: (0..n).map(|i| (i % 7 == 0) as u8 as f32).collect(),
        next_obs: (0..n * s.obs_dim).map(|i| pseudo(i + b + 1)).collect(),
        terminated: vec![false; n],
        truncated: (first..first + n).map(|i| i % 1000 == 999).collect(),
        eval: Vec::new(),
        model_version: None,
        seq: b as u64 + 1,
        ..Default::default()
    }
}

/// Streams `ingest_total` transitions in batches of `ingest_batch`, 8 batches in flight.
pub(super) async fn throughput(c: &mut Client, s: &BenchSettings) -> Result<f64, BenchError> {
    let n = s.ingest_batch;
    let batches = s.ingest_total.div_ceil(n);
    // Batches are built before the clock starts: the client's own work is not the server's.
    let prepared: Vec<_> = (0..batches).map(|b| make(s, "bench", n, b)).collect();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let started = Instant::now();
    let mut acks = c
        .stream_transitions(ReceiverStream::new(rx))
        .await?
        .into_inner();
    let feeder = tokio::spawn(async move {
        for b in prepared {
            if tx.send(b).await.is_err() {
                break;
            }
        }
    });
    let mut accepted = 0u64;
    while let Some(a) = acks.message().await? {
        accepted += a.accepted;
        if accepted as usize >= batches * n {
            break;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    feeder.abort();
    Ok(accepted as f64 / secs)
}

/// Sends 1000-transition batches one at a time for `seconds`, timing each ack.
pub(super) async fn ack_latency(c: &mut Client, s: &BenchSettings) -> Result<Latency, BenchError> {
    const ROWS: usize = 1000;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut acks = c
        .stream_transitions(ReceiverStream::new(rx))
        .await?
        .into_inner();
    let prepared: Vec<_> = (0..64).map(|b| make(s, "bench-ack", ROWS, b)).collect();
    let (start, mut us) = (Instant::now(), Vec::new());
    let mut b = 0;
    while start.elapsed().as_secs_f64() < s.seconds || us.len() < 10 {
        let mut batch = prepared[b % prepared.len()].clone();
        batch.seq = b as u64 + 1;
        let t = Instant::now();
        if tx.send(batch).await.is_err() {
            break;
        }
        match acks.message().await? {
            Some(_) => us.push(t.elapsed().as_secs_f64() * 1e6),
            None => break,
        }
        b += 1;
    }
    Ok(latency(us))
}
