//! `StreamTransitions` measured: throughput with batches in flight, and the latency of one
//! batch's ack (with `--durability ack` that includes its transition log flush).

use std::time::Instant;

use tokio_stream::wrappers::ReceiverStream;

use serde::Serialize;

use super::{bench_config, bench_env, create_uspc_run, latency, pseudo};
use super::{BenchError, BenchSettings, Latency};
use crate::worker::{self, Client};
use uspc_server::proto;

/// `uspc bench --ingest-server URL`: ingest alone, against a server in another process (as
/// workers are), on a fresh run of its own.
#[derive(Debug, Clone, Serialize)]
pub struct RemoteIngest {
    /// The server measured.
    pub server: String,
    /// The run created for it.
    pub run: String,
    /// Transitions ingested per second, 8 batches in flight.
    pub transitions_per_sec: f64,
    /// Ack latency of 1000-transition batches sent one at a time.
    pub ack_1k: Latency,
}

/// Measures ingest on the server at `url` on a run named `bench-ingest-PID-RANDOM`, stopped
/// afterwards so it holds no learner (its record and transitions stay, as any run's do).
pub async fn remote(url: &str, s: &BenchSettings) -> Result<RemoteIngest, BenchError> {
    let mut c = worker::connect(url, None).await?;
    let run = worker::fresh_worker_id("bench-ingest");
    let env = bench_env("bench", s.obs_dim, s.act_dim, 1000);
    create_uspc_run(&mut c, run.clone(), env, bench_config(s)).await?;
    let measured = measure(&mut c, s, &run).await;
    c.stop_run(proto::RunRef { run: run.clone() }).await?;
    let (transitions_per_sec, ack_1k) = measured?;
    Ok(RemoteIngest {
        server: url.to_string(),
        run,
        transitions_per_sec,
        ack_1k,
    })
}

async fn measure(
    c: &mut Client,
    s: &BenchSettings,
    run: &str,
) -> Result<(f64, Latency), BenchError> {
    Ok((throughput(c, s, run).await?, ack_latency(c, s, run).await?))
}

impl std::fmt::Display for RemoteIngest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "server {} (run {})", self.server, self.run)?;
        writeln!(
            f,
            "StreamTransitions: {:.0} transitions/s",
            self.transitions_per_sec
        )?;
        write!(
            f,
            "StreamTransitions, 1000/batch, one in flight: ack {} ({} batches)",
            self.ack_1k, self.ack_1k.calls
        )
    }
}

/// Batch `b` of `n` transitions from `worker`, in episodes of 1000 steps.
fn make(s: &BenchSettings, run: &str, worker: &str, n: usize, b: usize) -> proto::TransitionBatch {
    let first = b * n;
    proto::TransitionBatch {
        run: run.into(),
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
pub(super) async fn throughput(
    c: &mut Client,
    s: &BenchSettings,
    run: &str,
) -> Result<f64, BenchError> {
    let n = s.ingest_batch;
    let batches = s.ingest_total.div_ceil(n);
    // Batches are built before the clock starts: the client's own work is not the server's.
    let prepared: Vec<_> = (0..batches).map(|b| make(s, run, "bench", n, b)).collect();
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
pub(super) async fn ack_latency(
    c: &mut Client,
    s: &BenchSettings,
    run: &str,
) -> Result<Latency, BenchError> {
    const ROWS: usize = 1000;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut acks = c
        .stream_transitions(ReceiverStream::new(rx))
        .await?
        .into_inner();
    let prepared: Vec<_> = (0..64)
        .map(|b| make(s, run, "bench-ack", ROWS, b))
        .collect();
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
