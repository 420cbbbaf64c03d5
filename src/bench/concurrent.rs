//! `uspc bench --concurrent 1,8,32`: N clients, each on its own connection, each sending
//! single-observation `Act` (then single-action `ScoreAction`, then single-proposal
//! `FilterAction` with the default search) calls back to back, against a
//! server that gathers concurrent calls into one pass ([`uspc_server::service::batching`]) and one
//! that answers each alone. Reports calls/s over all clients and the latency percentiles.

use std::fmt;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::task::JoinSet;

use super::{bench_config, bench_env, create_uspc_run, latency, pseudo};
use super::{BenchError, BenchSettings, Latency};
use crate::worker;
use uspc_server::proto;
use uspc_server::server::ServeOptions;
use uspc_server::service::batching::Batching;

/// One (call, clients, batching) measurement.
#[derive(Debug, Clone, Serialize)]
pub struct ConcurrentRow {
    /// `Act`, `ScoreAction` or `FilterAction`.
    pub call: &'static str,
    /// Concurrent clients.
    pub clients: usize,
    /// Whether the server gathered calls.
    pub batching: bool,
    /// Calls answered per second, all clients together.
    pub calls_per_sec: f64,
    /// Per-call latency over every client.
    pub latency: Latency,
}

/// Every measurement, and each gathered row's throughput over the matching unbatched one.
#[derive(Debug, Clone, Serialize)]
pub struct ConcurrentReport {
    /// Network sizes and seconds per measurement.
    pub settings: BenchSettings,
    /// Rows in order: batching off then on, per call, per client count.
    pub rows: Vec<ConcurrentRow>,
}

/// Measures every client count with batching off, then as `on` says (a fresh server each).
pub async fn run(
    s: BenchSettings,
    clients: &[usize],
    on: Batching,
) -> Result<ConcurrentReport, BenchError> {
    let mut rows = Vec::new();
    for batching in [Batching::off(), on] {
        let dir = tempfile::tempdir()?;
        let mut opts = ServeOptions::local(dir.path().join("b.db"), dir.path().join("d"));
        opts.batching = batching;
        let server = uspc_server::server::start(opts).await?;
        let url = format!("http://{}", server.grpc_addr);
        let mut c = worker::connect(&url, None).await?;
        let batching = batching.max_rows > 0;
        rows.extend(measure(&mut c, &url, "bench".into(), &s, clients, batching).await?);
        server.shutdown().await?;
    }
    Ok(ConcurrentReport { settings: s, rows })
}

/// The same measurements against two running servers in other processes, `off` answering
/// each call alone (`uspc serve --infer-batch-rows 0`) and `on` gathering them, so clients
/// and server can be given cores of their own. Each gets a fresh run, stopped afterwards.
pub async fn remote(
    s: BenchSettings,
    clients: &[usize],
    off: &str,
    on: &str,
) -> Result<ConcurrentReport, BenchError> {
    let mut rows = Vec::new();
    for (url, batching) in [(off, false), (on, true)] {
        let run = worker::fresh_worker_id("bench-concurrent");
        let mut c = worker::connect(url, None).await?;
        let measured = measure(&mut c, url, run.clone(), &s, clients, batching).await;
        c.stop_run(proto::RunRef { run }).await?;
        rows.extend(measured?);
    }
    Ok(ConcurrentReport { settings: s, rows })
}

/// Creates `run` through `c` and floods the server at `url` with each call at each client
/// count.
async fn measure(
    c: &mut worker::Client,
    url: &str,
    run: String,
    s: &BenchSettings,
    clients: &[usize],
    batching: bool,
) -> Result<Vec<ConcurrentRow>, BenchError> {
    let env = bench_env("bench", s.obs_dim, s.act_dim, 1000);
    create_uspc_run(c, run.clone(), env, bench_config(s)).await?;
    let mut rows = Vec::new();
    for call in ["Act", "ScoreAction", "FilterAction"] {
        for &n in clients {
            let us = flood(url, &run, s, call, n.max(1)).await?;
            rows.push(ConcurrentRow {
                call,
                clients: n.max(1),
                batching,
                calls_per_sec: us.len() as f64 / s.seconds,
                latency: latency(us),
            });
        }
    }
    Ok(rows)
}

/// `n` clients calling back to back for `s.seconds`; every call's latency, microseconds.
async fn flood(
    url: &str,
    run: &str,
    s: &BenchSettings,
    call: &'static str,
    n: usize,
) -> Result<Vec<f64>, BenchError> {
    let end = Instant::now() + Duration::from_secs_f64(s.seconds);
    let mut tasks = JoinSet::new();
    for i in 0..n {
        let mut c = worker::connect(url, None).await?;
        let obs: Vec<f32> = (0..s.obs_dim).map(|j| pseudo(i * 131 + j)).collect();
        let act: Vec<f32> = (0..s.act_dim).map(|j| pseudo(i * 17 + j + 5)).collect();
        let run = run.to_string();
        tasks.spawn(async move {
            let mut us = Vec::new();
            while Instant::now() < end {
                let t = Instant::now();
                match call {
                    "Act" => {
                        let req = proto::ActRequest {
                            run: run.clone(),
                            obs: obs.clone(),
                            explore: false,
                        };
                        c.act(req).await?;
                    }
                    "ScoreAction" => {
                        let req = proto::ScoreRequest {
                            run: run.clone(),
                            obs: obs.clone(),
                            actions: act.clone(),
                            actions_per_obs: 1,
                        };
                        c.score_action(req).await?;
                    }
                    _ => {
                        let req = proto::FilterRequest {
                            run: run.clone(),
                            obs: obs.clone(),
                            actions: act.clone(),
                            ..Default::default()
                        };
                        c.filter_action(req).await?;
                    }
                }
                us.push(t.elapsed().as_secs_f64() * 1e6);
            }
            Ok::<_, BenchError>(us)
        });
    }
    let mut all = Vec::new();
    while let Some(r) = tasks.join_next().await {
        all.extend(r.map_err(std::io::Error::other)??);
    }
    Ok(all)
}

impl fmt::Display for ConcurrentReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.settings;
        writeln!(
            f,
            "networks {:?}, {} critics, obs {}, act {}; single-observation calls, {} s each",
            s.hidden, s.ensemble, s.obs_dim, s.act_dim, s.seconds
        )?;
        writeln!(
            f,
            "{:<12} {:>7} {:>9} {:>10} {:>9} {:>9} {:>9}",
            "call", "clients", "batching", "calls/s", "p50 us", "p99 us", "vs off"
        )?;
        for r in &self.rows {
            let off = self
                .rows
                .iter()
                .find(|o| !o.batching && o.call == r.call && o.clients == r.clients);
            let gain = match (r.batching, off) {
                (true, Some(o)) => format!("{:.2}x", r.calls_per_sec / o.calls_per_sec.max(1e-9)),
                _ => "-".into(),
            };
            writeln!(
                f,
                "{:<12} {:>7} {:>9} {:>10.0} {:>9.0} {:>9.0} {:>9}",
                r.call,
                r.clients,
                if r.batching { "on" } else { "off" },
                r.calls_per_sec,
                r.latency.p50_us,
                r.latency.p99_us,
                gain
            )?;
        }
        Ok(())
    }
}
