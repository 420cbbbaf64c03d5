//! `uspc bench --learn`: what USPC costs a user in wall-clock. Each algorithm trains on each
//! built-in task through the real service (an in-process server, workers over loopback gRPC,
//! the same path as `uspc train`), and the report gives env steps/s and updates/s end to end,
//! each USPC run's ratio to its base with the same seed, and the share of anchors S_target let
//! through to the ensemble (the UCB work Algorithm 1 asks for) over the second half of
//! training. With `parallel > 1` the seeds of a cell train that many at a time on the one
//! server, and the report adds their aggregate updates/s and the slowest and fastest run's
//! (several runs sharing the process's thread pool, `--threads`).

use std::fmt;
use std::time::Instant;

use serde::Serialize;
use tokio::sync::watch;
use tokio::task::JoinSet;
use uspc_core::config::{Algorithm, Preset};

use super::BenchError;
use crate::train::{resolve_config, ConfigLayers, TrainJob};
use uspc_server::server::ServeOptions;
use uspc_store::Store;

/// What `--learn` trains.
#[derive(Debug, Clone, Serialize)]
pub struct LearnSettings {
    /// Built-in tasks.
    pub envs: Vec<String>,
    /// Algorithms; a USPC one is compared with its base when both are listed.
    pub algorithms: Vec<Algorithm>,
    /// Env steps per run (the task's default budget when unset).
    pub steps: Option<u64>,
    /// Seeds: every cell trains once per seed.
    pub seeds: Vec<u64>,
    /// Worker tasks per run.
    pub workers: usize,
    /// Runs of one cell (its seeds) trained at once.
    pub parallel: usize,
}

impl LearnSettings {
    /// Every built-in task, the four algorithms of the paper's comparison, 4000 steps, seed 0.
    pub fn all_builtins() -> Self {
        Self {
            envs: uspc_core::env::ENV_NAMES
                .iter()
                .map(|s| s.to_string())
                .collect(),
            algorithms: vec![
                Algorithm::Td3Lag,
                Algorithm::UspcTd3Lag,
                Algorithm::Cvpo,
                Algorithm::UspcCvpo,
            ],
            steps: Some(4000),
            seeds: vec![0],
            workers: 1,
            parallel: 1,
        }
    }
}

/// One trained run.
#[derive(Debug, Clone, Serialize)]
pub struct LearnRow {
    /// Task.
    pub env: String,
    /// Algorithm name.
    pub algorithm: String,
    /// Seed.
    pub seed: u64,
    /// Runs training at the same time as this one (itself included).
    pub concurrent: usize,
    /// Env steps collected.
    pub env_steps: u64,
    /// Gradient updates done.
    pub updates: u64,
    /// Wall-clock seconds, run creation to the learner's last update.
    pub seconds: f64,
    /// `env_steps / seconds`.
    pub env_steps_per_sec: f64,
    /// `updates / seconds`.
    pub updates_per_sec: f64,
    /// For a USPC run: its env steps/s over its base's on the same task and seed.
    pub ratio_to_base: Option<f64>,
    /// For a USPC run: mean share of anchors S_target deemed safe (first constraint) over the
    /// metric records of the second half of training.
    pub safe_anchor_share: Option<f64>,
    /// For a USPC run: mean share of the rows Algorithm 1 asked the ensemble for that were
    /// copies of an identical corner anchor (computed once), same records.
    pub duplicate_anchor_share: Option<f64>,
}

/// Runs of one cell that trained at the same time.
#[derive(Debug, Clone, Serialize)]
pub struct LearnGroup {
    /// Task.
    pub env: String,
    /// Algorithm name.
    pub algorithm: String,
    /// Runs trained at once.
    pub runs: usize,
    /// Wall-clock seconds until the last of them finished.
    pub seconds: f64,
    /// Their updates over `seconds`.
    pub aggregate_updates_per_sec: f64,
    /// The slowest run's updates/s.
    pub min_run_updates_per_sec: f64,
    /// The fastest run's updates/s.
    pub max_run_updates_per_sec: f64,
}

