//! Kill -9 at random points while a client streams and logs its acks: after the last restart
//! every acknowledged transition is in the replay buffer once, every episode in the store once
//! with its right return (episodes span batches, so open episodes cross the crashes), the
//! counters never went backwards and the database passes its integrity check.
//!
//! Nothing here depends on where the kills land: every assertion holds for any kill point.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use uspc::worker;
use uspc_core::replay::ReplayBuffer;
use uspc_server::proto;
use uspc_store::Store;

use crate::common::*;
use crate::restart::serve;

/// Transitions per batch; episodes are 3 long, so most span two batches.
const ROWS: u64 = 5;
/// Batches the client delivers in all.
const BATCHES: u64 = 500;
/// Kills per run of the test (`USPC_CHAOS_KILLS` raises it, e.g. to 20 as a benchmark).
fn kills() -> usize {
    std::env::var("USPC_CHAOS_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
}
const EPISODE_LEN: u64 = 3;

/// Batch `i` of the client: transitions `i*ROWS ..`, transition `t` with reward `t`.
fn batch(i: u64) -> proto::TransitionBatch {
    let ts: Vec<u64> = (i * ROWS..(i + 1) * ROWS).collect();
    let obs = |t: &u64| (t % 10) as f32 / 10.0;
    proto::TransitionBatch {
        run: "chaos".into(),
        worker_id: "chaos-worker".into(),
        seq: i + 1,
        episode_id: ts.iter().map(|t| t / EPISODE_LEN).collect(),
        obs: ts.iter().map(obs).collect(),
        action: vec![0.1; ts.len()],
        reward: ts.iter().map(|&t| t as f32).collect(),
        costs: ts.iter().map(|t| (t % 5 == 0) as u8 as f32).collect(),
        next_obs: ts.iter().map(|t| obs(&(t + 1))).collect(),
        terminated: ts
            .iter()
            .map(|t| t % EPISODE_LEN == EPISODE_LEN - 1)
            .collect(),
        truncated: vec![false; ts.len()],
        ..Default::default()
    }
}

/// What the client logs: every ack, in order.
type AckLog = Arc<Mutex<Vec<proto::TransitionAck>>>;

/// Delivers every batch exactly as a worker does: one in flight, resent after any failure
/// (with its seq) until acknowledged, reconnecting to wherever `url` points now.
async fn feed(url: Arc<Mutex<String>>, log: AckLog) {
    let mut next = 0;
    while next < BATCHES {
        let target = url.lock().unwrap().clone();
        let Ok(mut c) = worker::connect(&target, None).await else {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        };
        let (tx, rx) = mpsc::channel(1);
        let Ok(resp) = c.stream_transitions(ReceiverStream::new(rx)).await else {
            continue;
        };
        let mut acks = resp.into_inner();
        while next < BATCHES {
            if tx.send(batch(next)).await.is_err() {
                break;
            }
            match acks.message().await {
                Ok(Some(ack)) => {
                    assert_eq!(ack.seq, next + 1, "acks answer the batch in flight");
                    log.lock().unwrap().push(ack);
                    next += 1;
                }
                _ => break,
            }
        }
    }
}

fn acked(log: &AckLog) -> usize {
    log.lock().unwrap().len()
}

/// Waits (bounded) until the client has `n` acks.
async fn until_acked(log: &AckLog, n: usize) {
    let t = Instant::now();
    while acked(log) < n {
        assert!(t.elapsed() < Duration::from_secs(120), "the client stalled");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// The run's counters as GetRun shows them (None while the server is unreachable).
async fn counters(url: &str) -> Option<(u64, u64, u64)> {
    let mut c = worker::connect(url, None).await.ok()?;
    let r = c
        .get_run(proto::RunRef {
            run: "chaos".into(),
        })
        .await
        .ok()?;
    let r = r.into_inner();
    Some((r.env_steps, r.updates, r.episodes))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_data_survives_kill_9_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let flags = ["--checkpoint-every", "40", "--checkpoint-secs", "1"];
    let mut server = serve(dir.path(), &flags);
    let cfg = SMALL.replace("steps = 600", "steps = 1000000");
    let mut c = worker::connect(&server.url, None).await.unwrap();
    c.create_run(create_req("chaos", "td3lag", &cfg))
        .await
        .unwrap();
    let url = Arc::new(Mutex::new(server.url.clone()));
    let log = AckLog::default();
    let feeder = tokio::spawn(feed(url.clone(), log.clone()));

    let seed: u64 = rand::rng().random();
    eprintln!("chaos seed {seed}");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut seen = (0, 0, 0);
    let n = kills();
    for kill in 0..n {
        let at = (kill + 1) * BATCHES as usize / (n + 2) + rng.random_range(0..10);
        until_acked(&log, at).await;
        tokio::time::sleep(Duration::from_millis(rng.random_range(0..40))).await;
        if let Some(now) = counters(&server.url).await {
            assert!(
                now.0 >= seen.0 && now.1 >= seen.1 && now.2 >= seen.2,
                "{now:?} < {seen:?}"
            );
            seen = now;
        }
        server.child.kill().unwrap();
        server.child.wait().unwrap();
        server = serve(dir.path(), &flags);
        let restored = counters(&server.url)
            .await
            .expect("restarted server answers");
        assert!(
            restored.0 >= seen.0 && restored.1 >= seen.1 && restored.2 >= seen.2,
            "kill {kill}: counters went back from {seen:?} to {restored:?}"
        );
        seen = restored;
        *url.lock().unwrap() = server.url.clone();
    }
    tokio::time::timeout(Duration::from_secs(120), feeder)
        .await
        .expect("the client finished")
        .unwrap();

    let dups = log.lock().unwrap().iter().filter(|a| a.duplicate).count();
    eprintln!("{n} kills, {dups} resends acknowledged as duplicates");
    check_acks(&log.lock().unwrap());
    let (env_steps, _, episodes) = counters(&server.url).await.unwrap();
    assert_eq!(
        env_steps,
        BATCHES * ROWS,
        "every acked transition counted once"
    );
    assert_eq!(episodes, BATCHES * ROWS / EPISODE_LEN);
    check_buffer(&server.url, dir.path()).await;
    check_episodes(dir.path()).await;
}

/// Each ack says exactly the steps applied so far: none lost, none doubled, never backwards.
fn check_acks(log: &[proto::TransitionAck]) {
    assert_eq!(log.len() as u64, BATCHES);
    for (i, a) in log.iter().enumerate() {
        assert_eq!(a.env_steps, (i as u64 + 1) * ROWS, "ack {i}: {a:?}");
    }
    assert!(log.windows(2).all(|w| w[1].updates >= w[0].updates));
}

/// The replay buffer holds every transition once: rewards are the transition numbers.
async fn check_buffer(url: &str, dir: &std::path::Path) {
    let mut c = worker::connect(url, None).await.unwrap();
    c.checkpoint(proto::RunRef {
        run: "chaos".into(),
    })
    .await
    .unwrap();
    let store = Store::open(dir.join("uspc.db")).await.unwrap();
    let row = store.get_run_by_name("chaos").await.unwrap();
    let ck = store.latest_checkpoint(row.id).await.unwrap().unwrap();
    let path = ck.meta.replay_path.expect("a replay file");
    let file = dir.join("data").join(path);
    let buffer = ReplayBuffer::from_safetensors(&std::fs::read(file).unwrap()).unwrap();
    let mut rewards: Vec<u64> = (0..buffer.len())
        .map(|i| buffer.get(i).unwrap().reward as u64)
        .collect();
    rewards.sort_unstable();
    let want: Vec<u64> = (0..BATCHES * ROWS).collect();
    assert_eq!(
        rewards, want,
        "each acknowledged transition stored exactly once"
    );
}

/// Every episode is stored once with its return, and the database is sound.
async fn check_episodes(dir: &std::path::Path) {
    let store = Store::open(dir.join("uspc.db")).await.unwrap();
    let ok: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(ok, "ok");
    let row = store.get_run_by_name("chaos").await.unwrap();
    let eps = store.episodes(row.id, u32::MAX, Some(false)).await.unwrap();
    assert_eq!(eps.len() as u64, BATCHES * ROWS / EPISODE_LEN);
    for e in &eps {
        let id: u64 = e.episode.episode_id.parse().unwrap();
        let first = id * EPISODE_LEN;
        let want: u64 = (first..first + EPISODE_LEN).sum();
        assert_eq!(e.episode.reward, want as f64, "episode {id}'s return");
        assert_eq!(e.episode.length, EPISODE_LEN);
    }
}
