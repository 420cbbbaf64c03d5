//! `uspc bench --soak SECS`: resident memory under minutes of mixed load on an in-process
//! server: several runs with full replay buffers and learning learners, many streaming
//! clients, a `ScoreAction` flood and periodic checkpoints. After a warm-up, the slope of RSS
//! over time (least squares) should be about zero: anything else is a leak.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio_stream::wrappers::ReceiverStream;

use super::memory::MemorySample;
use super::{bench_env, create_uspc_run, pseudo, BenchError};
use crate::worker::{self, Client};
use uspc_server::proto;
use uspc_server::server::ServeOptions;
use uspc_server::service::learner_thread::CheckpointPolicy;

/// Soak settings.
#[derive(Debug, Clone, Serialize)]
pub struct SoakSettings {
    /// Length of the soak.
    pub seconds: f64,
    /// Runs on the server.
    pub runs: usize,
    /// Streaming clients, spread over the runs.
    pub clients: usize,
    /// Concurrent `ScoreAction` callers.
    pub scorers: usize,
    /// Replay capacity of each run (filled before the clock starts).
    pub buffer: usize,
}

impl SoakSettings {
    /// The acceptance target's load: 32 streaming clients on 4 runs, a ScoreAction flood.
    pub fn new(seconds: f64) -> Self {
        Self {
            seconds,
            runs: 4,
            clients: 32,
            scorers: 4,
            buffer: 4000,
        }
    }
}

/// What the soak measured.
#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    /// What was run.
    pub settings: SoakSettings,
    /// Memory, one reading per second.
    pub samples: Vec<MemorySample>,
    /// RSS slope after the warm-up (first quarter), MiB per minute.
    pub slope_mib_per_min: f64,
    /// The same slope of each part of the memory, MiB per minute (threads: per minute).
    pub slopes: MemorySample,
    /// Transitions acknowledged in all.
    pub transitions: u64,
    /// ScoreAction calls answered.
    pub score_calls: u64,
}

const OBS: usize = 8;
const ACT: usize = 2;
const ROWS: usize = 64;

fn run_name(i: usize) -> String {
    format!("soak-{i}")
}

/// Least-squares slope of y over x.
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if n < 2.0 {
        return 0.0;
    }
    let (mx, my) = (
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx == 0.0 {
        0.0
    } else {
        sxy / sxx
    }
}

async fn create(c: &mut Client, name: String, buffer: usize) -> Result<(), BenchError> {
    let config = format!(
        "[train]\nsteps = 1000000000\nupdate_after = 500\nstart_steps = 500\n\
         buffer_capacity = {buffer}\nbatch_size = 64\n[td3]\nhidden = [32, 32]\n\
         [uspc]\nssn_hidden = [32, 32]\nensemble_size = 3\nk_loc = 4\nk_glob = 4\n"
    );
    let env = bench_env("soak", OBS, ACT, 100);
    create_uspc_run(c, name, env, config).await
}

/// Batch `seq` of a client: 64 transitions, episodes of 100 steps.
fn batch(run: &str, worker: &str, seq: u64) -> proto::TransitionBatch {
    let first = (seq - 1) as usize * ROWS;
    let rows = first..first + ROWS;
    proto::TransitionBatch {
        run: run.into(),
        worker_id: worker.into(),
        seq,
        episode_id: rows.clone().map(|t| (t / 100) as u64).collect(),
        obs: (0..ROWS * OBS).map(|i| pseudo(i + first)).collect(),
        action: (0..ROWS * ACT).map(|i| pseudo(i + 3 * first)).collect(),
        reward: (0..ROWS).map(|i| pseudo(i + 5 * first)).collect(),
        costs: rows.clone().map(|t| (t % 7 == 0) as u8 as f32).collect(),
        next_obs: (0..ROWS * OBS).map(|i| pseudo(i + first + 1)).collect(),
        terminated: vec![false; ROWS],
        truncated: rows.map(|t| t % 100 == 99).collect(),
        ..Default::default()
    }
}

/// Streams until `stop`, one batch in flight; counts acknowledged transitions.
async fn stream(
    mut c: Client,
    run: String,
    worker: String,
    stop: Arc<AtomicBool>,
    acked: Arc<AtomicU64>,
) -> Result<(), BenchError> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut acks = c
        .stream_transitions(ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut seq = 1;
    while !stop.load(Ordering::Relaxed) {
        if tx.send(batch(&run, &worker, seq)).await.is_err() {
            break;
        }
        let Some(ack) = acks.message().await? else {
            break;
        };
        acked.fetch_add(ack.accepted, Ordering::Relaxed);
        seq += 1;
    }
    Ok(())
}

/// Calls ScoreAction (16 observations x 8 actions) on the runs in turn until `stop`.
async fn score(
    mut c: Client,
    runs: usize,
    stop: Arc<AtomicBool>,
    calls: Arc<AtomicU64>,
) -> Result<(), BenchError> {
    let mut i = 0;
    while !stop.load(Ordering::Relaxed) {
        c.score_action(proto::ScoreRequest {
            run: run_name(i % runs),
            obs: (0..16 * OBS).map(|j| pseudo(j + i)).collect(),
            actions: (0..16 * 8 * ACT).map(|j| pseudo(j + 7 * i)).collect(),
            actions_per_obs: 8,
        })
        .await?;
        calls.fetch_add(1, Ordering::Relaxed);
        i += 1;
    }
    Ok(())
}

