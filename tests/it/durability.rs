//! What the transition log and checkpoint retention keep on disk: old checkpoints deleted and
//! their space returned, the log cut at each checkpoint, no checkpoint at a shutdown that has
//! nothing new, and a resend after a restart acknowledged without being applied again.

use uspc_server::proto;
use uspc_store::Retention;

use crate::common::*;
use crate::restart::serve;

fn wal_bytes(dir: &std::path::Path) -> u64 {
    let wal = dir.join("data").join("run-1").join("wal");
    std::fs::read_dir(wal)
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_keeps_the_newest_checkpoints_and_returns_their_space() {
    let mut app = TestApp::spawn_with(|o| {
        o.retention = Retention {
            keep: 2,
            milestone_every: 0,
        };
    })
    .await;
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    app.create("r", "td3lag", &cfg).await;
    for round in 0..5u64 {
        let batches = (0..20).map(|i| toy_batch("r", "w", round * 100 + i, 0.5, 0.1));
        app.send(batches.collect()).await.unwrap();
        assert!(wal_bytes(app.dir.path()) > 8, "round {round}: logged");
        app.client
            .checkpoint(proto::RunRef { run: "r".into() })
            .await
            .unwrap();
        assert_eq!(
            wal_bytes(app.dir.path()),
            8,
            "round {round}: the checkpoint holds the log's records; one empty segment is left"
        );
    }
    let store = app.store().await;
    let row = store.get_run_by_name("r").await.unwrap();
    let kept = store.list_checkpoints(row.id).await.unwrap();
    assert_eq!(kept.len(), 2, "{kept:?}");
    assert_eq!(kept[1].env_step, 100);
    let replays = std::fs::read_dir(app.dir.path().join("data").join("run-1"))
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name();
            name.to_string_lossy().starts_with("replay-")
        })
        .count();
    assert_eq!(replays, 2, "replay files of deleted checkpoints are gone");
    let free: i64 = sqlx::query_scalar("PRAGMA freelist_count")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(
        free, 0,
        "deleted checkpoints' pages went back to the file system"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shutdown_with_nothing_new_writes_no_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("s", "td3lag", &cfg)).await.unwrap();
    let batches = (0..30).map(|i| toy_batch("s", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches).await.unwrap();
    server.shutdown().await.unwrap();
    let count = || async {
        let store = uspc_store::Store::open(dir.path().join("uspc.db"))
            .await
            .unwrap();
        let id = store.get_run_by_name("s").await.unwrap().id;
        store.list_checkpoints(id).await.unwrap().len()
    };
    let first = count().await;
    assert_eq!(first, 1, "the shutdown kept what had arrived");
    // Restarted and shut down again without a batch or an update in between.
    let server = start(dir.path()).await;
    server.shutdown().await.unwrap();
    assert_eq!(count().await, first, "nothing new, no checkpoint");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resend_after_kill_9_is_acknowledged_without_being_applied() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let flags = ["--checkpoint-every", "0", "--checkpoint-secs", "0"];
    let mut first = serve(dir.path(), &flags);
    let mut c = uspc::worker::connect(&first.url, None).await.unwrap();
    c.create_run(create_req("d", "td3lag", &cfg)).await.unwrap();
    let batches: Vec<_> = (0..10).map(|i| toy_batch("d", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches.clone()).await.unwrap();
    // No checkpoint was ever taken: what comes back after the kill comes from the log.
    first.child.kill().unwrap();
    first.child.wait().unwrap();
    let second = serve(dir.path(), &flags);
    let mut c = uspc::worker::connect(&second.url, None).await.unwrap();
    let run = get_run(&mut c, "d").await;
    assert_eq!((run.env_steps, run.episodes, run.replay_size), (10, 10, 10));
    let acks = send_all(&mut c, batches[5..].to_vec()).await.unwrap();
    assert!(
        acks.iter().all(|a| a.duplicate && a.accepted == 0),
        "{acks:?}"
    );
    let run = get_run(&mut c, "d").await;
    assert_eq!((run.env_steps, run.episodes), (10, 10));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn remote_ingest_bench_counts_every_transition_and_stops_its_run() {
    let mut app = TestApp::spawn().await;
    let mut s = uspc::bench::BenchSettings::small();
    s.hidden = vec![16, 16];
    (s.ingest_batch, s.ingest_total, s.seconds) = (500, 3000, 0.1);
    let url = format!("http://{}", app.server.grpc_addr);
    let r = uspc::bench::ingest::remote(&url, &s).await.unwrap();
    let run = app
        .client
        .get_run(proto::RunRef { run: r.run.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(run.status, proto::RunStatus::Stopped as i32, "{run:?}");
    let acked = 3000 + 1000 * r.ack_1k.calls as u64;
    assert_eq!(run.env_steps, acked, "every acknowledged transition, once");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_of_a_finished_run_loaded_for_queries_keeps_its_final_buffer() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req(
        "f",
        "td3lag",
        &SMALL.replace("steps = 600", "steps = 40"),
    ))
    .await
    .unwrap();
    let batches = (0..40).map(|i| toy_batch("f", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches).await.unwrap();
    wait_run(&mut c, "f", |r| {
        r.status == proto::RunStatus::Stopped as i32
    })
    .await;
    server.shutdown().await.unwrap();

    // After a restart the finished run is loaded on first use, with a one-slot stand-in for
    // its buffer; Checkpoint and StopRun must not write that over the final one.
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.act(proto::ActRequest {
        run: "f".into(),
        obs: vec![0.5],
        explore: false,
    })
    .await
    .unwrap();
    let store = uspc_store::Store::open(dir.path().join("uspc.db"))
        .await
        .unwrap();
    let id = store.get_run_by_name("f").await.unwrap().id;
    let before = store.latest_checkpoint(id).await.unwrap().unwrap().meta;
    let ck = c
        .checkpoint(proto::RunRef { run: "f".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ck.id, before.id, "the final checkpoint stands");
    c.stop_run(proto::RunRef { run: "f".into() }).await.unwrap();
    let after = store.latest_checkpoint(id).await.unwrap().unwrap().meta;
    assert_eq!(after.id, before.id);
    let path = after.replay_path.expect("a replay file");
    let file = dir.path().join("data").join(path);
    let buffer = uspc_core::ReplayBuffer::from_safetensors(&std::fs::read(file).unwrap()).unwrap();
    assert_eq!(buffer.len(), 40, "the final buffer");
    server.shutdown().await.unwrap();
}

/// An episode's batch is applied and logged before its SQLite write starts; a checkpoint in
/// that gap cuts the log record, so the checkpoint must store the episode itself. Here the
/// write never comes (as after a crash): the episode is still there after a restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_a_checkpoint_catches_before_its_store_write_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("g", "td3lag", &cfg)).await.unwrap();
    send_all(&mut c, vec![toy_batch("g", "w", 0, 0.5, 0.1)])
        .await
        .unwrap();
    // What ingest does up to the store write, and no further.
    let run = server.registry().require_loaded("g").await.unwrap();
    let caught = toy_batch("g", "w", 1, 0.5, 0.1);
    let applied = uspc_server::service::ingest::apply(&run.shared, &caught).unwrap();
    assert_eq!(applied.finished.len(), 1);
    c.checkpoint(proto::RunRef { run: "g".into() })
        .await
        .unwrap();
    drop(run);
    server.shutdown().await.unwrap();

    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let after = get_run(&mut c, "g").await;
    assert_eq!((after.env_steps, after.episodes), (2, 2), "{after:?}");
    let store = server.registry().store().clone();
    let id = store.get_run_by_name("g").await.unwrap().id;
    assert_eq!(store.episodes(id, 10, None).await.unwrap().len(), 2);
    let acks = send_all(&mut c, vec![caught]).await.unwrap();
    assert!(acks[0].duplicate, "the batch is held: {acks:?}");
    server.shutdown().await.unwrap();
}

/// The log fails to take a batch after its state was applied (a full disk): the batch is not
/// acked, its resend is refused rather than acked as a duplicate of data not on disk, and the
/// run is failed in the store too, so a restart does not resume it without the batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_the_log_could_not_take_is_never_acked_and_fails_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("f", "td3lag", &cfg)).await.unwrap();
    let batches: Vec<_> = (0..6).map(|i| toy_batch("f", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches[..5].to_vec()).await.unwrap();
    let run = server.registry().require_loaded("f").await.unwrap();
    run.shared.wal.fail_next_append();
    let e = send_all(&mut c, vec![batches[5].clone()])
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal, "{e:?}");
    let e = send_all(&mut c, vec![batches[5].clone()])
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("has failed"), "{}", e.message());
    let e = send_all(&mut c, vec![batches[4].clone()])
        .await
        .unwrap_err();
    assert_eq!(
        e.code(),
        tonic::Code::FailedPrecondition,
        "an older resend too"
    );
    let r = get_run(&mut c, "f").await;
    assert_eq!(r.status, proto::RunStatus::Failed as i32);
    let row = server
        .registry()
        .store()
        .get_run_by_name("f")
        .await
        .unwrap();
    assert_eq!(
        row.status.as_str(),
        "failed",
        "recorded, not only in memory"
    );
    drop(run);
    server.shutdown().await.unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let r = get_run(&mut c, "f").await;
    assert_eq!(
        (r.status, r.loaded),
        (proto::RunStatus::Failed as i32, false)
    );
    server.shutdown().await.unwrap();
}
