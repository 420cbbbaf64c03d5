//! `FilterAction` and the worker's shield over real loopback gRPC and a real SQLite file.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::common::*;
use uspc::worker::{self, Client, ShieldMode, ShieldOptions, WorkerOptions};
use uspc_core::shield::{certified_limit, GUARD};
use uspc_server::proto;
use uspc_store::Store;

/// Trains the toy run "toy" to its 600-step budget with a worker under `shield`.
async fn train_toy(
    server: &uspc_server::server::RunningServer,
    c: &mut Client,
    shield: ShieldOptions,
) -> worker::WorkerReport {
    c.create_run(create_req("toy", "uspc-td3lag", SMALL))
        .await
        .unwrap();
    let opts = WorkerOptions {
        shield,
        ..shielded_worker(server)
    };
    let (_keep, cancel) = tokio::sync::watch::channel(false);
    let report = worker::run_worker(opts, cancel).await.unwrap();
    wait_run(c, "toy", |r| r.status == proto::RunStatus::Stopped as i32).await;
    report
}

fn shielded_worker(server: &uspc_server::server::RunningServer) -> WorkerOptions {
    WorkerOptions {
        server: format!("http://{}", server.grpc_addr),
        run: "toy".into(),
        env: "toy-1d".into(),
        algorithm: "uspc-td3lag".into(),
        config_toml: String::new(),
        preset: String::new(),
        seed: 3,
        num_envs: 4,
        steps: None,
        worker_id: "w0".into(),
        worker_index: 0,
        evaluate: true,
        token: None,
        tls_ca: None,
        shield: ShieldOptions {
            mode: ShieldMode::All,
            compare: true,
        },
    }
}

async fn score_one(c: &mut Client, s: f32, a: f32) -> proto::ConstraintScores {
    let r = c
        .score_action(proto::ScoreRequest {
            run: "toy".into(),
            obs: vec![s],
            actions: vec![a],
            actions_per_obs: 1,
        })
        .await
        .unwrap()
        .into_inner();
    r.constraints[0].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shielded_worker_records_its_interventions_per_episode() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let shield = shielded_worker(&server).shield;
    let report = train_toy(&server, &mut c, shield).await;
    assert_eq!(report.steps, 600);

    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let run = store.get_run_by_name("toy").await.unwrap();
    let train = store.episodes(run.id, 10_000, Some(false)).await.unwrap();
    assert_eq!(train.len(), 600);
    for e in &train {
        assert_eq!(
            e.episode.shield.steps, 1,
            "every training step was shielded: {e:?}"
        );
        assert!(e.episode.shield.modified <= 1 && e.episode.shield.distance >= 0.0);
        assert_eq!(
            e.episode.shield.distance > 0.0,
            e.episode.shield.modified == 1,
            "{e:?}"
        );
    }
    let eval = store.episodes(run.id, 10_000, Some(true)).await.unwrap();
    let shielded = eval.iter().filter(|e| e.episode.shield.shielded()).count();
    assert!(shielded > 0, "evaluation ran with the shield");
    assert_eq!(
        2 * shielded,
        eval.len(),
        "every compared evaluation episode also ran without the shield"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn filtered_actions_score_within_the_threshold_and_certified_proposals_stay() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    train_toy(&server, &mut c, ShieldOptions::default()).await;

    // Random observations and proposals, filtered in one call, then each row scored alone.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 64;
    let obs: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let props: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    for margin in [0.0f32, 0.05, 1e6] {
        let f = c
            .filter_action(proto::FilterRequest {
                run: "toy".into(),
                obs: obs.clone(),
                actions: props.clone(),
                margin,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((f.actions.len(), f.certified.len()), (n, n));
        if margin > 1e5 {
            // Nothing clears a margin this large, whatever the networks learned.
            assert!(f.certified.iter().all(|c| !c), "margin {margin}");
        }
        assert_eq!(f.constraints[0].surrogate, proto::Surrogate::Ssn as i32);
        for i in 0..n {
            let (s, a, p) = (obs[i], f.actions[i], props[i]);
            assert!((-1.0..=1.0).contains(&a), "row {i}: {a} left the box");
            assert!((f.distance[i] - (a - p).abs()).abs() < 1e-6, "row {i}");
            assert_eq!(f.modified[i], a != p, "row {i}");
            let at = score_one(&mut c, s, a).await;
            let (h, v) = (at.threshold, at.ssn[0]);
            assert!(
                (v - f.constraints[0].ssn[i]).abs() < 1e-5,
                "row {i}: S as ScoreAction's"
            );
            if f.certified[i] {
                assert!(
                    v <= h - margin,
                    "row {i}: certified at S {v} > {h} - {margin}"
                );
            }
            // Clear of the guard band, every certifiable proposal stays as it is.
            let clear = certified_limit(h, margin) - GUARD * (1.0 + h.abs());
            let before = score_one(&mut c, s, p).await;
            if before.ssn[0] <= clear {
                assert!(
                    !f.modified[i] && f.certified[i],
                    "row {i}: a certified proposal moved"
                );
            }
        }
    }
    server.shutdown().await.unwrap();
}