/// Fills every run's buffer (one client per run) before the clock starts.
async fn prefill(c: &Client, s: &SoakSettings) -> Result<(), BenchError> {
    let mut tasks = Vec::new();
    for r in 0..s.runs {
        let mut c = c.clone();
        let n = s.buffer.div_ceil(ROWS) as u64 + 1;
        tasks.push(tokio::spawn(async move {
            let batches: Vec<_> = (1..=n).map(|q| batch(&run_name(r), "prefill", q)).collect();
            let mut acks = c
                .stream_transitions(tokio_stream::iter(batches))
                .await?
                .into_inner();
            while acks.message().await?.is_some() {}
            Ok::<_, BenchError>(())
        }));
    }
    for t in tasks {
        t.await.map_err(std::io::Error::other)??;
    }
    Ok(())
}

/// Runs the soak against a fresh in-process server.
pub async fn run(s: SoakSettings) -> Result<SoakReport, BenchError> {
    let dir = tempfile::tempdir()?;
    let mut opts = ServeOptions::local(dir.path().join("s.db"), dir.path().join("d"));
    opts.checkpoints = CheckpointPolicy {
        every_updates: 0,
        every: Duration::from_secs(10),
    };
    let server = uspc_server::server::start(opts).await?;
    let c = worker::connect(&format!("http://{}", server.grpc_addr), None).await?;
    for r in 0..s.runs {
        create(&mut c.clone(), run_name(r), s.buffer).await?;
    }
    prefill(&c, &s).await?;
    let stop = Arc::new(AtomicBool::new(false));
    let (acked, calls) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let mut tasks = Vec::new();
    for i in 0..s.clients {
        let (run, worker) = (run_name(i % s.runs), format!("soak-client-{i}"));
        let f = stream(c.clone(), run, worker, stop.clone(), acked.clone());
        tasks.push(tokio::spawn(f));
    }
    for _ in 0..s.scorers {
        tasks.push(tokio::spawn(score(
            c.clone(),
            s.runs,
            stop.clone(),
            calls.clone(),
        )));
    }
    let (start, mut samples) = (Instant::now(), Vec::new());
    while start.elapsed().as_secs_f64() < s.seconds {
        tokio::time::sleep(Duration::from_secs(1)).await;
        samples.push(MemorySample::now(start.elapsed().as_secs_f64()));
    }
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.map_err(std::io::Error::other)??;
    }
    server.shutdown().await?;
    let slopes = slopes_after(&samples, s.seconds / 4.0);
    Ok(SoakReport {
        slope_mib_per_min: slopes.rss,
        slopes,
        settings: s,
        samples,
        transitions: acked.load(Ordering::Relaxed),
        score_calls: calls.load(Ordering::Relaxed),
    })
}

/// Per-minute slope of each field over the samples from `warmup` seconds on.
fn slopes_after(samples: &[MemorySample], warmup: f64) -> MemorySample {
    let late: Vec<_> = samples.iter().filter(|m| m.t >= warmup).collect();
    let per_min = |f: fn(&MemorySample) -> f64| {
        let points: Vec<_> = late.iter().map(|m| (m.t, f(m))).collect();
        slope(&points) * 60.0
    };
    MemorySample {
        t: warmup,
        rss: per_min(|m| m.rss),
        threads: per_min(|m| m.threads as f64).round().max(0.0) as u64,
        rss_anon: per_min(|m| m.rss_anon),
        rss_file: per_min(|m| m.rss_file),
        rss_shmem: per_min(|m| m.rss_shmem),
        libc_heap: per_min(|m| m.libc_heap),
        libc_free: per_min(|m| m.libc_free),
        sqlite: per_min(|m| m.sqlite),
    }
}

impl std::fmt::Display for SoakReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.settings;
        let (first, last) = (
            self.samples.first().copied().unwrap_or_default(),
            self.samples.last().copied().unwrap_or_default(),
        );
        writeln!(
            f,
            "soak {:.0} s: {} runs, {} streaming clients, {} ScoreAction callers",
            s.seconds, s.runs, s.clients, s.scorers
        )?;
        writeln!(
            f,
            "{} transitions acknowledged, {} ScoreAction calls",
            self.transitions, self.score_calls
        )?;
        writeln!(
            f,
            "MiB, start -> end (slope after the first quarter, per minute):"
        )?;
        let d = &self.slopes;
        let rows = [
            ("RSS", first.rss, last.rss, d.rss),
            ("  anonymous", first.rss_anon, last.rss_anon, d.rss_anon),
            ("  file pages", first.rss_file, last.rss_file, d.rss_file),
            ("  shared", first.rss_shmem, last.rss_shmem, d.rss_shmem),
            ("glibc heap", first.libc_heap, last.libc_heap, d.libc_heap),
            ("  of it free", first.libc_free, last.libc_free, d.libc_free),
            ("  SQLite live", first.sqlite, last.sqlite, d.sqlite),
        ];
        for (name, a, b, per_min) in rows {
            writeln!(f, "  {name:<20} {a:8.1} -> {b:8.1}  ({per_min:+.2}/min)")?;
        }
        write!(f, "  threads {} -> {}", first.threads, last.threads)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn slope_of_a_line_and_of_noise_around_a_level() {
        let line: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 3.0 + 2.0 * i as f64)).collect();
        assert!((super::slope(&line) - 2.0).abs() < 1e-12);
        let flat: Vec<(f64, f64)> = (0..10)
            .map(|i| (i as f64, if i % 2 == 0 { 5.0 } else { 6.0 }))
            .collect();
        assert!(super::slope(&flat).abs() < 0.2);
    }
}