/// Every run of `--learn`.
#[derive(Debug, Clone, Serialize)]
pub struct LearnReport {
    /// What was asked for.
    pub settings: LearnSettings,
    /// One row per task, algorithm and seed, in that order.
    pub rows: Vec<LearnRow>,
    /// With `parallel > 1`: one per group of runs trained at once.
    pub groups: Vec<LearnGroup>,
}

/// Trains every cell on one in-process server, `parallel` seeds at a time.
pub async fn run(s: LearnSettings) -> Result<LearnReport, BenchError> {
    let dir = tempfile::tempdir()?;
    let opts = ServeOptions::local(dir.path().join("learn.db"), dir.path().join("d"));
    let server = uspc_server::server::start(opts).await?;
    let url = format!("http://{}", server.grpc_addr);
    let store = server.registry().store().clone();
    let (mut rows, mut groups) = (Vec::new(), Vec::new());
    for env in &s.envs {
        for &algorithm in &s.algorithms {
            for seeds in s.seeds.chunks(s.parallel.max(1)) {
                let started = Instant::now();
                let mut runs = JoinSet::new();
                let at_once = seeds.len();
                for &seed in seeds {
                    let (s, env, url, store) = (s.clone(), env.clone(), url.clone(), store.clone());
                    runs.spawn(async move {
                        train_one(&s, &env, algorithm, seed, at_once, &url, &store).await
                    });
                }
                let mut done = Vec::new();
                while let Some(r) = runs.join_next().await {
                    done.push(r.map_err(std::io::Error::other)??);
                }
                done.sort_by_key(|r| r.seed);
                if seeds.len() > 1 {
                    groups.push(group(
                        env,
                        algorithm,
                        &done,
                        started.elapsed().as_secs_f64(),
                    ));
                }
                rows.extend(done);
            }
        }
    }
    server.shutdown().await?;
    fill_ratios(&mut rows);
    Ok(LearnReport {
        settings: s,
        rows,
        groups,
    })
}

fn group(env: &str, algorithm: Algorithm, runs: &[LearnRow], seconds: f64) -> LearnGroup {
    let ups = runs.iter().map(|r| r.updates_per_sec);
    LearnGroup {
        env: env.to_string(),
        algorithm: algorithm.name().to_string(),
        runs: runs.len(),
        seconds,
        aggregate_updates_per_sec: runs.iter().map(|r| r.updates as f64).sum::<f64>()
            / seconds.max(1e-9),
        min_run_updates_per_sec: ups.clone().fold(f64::INFINITY, f64::min),
        max_run_updates_per_sec: ups.fold(0.0, f64::max),
    }
}

async fn train_one(
    s: &LearnSettings,
    env: &str,
    algorithm: Algorithm,
    seed: u64,
    concurrent: usize,
    url: &str,
    store: &Store,
) -> Result<LearnRow, BenchError> {
    let mut layers = ConfigLayers::new(env, algorithm, Preset::Auto);
    layers.steps = s.steps;
    layers.seed = Some(seed);
    let job = TrainJob {
        env: env.to_string(),
        algorithm,
        config: resolve_config(&layers)?,
        name: TrainJob::default_name(algorithm, env, seed),
        workers: s.workers.max(1),
        envs_per_worker: 1,
        attach: false,
        shield: Default::default(),
        tls_ca: None,
        token: None,
    };
    let started = Instant::now();
    let mut client = job.connect(url).await?;
    let run = job.create(&mut client).await?;
    let (_keep, never) = watch::channel(false);
    let out = job.train(client, &run, url, store, |_| {}, never).await?;
    let seconds = started.elapsed().as_secs_f64().max(1e-9);
    let sum = out.summary;
    Ok(LearnRow {
        env: env.to_string(),
        algorithm: algorithm.name().to_string(),
        seed,
        concurrent,
        env_steps: sum.env_steps,
        updates: sum.updates,
        seconds,
        env_steps_per_sec: sum.env_steps as f64 / seconds,
        updates_per_sec: sum.updates as f64 / seconds,
        ratio_to_base: None,
        safe_anchor_share: late_mean(store, run.id, "safe_anchor_share").await?,
        duplicate_anchor_share: late_mean(store, run.id, "duplicate_anchor_share").await?,
    })
}

