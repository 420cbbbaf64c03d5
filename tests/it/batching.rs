//! Cross-worker batching over real gRPC: many clients at once against a server that gathers
//! their calls, each answer compared with the same call to a server that answers every call
//! alone (same run, same seed, so the same weights).

use tokio::task::JoinSet;
use uspc_server::proto;
use uspc_server::service::batching::Batching;

use crate::common::{client, create_req, options, SMALL};

async fn server(dir: &std::path::Path, batching: Batching) -> uspc_server::server::RunningServer {
    let mut o = options(dir);
    o.batching = batching;
    let s = uspc_server::server::start(o).await.unwrap();
    let mut c = client(&s).await;
    c.create_run(create_req("g", "uspc-td3lag", SMALL))
        .await
        .unwrap();
    s
}

fn act(i: usize) -> proto::ActRequest {
    let n = 1 + i % 3;
    proto::ActRequest {
        run: "g".into(),
        obs: (0..n).map(|j| ((i * 7 + j) as f32 * 0.37).sin()).collect(),
        explore: false,
    }
}

fn score(i: usize) -> proto::ScoreRequest {
    let k = 1 + i % 2;
    proto::ScoreRequest {
        run: "g".into(),
        obs: vec![(i as f32 * 0.21).cos()],
        actions: (0..k).map(|j| ((i + j) as f32 * 0.53).sin()).collect(),
        actions_per_obs: k as u32,
    }
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_calls_get_the_answers_they_get_alone() {
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let gathered = server(d1.path(), Batching::default()).await;
    let alone = server(d2.path(), Batching::off()).await;
    let mut tasks = JoinSet::new();
    for w in 0..16 {
        let mut c = client(&gathered).await;
        tasks.spawn(async move {
            let mut got = Vec::new();
            for r in 0..8 {
                let i = w * 8 + r;
                let a = c.act(act(i)).await.unwrap().into_inner();
                let s = c.score_action(score(i)).await.unwrap().into_inner();
                got.push((i, a, s));
            }
            got
        });
    }
    let mut c = client(&alone).await;
    let mut checked = 0;
    while let Some(r) = tasks.join_next().await {
        for (i, a, s) in r.unwrap() {
            let want_a = c.act(act(i)).await.unwrap().into_inner();
            assert!(
                close(&a.actions, &want_a.actions),
                "act {i}: {a:?} vs {want_a:?}"
            );
            let want_s = c.score_action(score(i)).await.unwrap().into_inner();
            // Values, not the safe flags: a value within float noise of its threshold may
            // fall either side of it.
            let (g, w) = (&s.constraints[0], &want_s.constraints[0]);
            assert!(
                close(&g.mean, &w.mean) && close(&g.ucb, &w.ucb),
                "score {i}"
            );
            assert!(close(&g.ssn, &w.ssn), "score {i}");
            checked += 1;
        }
    }
    assert_eq!(checked, 128);
    gathered.shutdown().await.unwrap();
    alone.shutdown().await.unwrap();
}

fn filter(i: usize) -> proto::FilterRequest {
    let n = 1 + i % 3;
    proto::FilterRequest {
        run: "g".into(),
        obs: (0..n).map(|j| ((i * 5 + j) as f32 * 0.41).sin()).collect(),
        actions: (0..n).map(|j| ((i * 3 + j) as f32 * 0.77).cos()).collect(),
        // Two sets of options, so the gatherer runs one search per set.
        margin: if i % 2 == 0 { 0.0 } else { 0.05 },
        ..Default::default()
    }
}

/// Concurrent `FilterAction` calls through the gatherer: each answer belongs to its call (one
/// action per proposal, the distance from that proposal), and every certified action scores
/// within its threshold less the call's margin when scored alone. (Each call's candidate
/// stream is numbered by arrival, so answers are not compared across servers here; the
/// gathered search against each call alone is `batching::tests`.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_filter_calls_each_get_their_own_answer() {
    let dir = tempfile::tempdir().unwrap();
    let gathered = server(dir.path(), Batching::default()).await;
    let mut tasks = JoinSet::new();
    for w in 0..16 {
        let mut c = client(&gathered).await;
        tasks.spawn(async move {
            let mut got = Vec::new();
            for r in 0..4 {
                let i = w * 4 + r;
                got.push((i, c.filter_action(filter(i)).await.unwrap().into_inner()));
            }
            got
        });
    }
    let mut c = client(&gathered).await;
    let mut checked = 0;
    while let Some(r) = tasks.join_next().await {
        for (i, f) in r.unwrap() {
            let req = filter(i);
            assert_eq!(f.actions.len(), req.actions.len(), "call {i}");
            for (r, (a, p)) in f.actions.iter().zip(&req.actions).enumerate() {
                assert!(
                    (f.distance[r] - (a - p).abs()).abs() < 1e-6,
                    "call {i} row {r}"
                );
                assert_eq!(f.modified[r], a != p, "call {i} row {r}");
            }
            let s = c
                .score_action(proto::ScoreRequest {
                    run: "g".into(),
                    obs: req.obs.clone(),
                    actions: f.actions.clone(),
                    actions_per_obs: 1,
                })
                .await
                .unwrap()
                .into_inner();
            let k = &s.constraints[0];
            for (r, &cert) in f.certified.iter().enumerate() {
                if cert {
                    assert!(k.ssn[r] <= k.threshold - req.margin, "call {i} row {r}");
                }
            }
            checked += 1;
        }
    }
    assert_eq!(checked, 64);
    gathered.shutdown().await.unwrap();
}

/// The runs named `prefix-…` on `server`, with their statuses.
async fn runs_named(
    server: &uspc_server::server::RunningServer,
    prefix: &str,
) -> Vec<(String, i32)> {
    let mut c = client(server).await;
    let runs = c.list_runs(proto::ListRunsRequest {}).await.unwrap();
    let runs = runs.into_inner().runs.into_iter();
    runs.filter(|r| r.name.starts_with(prefix))
        .map(|r| (r.name, r.status))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn remote_concurrent_bench_measures_both_servers_and_stops_its_runs() {
    let (d_off, d_on) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let off = server(d_off.path(), Batching::off()).await;
    let on = server(d_on.path(), Batching::default()).await;
    let mut s = uspc::bench::BenchSettings::small();
    s.hidden = vec![16, 16];
    s.seconds = 0.2;
    let url = |srv: &uspc_server::server::RunningServer| format!("http://{}", srv.grpc_addr);
    let r = uspc::bench::concurrent::remote(s, &[1, 3], &url(&off), &url(&on))
        .await
        .unwrap();
    assert_eq!(r.rows.len(), 12, "2 servers x 3 calls x 2 client counts");
    for (i, row) in r.rows.iter().enumerate() {
        let what = format!("row {i}: {} x{}", row.call, row.clients);
        assert_eq!(row.batching, i >= 6, "{what}: the second server gathers");
        assert!(row.calls_per_sec > 0.0 && row.latency.calls > 0, "{what}");
    }
    for srv in [&off, &on] {
        let runs = runs_named(srv, "bench-concurrent").await;
        assert_eq!(runs.len(), 1, "one bench run per server: {runs:?}");
        assert_eq!(runs[0].1, proto::RunStatus::Stopped as i32, "{runs:?}");
    }
}
