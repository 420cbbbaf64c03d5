//! On-policy runs through the service over loopback: an epoch learns only from transitions its
//! own policy version acted, everything else is counted as stale; safety queries are refused;
//! a worker drives CPO to its budget.

use crate::common::*;
use tonic::Code;
use uspc::worker::{self, WorkerOptions};
use uspc_server::proto;

/// 50-transition epochs, tiny networks: an update takes milliseconds.
const EPOCHS: &str = "[train]
steps = 400
eval_every = 0
[onpolicy]
steps_per_epoch = 50
update_iters = 2
batch_size = 16
hidden = [16, 16]
";

fn acted_by(mut b: proto::TransitionBatch, version: Option<u64>) -> proto::TransitionBatch {
    b.model_version = version;
    b
}

/// `n` one-step episodes acted by `version`, each on its own batch.
fn batches(run: &str, n: usize, version: Option<u64>, reward: f32) -> Vec<proto::TransitionBatch> {
    (0..n)
        .map(|i| {
            let mut b = acted_by(
                toy_batch(
                    run,
                    "w",
                    1_000 + next_seq(run, "episode ids"),
                    0.5,
                    0.1 * (i % 5) as f32,
                ),
                version,
            );
            b.reward = vec![reward];
            b
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_epoch_learns_only_from_transitions_its_version_acted() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("ppo", "ppo-lag", EPOCHS))
        .await
        .unwrap();

    // Another version's transitions are counted, kept out of the epoch, and fill nothing.
    let stale = batches("ppo", 60, Some(7), 999.0);
    send_all(&mut c, stale).await.unwrap();
    let r = get_run(&mut c, "ppo").await;
    assert_eq!(
        (r.stale_transitions, r.replay_size, r.updates),
        (60, 0, 0),
        "{r:?}"
    );
    assert_eq!(
        r.env_steps, 60,
        "stale steps still count as the environment's"
    );

    // A batch that does not say which version acted it is refused and changes nothing.
    // (Its own worker: a refused batch leaves its seq unused.)
    let unversioned = acted_by(toy_batch("ppo", "unversioned", 5_000, 0.5, 0.1), None);
    let e = send_all(&mut c, vec![unversioned]).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
    assert_eq!(get_run(&mut c, "ppo").await.env_steps, 60);

    // 49 of version 0's: the epoch is not complete, so no update can have run.
    send_all(&mut c, batches("ppo", 49, Some(0), 1.0))
        .await
        .unwrap();
    let r = get_run(&mut c, "ppo").await;
    assert_eq!((r.replay_size, r.updates), (49, 0), "{r:?}");

    // The 50th completes it: one update, the epoch emptied, version 1 acts.
    send_all(&mut c, batches("ppo", 1, Some(0), 1.0))
        .await
        .unwrap();
    let r = wait_run(&mut c, "ppo", |r| r.updates == 1).await;
    assert_eq!((r.replay_size, r.stale_transitions), (0, 60), "{r:?}");
    let a = c
        .act(proto::ActRequest {
            run: "ppo".into(),
            obs: vec![0.5],
            explore: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.model_version, 1);
    assert!((-1.0..=1.0).contains(&a.actions[0]));

    // Version 0 is now another version.
    send_all(&mut c, batches("ppo", 3, Some(0), 1.0))
        .await
        .unwrap();
    let r = get_run(&mut c, "ppo").await;
    assert_eq!((r.stale_transitions, r.replay_size), (63, 0), "{r:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn safety_queries_on_an_on_policy_run_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    for algo in ["ppo", "ppo-lag", "cppo-pid", "cpo"] {
        c.create_run(create_req(algo, algo, EPOCHS)).await.unwrap();
        let e = c
            .score_action(proto::ScoreRequest {
                run: algo.into(),
                obs: vec![0.5],
                actions: vec![0.1],
                actions_per_obs: 1,
            })
            .await
            .unwrap_err();
        assert_eq!(
            e.code(),
            Code::FailedPrecondition,
            "{algo}: {}",
            e.message()
        );
        assert!(e.message().contains("V_c(s)"), "{algo}: {}", e.message());
        let e = c
            .filter_action(proto::FilterRequest {
                run: algo.into(),
                obs: vec![0.5],
                actions: vec![0.1],
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(
            e.code(),
            Code::FailedPrecondition,
            "{algo}: {}",
            e.message()
        );
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_trains_cpo_to_its_budget_epoch_by_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("cpo", "cpo", EPOCHS))
        .await
        .unwrap();
    let (_cancel_tx, cancel) = tokio::sync::watch::channel(false);
    let report = worker::run_worker(
        WorkerOptions {
            server: format!("http://{}", server.grpc_addr),
            run: "cpo".into(),
            env: "toy-1d".into(),
            algorithm: "cpo".into(),
            config_toml: String::new(),
            preset: String::new(),
            seed: 3,
            num_envs: 2,
            steps: None,
            worker_id: "w0".into(),
            worker_index: 0,
            evaluate: false,
            token: None,
            tls_ca: None,
            shield: Default::default(),
        },
        cancel,
    )
    .await
    .unwrap();
    assert_eq!(report.steps, 400);
    let done = wait_run(&mut c, "cpo", |r| {
        r.status == proto::RunStatus::Stopped as i32
    })
    .await;
    assert_eq!(done.env_steps, 400);
    assert_eq!(done.episodes, 400, "toy-1d episodes are one step");
    // Each version's epoch is 50 of its own transitions; the rest were acted by a version
    // that was replaced before they arrived.
    let fresh = 400 - done.stale_transitions;
    assert!(done.updates >= 1, "{done:?}");
    assert!(
        50 * done.updates <= fresh,
        "every epoch had 50 of its own: {done:?}"
    );
    server.shutdown().await.unwrap();
}

/// Acts once in explore mode and returns the answering version.
async fn version_acting(c: &mut worker::Client, run: &str) -> u64 {
    c.act(proto::ActRequest {
        run: run.into(),
        obs: vec![0.5],
        explore: true,
    })
    .await
    .unwrap()
    .into_inner()
    .model_version
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_keeps_the_epoch_unless_versions_were_lost() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("ppo", "ppo-lag", EPOCHS))
        .await
        .unwrap();
    send_all(&mut c, batches("ppo", 30, Some(0), 1.0))
        .await
        .unwrap();
    server.shutdown().await.unwrap();

    // A clean restart: the checkpoint holds the epoch, and version 0 is still the policy.
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let r = get_run(&mut c, "ppo").await;
    assert_eq!(
        (r.replay_size, r.updates, r.stale_transitions),
        (30, 0, 0),
        "{r:?}"
    );
    assert_eq!(version_acting(&mut c, "ppo").await, 0);
    send_all(&mut c, batches("ppo", 20, Some(0), 1.0))
        .await
        .unwrap();
    let r = wait_run(&mut c, "ppo", |r| r.updates == 1).await;
    send_all(&mut c, batches("ppo", 10, Some(1), 1.0))
        .await
        .unwrap();
    let (env_steps, stale) = (r.env_steps + 10, r.stale_transitions);
    server.shutdown().await.unwrap();

    // As if a crash had lost versions 2 and 3 after the checkpoint (the store records each
    // version before it is published): neither number may come back, and the epoch collected
    // for version 1 is counted as stale.
    let store = uspc_store::Store::open(dir.path().join("uspc.db"))
        .await
        .unwrap();
    let row = store.get_run_by_name("ppo").await.unwrap();
    store.update_counters(row.id, env_steps, 3).await.unwrap();
    store.close().await;
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let r = get_run(&mut c, "ppo").await;
    assert_eq!(r.updates, 4, "{r:?}");
    assert_eq!(
        (r.replay_size, r.stale_transitions),
        (0, stale + 10),
        "{r:?}"
    );
    assert_eq!(version_acting(&mut c, "ppo").await, 4);
    send_all(&mut c, batches("ppo", 5, Some(1), 1.0))
        .await
        .unwrap();
    let r = get_run(&mut c, "ppo").await;
    assert_eq!(
        (r.replay_size, r.stale_transitions),
        (0, stale + 15),
        "{r:?}"
    );
    send_all(&mut c, batches("ppo", 5, Some(4), 1.0))
        .await
        .unwrap();
    assert_eq!(get_run(&mut c, "ppo").await.replay_size, 5);
    server.shutdown().await.unwrap();
}