/// Mean of metric `key`'s first value over the records at or after half the last update.
async fn late_mean(store: &Store, run_id: i64, key: &str) -> Result<Option<f64>, BenchError> {
    let rows = store.metrics(run_id, u32::MAX).await?;
    let last = rows.iter().map(|r| r.update_step).max().unwrap_or(0);
    let values: Vec<f64> = rows
        .iter()
        .filter(|r| 2 * r.update_step >= last)
        .filter_map(|r| r.values.get(key)?.get(0)?.as_f64())
        .collect();
    Ok((!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64))
}

/// The base a USPC algorithm is measured against.
fn base_of(name: &str) -> Option<&'static str> {
    match name {
        "uspc-td3lag" => Some("td3lag"),
        "uspc-cvpo" => Some("cvpo"),
        _ => None,
    }
}

fn fill_ratios(rows: &mut [LearnRow]) {
    let ratios: Vec<Option<f64>> = rows
        .iter()
        .map(|r| {
            let base = base_of(&r.algorithm)?;
            rows.iter()
                .find(|b| b.env == r.env && b.algorithm == base && b.seed == r.seed)
                .map(|b| r.env_steps_per_sec / b.env_steps_per_sec.max(1e-9))
        })
        .collect();
    for (r, ratio) in rows.iter_mut().zip(ratios) {
        r.ratio_to_base = ratio;
    }
}

impl fmt::Display for LearnReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<13} {:<12} {:>4} {:>8} {:>8} {:>8} {:>11} {:>10} {:>8} {:>6} {:>6}",
            "task",
            "algorithm",
            "seed",
            "steps",
            "updates",
            "seconds",
            "env steps/s",
            "updates/s",
            "vs base",
            "safe%",
            "twin%"
        )?;
        for r in &self.rows {
            let ratio = r.ratio_to_base.map(|x| format!("{x:.2}x"));
            let share = r.safe_anchor_share.map(|x| format!("{:.1}", 100.0 * x));
            let twins = r
                .duplicate_anchor_share
                .map(|x| format!("{:.1}", 100.0 * x));
            writeln!(
                f,
                "{:<13} {:<12} {:>4} {:>8} {:>8} {:>8.1} {:>11.1} {:>10.1} {:>8} {:>6} {:>6}",
                r.env,
                r.algorithm,
                r.seed,
                r.env_steps,
                r.updates,
                r.seconds,
                r.env_steps_per_sec,
                r.updates_per_sec,
                ratio.as_deref().unwrap_or("-"),
                share.as_deref().unwrap_or("-"),
                twins.as_deref().unwrap_or("-"),
            )?;
        }
        if !self.groups.is_empty() {
            writeln!(f, "runs trained at once:")?;
        }
        for g in &self.groups {
            writeln!(
                f,
                "{:<13} {:<12} {} runs: {:.1} updates/s together in {:.1} s (each {:.1}-{:.1})",
                g.env,
                g.algorithm,
                g.runs,
                g.aggregate_updates_per_sec,
                g.seconds,
                g.min_run_updates_per_sec,
                g.max_run_updates_per_sec
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(env: &str, algorithm: &str, seed: u64, sps: f64) -> LearnRow {
        LearnRow {
            env: env.into(),
            algorithm: algorithm.into(),
            seed,
            concurrent: 1,
            env_steps: 0,
            updates: 0,
            seconds: 1.0,
            env_steps_per_sec: sps,
            updates_per_sec: 0.0,
            ratio_to_base: None,
            safe_anchor_share: None,
            duplicate_anchor_share: None,
        }
    }

    #[test]
    fn a_uspc_run_is_compared_with_its_base_on_the_same_task_and_seed_only() {
        let mut rows = vec![
            row("velocity", "td3lag", 0, 400.0),
            row("velocity", "td3lag", 1, 800.0),
            row("velocity", "uspc-td3lag", 1, 200.0),
            row("toy-1d", "uspc-td3lag", 0, 100.0),
            row("velocity", "uspc-cvpo", 0, 50.0),
        ];
        fill_ratios(&mut rows);
        let ratios: Vec<_> = rows.iter().map(|r| r.ratio_to_base).collect();
        assert_eq!(ratios, vec![None, None, Some(0.25), None, None]);
    }
}
