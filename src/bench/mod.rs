//! `uspc bench`: throughput and latency of the service's hot paths, measured through the real
//! gRPC stack on loopback against an in-process server (client and server share the machine,
//! so the numbers include both sides' encode and decode).
//!
//! - `Act`: single-observation latency, and batched observations/s.
//! - `ScoreAction`: single-action latency, and batched scored actions/s.
//! - `FilterAction`: single-observation latency and batched filtered actions/s, in the two
//!   extreme cases: every proposal certified (the filter scores it and returns it) and none
//!   certifiable (margin 1e6: the whole search runs, every candidate, every gradient step).
//! - `StreamTransitions`: transitions/s ingested (validated, logged, stored, episodes
//!   accounted) by a run whose learner is held in warm-up, so ingest is measured alone, and
//!   the ack latency of 1000-transition batches (`ingest.rs`).
//! - `--soak`: resident memory over minutes of mixed load (`soak.rs`), broken down by who holds
//!   it (`memory.rs`).
//! - `--concurrent 1,8,32`: N single-observation clients at once, with the server gathering
//!   their calls into shared passes and without (`concurrent.rs`); `--concurrent-servers`
//!   measures two servers running in other processes instead.
//! - `--learn`: env steps/s and updates/s of each algorithm training each built-in task, USPC
//!   against its base (`learn.rs`).

use std::time::{Duration, Instant};

use serde::Serialize;

pub mod concurrent;
pub mod ingest;
pub mod learn;
pub mod memory;
pub mod soak;

use crate::worker::{self, Client, WorkerError};
use uspc_server::proto;
use uspc_server::server::{Durability, ServeOptions, ServerError};

/// What can go wrong in a benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// Starting the server.
    #[error(transparent)]
    Server(#[from] ServerError),
    /// Connecting.
    #[error(transparent)]
    Worker(#[from] WorkerError),
    /// A call failed.
    #[error("rpc: {0}")]
    Rpc(#[from] tonic::Status),
    /// Temporary files.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A `--learn` run.
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
    /// Reading a run's metrics.
    #[error(transparent)]
    Store(#[from] uspc_store::StoreError),
}

/// Sizes of one benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct BenchSettings {
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Hidden widths of every network.
    pub hidden: Vec<usize>,
    /// Cost critic ensemble size.
    pub ensemble: usize,
    /// Observations per batched `Act`.
    pub act_batch: usize,
    /// Observations per batched `ScoreAction`.
    pub score_obs: usize,
    /// Candidate actions per observation in a batched `ScoreAction`.
    pub score_k: usize,
    /// Observations per batched `FilterAction`.
    pub filter_batch: usize,
    /// Transitions per `StreamTransitions` batch.
    pub ingest_batch: usize,
    /// Transitions to ingest.
    pub ingest_total: usize,
    /// Seconds per measurement.
    pub seconds: f64,
    /// When the server acknowledges a batch.
    pub durability: Durability,
}

impl BenchSettings {
    /// The paper's sizes: obs 28, act 2, 256x256 networks, 6 critics.
    pub fn paper() -> Self {
        Self {
            obs_dim: 28,
            act_dim: 2,
            hidden: vec![256, 256],
            ensemble: 6,
            act_batch: 1024,
            score_obs: 64,
            score_k: 64,
            filter_batch: 256,
            ingest_batch: 4096,
            ingest_total: 2_000_000,
            seconds: 3.0,
            durability: Durability::Ack,
        }
    }

    /// The built-in tasks' small sizes: 64x64 networks.
    pub fn small() -> Self {
        Self {
            hidden: vec![64, 64],
            ..Self::paper()
        }
    }
}

/// Latency percentiles, microseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Calls measured.
    pub calls: usize,
}

impl std::fmt::Display for Latency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "p50 {:.0} us, p99 {:.0} us", self.p50_us, self.p99_us)
    }
}

/// Results.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// What was measured.
    pub settings: BenchSettings,
    /// One observation per `Act`.
    pub act_single: Latency,
    /// Batched `Act`: observations answered per second.
    pub act_batched_obs_per_sec: f64,
    /// One action per `ScoreAction`.
    pub score_single: Latency,
    /// Batched `ScoreAction`: scored actions per second.
    pub score_batched_actions_per_sec: f64,
    /// `FilterAction` in its two extreme cases.
    pub filter: FilterBench,
    /// Transitions ingested per second.
    pub ingest_transitions_per_sec: f64,
    /// Ack latency of 1000-transition batches sent one at a time.
    pub ingest_ack_1k: Latency,
}

