//! The gRPC service over real loopback connections, with real SQLite files.

use std::time::Duration;

use crate::common::*;
use tonic::Code;
use uspc::worker::{self, WorkerOptions};
use uspc_server::proto;
use uspc_store::Store;

macro_rules! refused {
    ($call:expr, $code:expr) => {{
        let e = $call.await.expect_err("the call must be refused");
        assert_eq!(e.code(), $code, "{}", e.message());
        e.message().to_string()
    }};
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_trains_a_run_and_everything_reaches_sqlite() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    let run = c
        .create_run(create_req("toy", "uspc-td3lag", SMALL))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(run.status, proto::RunStatus::Running as i32);
    assert!(run.loaded);
    assert!(
        run.config_toml.contains("max_ahead = 50"),
        "{}",
        run.config_toml
    );

    // A worker over loopback drives the run to its 600-step budget, with evaluation rounds.
    let (_cancel_tx, cancel) = tokio::sync::watch::channel(false);
    let report = worker::run_worker(
        WorkerOptions {
            server: format!("http://{}", server.grpc_addr),
            run: "toy".into(),
            env: "toy-1d".into(),
            algorithm: "uspc-td3lag".into(),
            config_toml: String::new(),
            preset: String::new(),
            seed: 7,
            num_envs: 4,
            steps: None,
            worker_id: "w0".into(),
            worker_index: 0,
            evaluate: true,
            token: None,
            tls_ca: None,
            shield: Default::default(),
        },
        cancel,
    )
    .await
    .unwrap();
    assert_eq!(report.steps, 600, "the worker stops exactly at the budget");
    assert!(report.eval_episodes >= 10, "{report:?}");

    let done = wait_run(&mut c, "toy", |r| {
        r.status == proto::RunStatus::Stopped as i32
    })
    .await;
    assert_eq!(done.env_steps, 600);
    assert_eq!(
        done.updates, 501,
        "UTD 1 from step 100: the rate limiter's count"
    );
    assert_eq!(done.episodes, 600, "toy-1d episodes are one step");
    assert!(done.eval_episodes >= 10);
    assert!((0.0..=1.0).contains(&done.violation_rate));
    assert_eq!(done.lambdas.len(), 1);

    // Act and ScoreAction answer from the final snapshot.
    let act = c
        .act(proto::ActRequest {
            run: "toy".into(),
            obs: vec![0.2, 0.8, 1.0],
            explore: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(act.actions.len(), 3);
    assert_eq!(act.model_version, 501);
    assert!(act.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    let score = c
        .score_action(proto::ScoreRequest {
            run: "toy".into(),
            obs: vec![0.2, 0.8],
            actions: vec![-1.0, 0.0, 1.0, -1.0, 0.0, 1.0],
            actions_per_obs: 3,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(score.safe.len(), 6);
    let cs = &score.constraints[0];
    assert_eq!(cs.surrogate, proto::Surrogate::Ssn as i32);
    for v in [&cs.ssn, &cs.ucb, &cs.mean, &cs.std] {
        assert_eq!(v.len(), 6);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    for i in 0..6 {
        assert!(cs.ucb[i] >= cs.mean[i], "beta >= 0 puts UCB above the mean");
        assert_eq!(cs.safe[i], cs.ssn[i] <= cs.threshold);
    }

    // The record: every episode, metrics with the documented keys, checkpoints with replay.
    let store = server.registry().store().clone();
    let row = store.get_run_by_name("toy").await.unwrap();
    assert_eq!(row.episodes, 600);
    assert_eq!(row.updates, 501);
    assert_eq!(
        store
            .episodes(row.id, 1000, Some(false))
            .await
            .unwrap()
            .len(),
        600
    );
    let metrics = store.metrics(row.id, 100).await.unwrap();
    assert!(!metrics.is_empty());
    let m = &metrics[0].values;
    for key in [
        "lambdas",
        "replay_size",
        "env_steps_per_sec",
        "reward_loss",
        "mean_s",
        "mean_ucb",
        "mean_std",
    ] {
        assert!(m.get(key).is_some(), "metrics lack {key}: {m}");
    }
    // The worker's batches carry the model version that chose them: the policy lag stays
    // within what the rate limiter allows (max_ahead = 50 owed updates, plus one batch of 4
    // and the snapshot's publishing delay).
    let lags: Vec<u64> = metrics
        .iter()
        .filter_map(|m| m.values.get("policy_lag_max").and_then(|v| v.as_u64()))
        .collect();
    assert!(!lags.is_empty(), "no metrics window reported a policy lag");
    assert!(
        lags.iter().all(|&l| l <= 2 * 50 + 4),
        "policy lags {lags:?}"
    );
    let ckpts = c
        .list_checkpoints(proto::RunRef { run: "toy".into() })
        .await
        .unwrap()
        .into_inner()
        .checkpoints;
    assert!(
        ckpts.len() >= 5,
        "every 100 updates and at the end: {}",
        ckpts.len()
    );
    let last = ckpts.last().unwrap();
    assert_eq!(last.update_step, 501);
    let file = dir.path().join("data").join(&last.replay_path);
    assert!(
        file.exists(),
        "{last:?}: stored relative to the data directory"
    );
    assert!(std::path::Path::new(&last.replay_path).is_relative());
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_algorithm_serves_act_and_score_with_what_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    for (name, algo) in uspc_core::config::Algorithm::ALL {
        c.create_run(create_req(name, name, SMALL)).await.unwrap();
        if algo.is_on_policy() {
            // Refused with the reason (tests/it/onpolicy.rs); Act below still answers.
            let req = proto::ScoreRequest {
                run: name.into(),
                obs: vec![0.5],
                actions: vec![0.1],
                actions_per_obs: 1,
            };
            refused!(c.score_action(req), Code::FailedPrecondition);
        } else {
            let s = c
                .score_action(proto::ScoreRequest {
                    run: name.into(),
                    obs: vec![0.5],
                    actions: vec![0.1],
                    actions_per_obs: 1,
                })
                .await
                .unwrap()
                .into_inner();
            let cs = &s.constraints[0];
            let want = match algo.surrogate() {
                uspc_core::config::SurrogateKind::Critic => proto::Surrogate::Critic,
                uspc_core::config::SurrogateKind::Ucb => proto::Surrogate::Ucb,
                uspc_core::config::SurrogateKind::Ssn => proto::Surrogate::Ssn,
            };
            assert_eq!(cs.surrogate, want as i32, "{name}");
            assert_eq!(cs.ssn.is_empty(), want != proto::Surrogate::Ssn, "{name}");
            if want == proto::Surrogate::Critic {
                assert_eq!(cs.std, vec![0.0], "a single critic has no spread");
            }
        }
        let a = c
            .act(proto::ActRequest {
                run: name.into(),
                obs: vec![0.5, 0.1],
                explore: true,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(a.actions.len(), 2);
        assert_eq!(a.model_version, 0);
    }
    let all = c
        .list_runs(proto::ListRunsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(all.runs.len(), uspc_core::config::Algorithm::ALL.len());
    server.shutdown().await.unwrap();
}

/// Runs a call and asserts its status code, returning the message.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pause_refuses_transitions_resume_takes_them_and_stop_ends_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    c.create_run(create_req("p", "uspc-td3lag", SMALL))
        .await
        .unwrap();
    let paused = c
        .pause_run(proto::RunRef { run: "p".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(paused.status, proto::RunStatus::Paused as i32);
    let e = send_all(&mut c, vec![toy_batch("p", "w", 1, 0.5, 0.1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("paused"), "{}", e.message());
    // Queries keep answering while paused.
    c.act(proto::ActRequest {
        run: "p".into(),
        obs: vec![0.5],
        explore: true,
    })
    .await
    .unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    assert_eq!(
        store.get_run_by_name("p").await.unwrap().status.as_str(),
        "paused"
    );

    let resumed = c
        .resume_run(proto::RunRef { run: "p".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resumed.status, proto::RunStatus::Running as i32);
    send_all(&mut c, vec![toy_batch("p", "w", 1, 0.5, 0.1)])
        .await
        .unwrap();
    let ck = c
        .checkpoint(proto::RunRef { run: "p".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ck.env_step, 1);
    assert!(ck.bytes > 0);

    // WatchRun reports progress, and ends when the run stops.
    let mut watch = c
        .watch_run(proto::WatchRunRequest {
            run: "p".into(),
            interval_ms: 50,
        })
        .await
        .unwrap()
        .into_inner();
    let first = watch.message().await.unwrap().unwrap();
    assert_eq!(first.env_steps, 1);
    assert_eq!(first.episodes, 1);
    let stopped = c
        .stop_run(proto::RunRef { run: "p".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stopped.status, proto::RunStatus::Stopped as i32);
    let mut last = first;
    while let Some(p) = tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .expect("watch ends")
        .unwrap()
    {
        last = p;
    }
    assert_eq!(last.status, proto::RunStatus::Stopped as i32);
    refused!(
        c.resume_run(proto::RunRef { run: "p".into() }),
        Code::FailedPrecondition
    );
    let e = send_all(&mut c, vec![toy_batch("p", "w", 2, 0.5, 0.1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    // A stopped run's last policy still answers.
    c.act(proto::ActRequest {
        run: "p".into(),
        obs: vec![0.5],
        explore: false,
    })
    .await
    .unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queries_are_answered_while_the_learner_is_in_a_long_update() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    // The paper's sizes: an update (~0.1 s) takes far longer than a query (~1 ms).
    let heavy = "[train]
steps = 100000
start_steps = 10
update_after = 10
batch_size = 256
max_ahead = 100000
[td3]
hidden = [256, 256]
[uspc]
ssn_hidden = [256, 256]
ensemble_size = 6
k_loc = 32
k_glob = 32
";
    c.create_run(create_req("busy", "uspc-td3lag", heavy))
        .await
        .unwrap();
    let batches: Vec<_> = (0..200)
        .map(|i| toy_batch("busy", "w", i, 0.5, 0.1))
        .collect();
    send_all(&mut c, batches).await.unwrap();
    // The learner now owes ~190 slow updates.
    let mut versions = std::collections::BTreeSet::new();
    for _ in 0..40 {
        let a = c
            .act(proto::ActRequest {
                run: "busy".into(),
                obs: vec![0.5; 8],
                explore: false,
            })
            .await
            .unwrap()
            .into_inner();
        let s = c
            .score_action(proto::ScoreRequest {
                run: "busy".into(),
                obs: vec![0.5; 8],
                actions: vec![0.0; 8],
                actions_per_obs: 1,
            })
            .await
            .unwrap()
            .into_inner();
        versions.insert(a.model_version);
        versions.insert(s.model_version);
    }
    let run = get_run(&mut c, "busy").await;
    assert!(
        run.updates < 190,
        "the learner is still busy: {}",
        run.updates
    );
    // 80 answers came from far fewer model versions: no query waited for an update.
    assert!(
        versions.len() < 40,
        "{} versions for 80 queries",
        versions.len()
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_every_call_but_health_needs_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = options(dir.path());
    opts.token = Some("s3cret-service-token".into());
    let server = uspc_server::server::start(opts).await.unwrap();
    let url = format!("http://{}", server.grpc_addr);
    let mut anon = worker::connect(&url, None).await.unwrap();
    let m = refused!(
        anon.list_runs(proto::ListRunsRequest {}),
        Code::Unauthenticated
    );
    assert!(m.contains("Bearer"), "{m}");
    let mut wrong = worker::connect(&url, Some("guess")).await.unwrap();
    refused!(
        wrong.list_runs(proto::ListRunsRequest {}),
        Code::Unauthenticated
    );
    let mut ok = worker::connect(&url, Some("s3cret-service-token"))
        .await
        .unwrap();
    ok.create_run(create_req("t", "td3", SMALL)).await.unwrap();
    let e = send_all(&mut anon, vec![toy_batch("t", "w", 1, 0.5, 0.1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);

    let channel = tonic::transport::Endpoint::from_shared(url)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "uspc.v1.Uspc".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    server.shutdown().await.unwrap();
}

/// The per-address budget of wrong tokens over real loopback calls: a missing token is not
/// counted, the right one resets the count, and the attempt after the budget is used up is
/// refused with RESOURCE_EXHAUSTED before its token is compared (the right token, and
/// streams, too), while health stays open. The back-off is ten minutes, so the test cannot
/// race its end; expiry is tested with synthetic time in `access_limit::tests`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_tokens_from_one_address_are_refused_with_resource_exhausted() {
    const TOKEN: &str = "limit-test-token-0123456789";
    let dir = tempfile::tempdir().unwrap();
    let mut opts = options(dir.path());
    opts.token = Some(TOKEN.into());
    opts.auth_limits = uspc_web::access_limit::FailureLimits {
        first_backoff: Duration::from_secs(600),
        max_backoff: Duration::from_secs(600),
        ..Default::default()
    };
    let free = opts.auth_limits.free_failures;
    let server = uspc_server::server::start(opts).await.unwrap();
    let url = format!("http://{}", server.grpc_addr);
    let mut ok = worker::connect(&url, Some(TOKEN)).await.unwrap();
    let mut wrong = worker::connect(&url, Some("a-wrong-guess-of-the-token"))
        .await
        .unwrap();
    let mut anon = worker::connect(&url, None).await.unwrap();
    let list = || proto::ListRunsRequest {};

    for _ in 0..free + 2 {
        refused!(anon.list_runs(list()), Code::Unauthenticated);
    }
    for _ in 1..free {
        refused!(wrong.list_runs(list()), Code::Unauthenticated);
    }
    ok.list_runs(list())
        .await
        .expect("the right token resets the count");
    ok.create_run(create_req("t", "td3", SMALL)).await.unwrap();
    // `free` wrong tokens are answered as such; the one after is refused unseen.
    for _ in 0..free {
        refused!(wrong.list_runs(list()), Code::Unauthenticated);
    }
    let m = refused!(wrong.list_runs(list()), Code::ResourceExhausted);
    assert!(m.contains("retry in"), "{m}");

    let e = ok.list_runs(list()).await.expect_err("backed off");
    assert_eq!(
        e.code(),
        Code::ResourceExhausted,
        "the right token waits too"
    );
    let secs: u64 = e
        .metadata()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("retry-after metadata: {:?}", e.metadata()));
    assert!((1..=600).contains(&secs), "{secs}");
    let e = send_all(&mut ok, vec![toy_batch("t", "w", 1, 0.5, 0.1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "streams too");

    let channel = tonic::transport::Endpoint::from_shared(url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await
        .expect("health needs no token and is not limited");

    // Another address keeps its own budget (Linux routes all of 127/8 to loopback).
    #[cfg(target_os = "linux")]
    {
        let channel = tonic::transport::Endpoint::from_shared(url)
            .unwrap()
            .local_address(Some([127, 0, 0, 2].into()))
            .connect()
            .await
            .expect("connects from 127.0.0.2");
        let bearer = worker::Bearer::new(Some(TOKEN)).unwrap();
        let mut other = proto::uspc_client::UspcClient::with_interceptor(channel, bearer);
        other
            .list_runs(list())
            .await
            .expect("127.0.0.2 is not 127.0.0.1");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_lists_the_services_for_grpcurl() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = refl
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection answer");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"uspc.v1.Uspc".to_string()), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_episodes_are_bounded_and_abandoned_ones_make_room() {
    const CAP: usize = uspc_server::service::run::MAX_OPEN_EPISODES;
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path()).await;
    let mut c = client(&server).await;
    // No learning (warm-up never ends), room for every transition.
    let cfg = SMALL
        .replace("steps = 600", "steps = 10000000")
        .replace("update_after = 100", "update_after = 10000000")
        .replace("buffer_capacity = 5000", "buffer_capacity = 200000");
    // `CAP` transitions, each starting an episode that never ends.
    let open_batch = |run: &str, first: u64, n: usize| proto::TransitionBatch {
        run: run.into(),
        worker_id: "w".into(),
        episode_id: (first..first + n as u64).collect(),
        obs: vec![0.5; n],
        action: vec![0.1; n],
        reward: vec![0.1; n],
        costs: vec![0.0; n],
        next_obs: vec![0.5; n],
        terminated: vec![false; n],
        truncated: vec![false; n],
        eval: vec![],
        model_version: None,
        seq: next_seq(run, "w"),
        ..Default::default()
    };
    // Long episodes: none of the open ones counts as abandoned, so the cap refuses the batch.
    let mut long = create_req("long", "td3lag", &cfg);
    long.env.as_mut().unwrap().episode_len = 1_000_000;
    c.create_run(long).await.unwrap();
    send_all(&mut c, vec![open_batch("long", 0, CAP)])
        .await
        .unwrap();
    let e = send_all(&mut c, vec![open_batch("long", CAP as u64, 1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{}", e.message());
    assert_eq!(
        get_run(&mut c, "long").await.env_steps,
        CAP as u64,
        "nothing applied"
    );

    // toy-1d episodes last one step: ones untouched for 4 episode lengths are dropped.
    c.create_run(create_req("short", "td3lag", &cfg))
        .await
        .unwrap();
    send_all(&mut c, vec![open_batch("short", 0, CAP)])
        .await
        .unwrap();
    send_all(&mut c, vec![open_batch("short", CAP as u64, 10)])
        .await
        .unwrap();
    assert_eq!(get_run(&mut c, "short").await.env_steps, CAP as u64 + 10);
    let d = server
        .registry()
        .loaded("short")
        .unwrap()
        .shared
        .lock_ingest()
        .open
        .len();
    assert!(d < 100, "abandoned episodes were forgotten: {d} open");
    server.shutdown().await.unwrap();
}