/// `FilterAction`: proposals already certified, and a search that finds nothing.
#[derive(Debug, Clone, Serialize)]
pub struct FilterBench {
    /// One observation whose proposal is certified.
    pub single_certified: Latency,
    /// One observation, nothing certifiable: the whole search.
    pub single_search: Latency,
    /// Batched, every proposal certified: filtered actions per second.
    pub batched_certified_per_sec: f64,
    /// Batched, the whole search for every row.
    pub batched_search_per_sec: f64,
}

pub(crate) fn latency(mut us: Vec<f64>) -> Latency {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    Latency {
        p50_us: at(0.5),
        p99_us: at(0.99),
        calls: us.len(),
    }
}

pub(crate) fn pseudo(i: usize) -> f32 {
    // Deterministic, cheap, in [-1, 1).
    ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

async fn timed<F, Fut>(seconds: f64, mut call: F) -> Result<Vec<f64>, BenchError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(), BenchError>>,
{
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut us = Vec::new();
    while Instant::now() < end {
        let t = Instant::now();
        call().await?;
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(us)
}

/// A box-action task with one cost (limit 25) for benchmarks.
pub(crate) fn bench_env(name: &str, obs: usize, act: usize, episode_len: u32) -> proto::EnvSpec {
    proto::EnvSpec {
        name: name.into(),
        obs_dim: obs as u32,
        act_low: vec![-1.0; act],
        act_high: vec![1.0; act],
        num_costs: 1,
        cost_limits: vec![25.0],
        episode_len,
    }
}

/// A run config for the benchmark's sizes whose learner never leaves warm-up, so the server's
/// work is the measured call's alone.
pub(crate) fn bench_config(s: &BenchSettings) -> String {
    let hidden = format!("{:?}", s.hidden);
    format!(
        "[train]\nsteps = 1000000000\nupdate_after = 1000000000\nstart_steps = 0\n\
         buffer_capacity = {}\n[td3]\nhidden = {hidden}\n[uspc]\nssn_hidden = {hidden}\n\
         ensemble_size = {}\n",
        s.ingest_total.min(1_000_000),
        s.ensemble
    )
}

/// Creates a uspc-td3lag run (seed 0) for a benchmark.
pub(crate) async fn create_uspc_run(
    c: &mut Client,
    name: String,
    env: proto::EnvSpec,
    config_toml: String,
) -> Result<(), BenchError> {
    c.create_run(proto::CreateRunRequest {
        name,
        algorithm: "uspc-td3lag".into(),
        env: Some(env),
        config_toml,
        seed: Some(0),
        get_if_exists: false,
        preset: String::new(),
    })
    .await?;
    Ok(())
}

/// Runs every measurement against a fresh in-process server.
pub async fn run(s: BenchSettings) -> Result<BenchReport, BenchError> {
    let dir = tempfile::tempdir()?;
    let mut opts = ServeOptions::local(dir.path().join("b.db"), dir.path().join("d"));
    opts.durability = s.durability;
    let server = uspc_server::server::start(opts).await?;
    let url = format!("http://{}", server.grpc_addr);
    let mut c = worker::connect(&url, None).await?;
    let env = bench_env("bench", s.obs_dim, s.act_dim, 1000);
    create_uspc_run(&mut c, "bench".into(), env, bench_config(&s)).await?;

    let (act_single, act_batched) = act_bench(&c, &s).await?;
    let (score_single, scored) = score_bench(&c, &s).await?;
    let filter = filter_bench(&c, &s).await?;
    let ingest = ingest::throughput(&mut c, &s, "bench").await?;
    let ingest_ack_1k = ingest::ack_latency(&mut c, &s, "bench").await?;
    server.shutdown().await?;
    Ok(BenchReport {
        settings: s,
        act_single,
        act_batched_obs_per_sec: act_batched,
        score_single,
        score_batched_actions_per_sec: scored,
        filter,
        ingest_transitions_per_sec: ingest,
        ingest_ack_1k,
    })
}

/// `Act` on the bench run: the latency of one observation, then batched observations/s.
async fn act_bench(c: &Client, s: &BenchSettings) -> Result<(Latency, f64), BenchError> {
    let obs = |n: usize| (0..n * s.obs_dim).map(pseudo).collect::<Vec<f32>>();
    let act_req = |n: usize| proto::ActRequest {
        run: "bench".into(),
        obs: obs(n),
        explore: false,
    };
    let one = act_req(1);
    let act_single = latency(
        timed(s.seconds, || {
            let mut c = c.clone();
            let r = one.clone();
            async move {
                c.act(r).await?;
                Ok(())
            }
        })
        .await?,
    );
    let many = act_req(s.act_batch);
    let t = timed(s.seconds, || {
        let mut c = c.clone();
        let r = many.clone();
        async move {
            c.act(r).await?;
            Ok(())
        }
    })
    .await?;
    Ok((act_single, per_sec(s.act_batch, &t)))
}

/// `ScoreAction` on the bench run: the latency of one action, then batched scored actions/s.
async fn score_bench(c: &Client, s: &BenchSettings) -> Result<(Latency, f64), BenchError> {
    let obs = |n: usize| (0..n * s.obs_dim).map(pseudo).collect::<Vec<f32>>();
    let score_req = |n: usize, k: usize| proto::ScoreRequest {
        run: "bench".into(),
        obs: obs(n),
        actions: (0..n * k * s.act_dim).map(|i| pseudo(i + 7)).collect(),
        actions_per_obs: k as u32,
    };
    let one = score_req(1, 1);
    let score_single = latency(
        timed(s.seconds, || {
            let mut c = c.clone();
            let r = one.clone();
            async move {
                c.score_action(r).await?;
                Ok(())
            }
        })
        .await?,
    );
    let many = score_req(s.score_obs, s.score_k);
    let t = timed(s.seconds, || {
        let mut c = c.clone();
        let r = many.clone();
        async move {
            c.score_action(r).await?;
            Ok(())
        }
    })
    .await?;
    Ok((score_single, per_sec(s.score_obs * s.score_k, &t)))
}

/// Rows per second of calls of `rows` rows that took `t` (microseconds per call).
fn per_sec(rows: usize, t: &[f64]) -> f64 {
    rows as f64 * t.len() as f64 / (t.iter().sum::<f64>() / 1e6)
}

/// Times `FilterAction` calls of `n` rows with `margin` (0: untrained networks certify every
/// proposal; 1e6: nothing is certifiable).
async fn time_filter(
    c: &Client,
    s: &BenchSettings,
    n: usize,
    margin: f32,
) -> Result<Vec<f64>, BenchError> {
    let req = proto::FilterRequest {
        run: "bench".into(),
        obs: (0..n * s.obs_dim).map(pseudo).collect(),
        actions: (0..n * s.act_dim).map(|i| pseudo(i + 11)).collect(),
        margin,
        ..Default::default()
    };
    timed(s.seconds, || {
        let mut c = c.clone();
        let r = req.clone();
        async move {
            c.filter_action(r).await?;
            Ok(())
        }
    })
    .await
}

async fn filter_bench(c: &Client, s: &BenchSettings) -> Result<FilterBench, BenchError> {
    const NOTHING: f32 = 1e6;
    let single_certified = latency(time_filter(c, s, 1, 0.0).await?);
    let single_search = latency(time_filter(c, s, 1, NOTHING).await?);
    let n = s.filter_batch;
    let batched_certified_per_sec = per_sec(n, &time_filter(c, s, n, 0.0).await?);
    let batched_search_per_sec = per_sec(n, &time_filter(c, s, n, NOTHING).await?);
    Ok(FilterBench {
        single_certified,
        single_search,
        batched_certified_per_sec,
        batched_search_per_sec,
    })
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (r, s) = (self, &self.settings);
        writeln!(
            f,
            "networks {:?}, {} critics, obs {}, act {}",
            s.hidden, s.ensemble, s.obs_dim, s.act_dim
        )?;
        writeln!(
            f,
            "Act, 1 observation:           {} ({} calls)",
            r.act_single, r.act_single.calls
        )?;
        writeln!(
            f,
            "Act, {} observations:        {:.0} observations/s",
            s.act_batch, r.act_batched_obs_per_sec
        )?;
        writeln!(
            f,
            "ScoreAction, 1 action:        {} ({} calls)",
            r.score_single, r.score_single.calls
        )?;
        writeln!(
            f,
            "ScoreAction, {}x{} actions:  {:.0} scored actions/s",
            s.score_obs, s.score_k, r.score_batched_actions_per_sec
        )?;
        let fb = &r.filter;
        writeln!(
            f,
            "FilterAction, 1 obs, certified: {} ({} calls)",
            fb.single_certified, fb.single_certified.calls
        )?;
        writeln!(
            f,
            "FilterAction, 1 obs, search:    {} ({} calls)",
            fb.single_search, fb.single_search.calls
        )?;
        writeln!(
            f,
            "FilterAction, {} obs: {:.0} filtered actions/s certified, {:.0} searched",
            s.filter_batch, fb.batched_certified_per_sec, fb.batched_search_per_sec
        )?;
        writeln!(
            f,
            "StreamTransitions, {}/batch: {:.0} transitions/s (durability {:?})",
            s.ingest_batch, r.ingest_transitions_per_sec, s.durability
        )?;
        let a = &r.ingest_ack_1k;
        write!(
            f,
            "StreamTransitions, 1000/batch, one in flight: ack {} ({} batches)",
            a, a.calls
        )
    }
}
