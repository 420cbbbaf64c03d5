//! Episode replays (`PutReplay`) over real loopback gRPC, a real SQLite file and data
//! directory: what the built-in worker keeps of each evaluation round, the files as
//! `docs/guide.md` describes them, refusals that store nothing, re-sent uploads and retention.

use std::path::{Path, PathBuf};

use serde_json::Value;
use tonic::Code;

use crate::common::*;
use uspc::worker::{self, ShieldMode, ShieldOptions, WorkerOptions};
use uspc_core::env::make;
use uspc_server::proto;
use uspc_store::{ReplayPick, ReplayRow, Retention};

/// A short point-goal run: evaluation rounds of 3 episodes at 150 steps and at the end (300).
const POINT_GOAL: &str = "[train]
steps = 300
start_steps = 100
update_after = 100
batch_size = 32
buffer_capacity = 5000
eval_every = 150
eval_episodes = 3
max_ahead = 50
[td3]
hidden = [32, 32]
";

fn point_goal_worker(
    app: &TestApp,
    run: &str,
    config: &str,
    shield: ShieldOptions,
) -> WorkerOptions {
    WorkerOptions {
        server: format!("http://{}", app.server.grpc_addr),
        run: run.into(),
        env: "point-goal".into(),
        algorithm: "td3lag".into(),
        config_toml: config.into(),
        preset: String::new(),
        seed: 5,
        num_envs: 4,
        steps: None,
        worker_id: "w0".into(),
        worker_index: 0,
        evaluate: true,
        token: None,
        tls_ca: None,
        shield,
    }
}

/// Trains `run` to its budget with the built-in worker; its stored replays, in listing order.
async fn train(
    app: &mut TestApp,
    run: &str,
    config: &str,
    shield: ShieldOptions,
) -> Vec<ReplayRow> {
    let opts = point_goal_worker(app, run, config, shield);
    let (_keep, cancel) = tokio::sync::watch::channel(false);
    worker::run_worker(opts, cancel)
        .await
        .expect("worker finishes");
    let store = app.store().await;
    let id = store.get_run_by_name(run).await.unwrap().id;
    store.replays(id).await.unwrap()
}

/// The replay file a row names, parsed.
fn read(app: &TestApp, row: &ReplayRow) -> Value {
    let path = app.dir.path().join("data").join(&row.replay.path);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(bytes.len() as u64, row.replay.bytes, "{}", path.display());
    serde_json::from_slice(&bytes).expect("replay file is JSON")
}

/// Every file under the data directory's `replays/`.
fn replay_files(app: &TestApp) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(&app.dir.path().join("data").join("replays"), &mut out);
    out.sort();
    out
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Checks a file against its row and the documented layout (T + 1 frames of the scene's
/// names, T actions of 2, T rewards and costs) and returns it.
fn check_file(app: &TestApp, row: &ReplayRow) -> Value {
    let f = read(app, row);
    let r = &row.replay;
    assert_eq!(f["version"], 1);
    assert_eq!(f["task"], "point-goal");
    assert_eq!(f["scene"]["kind"], "point-goal");
    assert_eq!(f["scene"]["values"]["arena"], 3.0);
    assert_eq!(f["cost_limit"], 10.0);
    assert_eq!(f["round_env_step"], r.round_env_step);
    assert_eq!(f["model_version"], r.model_version);
    assert_eq!(
        (f["episode"].as_u64(), f["shielded"].as_bool()),
        (Some(r.episode), Some(r.shielded))
    );
    assert_eq!(f["pick"], r.pick.as_str());
    let circles = f["scene"]["circles"].as_array().unwrap();
    assert_eq!(circles.len(), 9, "8 hazards and the goal");
    assert_eq!(
        f["frame_names"],
        serde_json::json!(["x", "y", "goal_x", "goal_y"])
    );
    let t = r.steps as usize;
    let frames = f["frames"].as_array().unwrap();
    assert_eq!(frames.len(), t + 1, "T + 1 frames");
    assert!(frames.iter().all(|row| row.as_array().unwrap().len() == 4));
    let actions = f["actions"].as_array().unwrap();
    assert_eq!(actions.len(), t);
    assert!(actions.iter().all(|a| a.as_array().unwrap().len() == 2));
    assert_eq!(floats(&f["rewards"]).len(), t);
    let costs = floats(&f["costs"]);
    assert_eq!(costs.len(), t);
    assert!(
        (costs.iter().sum::<f64>() - r.cost).abs() < 1e-9,
        "row cost is the file's"
    );
    f
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_evaluation_round_keeps_its_costliest_and_median_episode() {
    let mut app = TestApp::spawn().await;
    let rows = train(&mut app, "pg", POINT_GOAL, ShieldOptions::default()).await;
    let rounds: Vec<u64> = rows.iter().map(|r| r.replay.round_env_step).collect();
    assert_eq!(rows.len(), 4, "two rounds, two replays each: {rows:#?}");
    assert!(rounds[0] == rounds[1] && rounds[2] == rounds[3] && rounds[1] < rounds[2]);
    assert_eq!(app.run("pg").await.episode_replays, 4);
    for pair in rows.chunks(2) {
        let (costliest, median) = (&pair[0].replay, &pair[1].replay);
        assert_eq!(
            (costliest.pick, median.pick),
            (ReplayPick::Costliest, ReplayPick::Median)
        );
        assert!(!costliest.shielded && !median.shielded);
        assert!(costliest.cost >= median.cost, "{costliest:?} {median:?}");
        assert!(costliest.episode < 3 && median.episode < 3);
        assert_eq!((costliest.steps, costliest.worker_id.as_str()), (500, "w0"));
        for row in pair {
            check_file(&app, row);
        }
    }
    assert_eq!(
        replay_files(&app).len(),
        4,
        "one file per row, nothing else"
    );
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_compared_shield_keeps_the_same_episode_run_with_the_shield() {
    let mut app = TestApp::spawn().await;
    // One evaluation, the final one: the unshielded round, then the shielded one.
    let cfg = POINT_GOAL.replace("steps = 300", "steps = 150");
    let shield = ShieldOptions {
        mode: ShieldMode::Eval,
        compare: true,
    };
    let rows = train(&mut app, "pg", &cfg, shield).await;
    assert_eq!(rows.len(), 3, "{rows:#?}");
    let (costliest, median, shielded) = (&rows[0], &rows[1], &rows[2]);
    assert_eq!(
        [costliest, median, shielded].map(|r| (r.replay.pick, r.replay.shielded)),
        [
            (ReplayPick::Costliest, false),
            (ReplayPick::Median, false),
            (ReplayPick::Costliest, true)
        ]
    );
    assert_eq!(shielded.replay.episode, costliest.replay.episode);
    assert_eq!(
        shielded.replay.round_env_step,
        costliest.replay.round_env_step
    );
    let (plain, with_shield) = (check_file(&app, costliest), check_file(&app, shielded));
    assert_eq!(
        plain["scene"], with_shield["scene"],
        "the same episode seed, the same layout"
    );
    assert_eq!(
        plain["frames"][0], with_shield["frames"][0],
        "and the same start"
    );
    check_file(&app, median);
    assert_eq!(app.run("pg").await.episode_replays, 3);
    app.shutdown().await;
}

/// A point-goal run that takes uploads (its budget is never reached here).
async fn upload_run(app: &mut TestApp) -> i64 {
    let env = make("point-goal", 0).unwrap();
    let mut req = create_req(
        "pg",
        "td3lag",
        &POINT_GOAL.replace("steps = 300", "steps = 100000"),
    );
    req.env = Some(worker::env_spec(env.as_ref()));
    app.client.create_run(req).await.expect("run created");
    app.store().await.get_run_by_name("pg").await.unwrap().id
}

/// A valid upload of a real point-goal episode's first `t` steps.
fn upload(round: u64, episode: u64, pick: proto::ReplayPick, t: usize) -> proto::ReplayUpload {
    point_goal_upload("pg", (round, episode, pick), t, [1.0, 0.0])
}

/// A valid upload to `run` of a real point-goal episode's first `t` steps, each acting
/// `action`; `(round, episode, pick)` say which episode it is.
pub(crate) fn point_goal_upload(
    run: &str,
    (round, episode, pick): (u64, u64, proto::ReplayPick),
    t: usize,
    action: [f32; 2],
) -> proto::ReplayUpload {
    let mut env = make("point-goal", episode).unwrap();
    env.reset();
    let scene = env.scene();
    let mut up = proto::ReplayUpload {
        run: run.into(),
        worker_id: "w".into(),
        round_env_step: round,
        model_version: round / 10,
        episode,
        pick: pick as i32,
        shielded: false,
        scene: Some(proto::ReplayScene {
            kind: scene.kind.clone(),
            values: scene.values.clone().into_iter().collect(),
            circles: scene
                .circles
                .iter()
                .map(|c| proto::SceneCircle {
                    role: c.role.clone(),
                    x: c.x,
                    y: c.y,
                    r: c.r,
                })
                .collect(),
        }),
        frame_names: scene.frame_names.clone(),
        frames: env.frame(),
        ..Default::default()
    };
    for _ in 0..t {
        let s = env.step(&action).unwrap();
        up.frames.extend(env.frame());
        up.actions.extend(action);
        up.rewards.push(s.reward);
        up.costs.push(s.costs[0]);
    }
    up
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_get_their_status_and_store_nothing() {
    let mut app = TestApp::spawn().await;
    let run = upload_run(&mut app).await;
    type Spoil = fn(&mut proto::ReplayUpload);
    let cases: [(&str, Spoil, Code, &str); 7] = [
        (
            "wrong kind",
            |u| u.scene.as_mut().unwrap().kind = "point-circle".into(),
            Code::InvalidArgument,
            "scene.kind",
        ),
        (
            "T = 0",
            |u| *u = upload(100, 0, proto::ReplayPick::Costliest, 0),
            Code::InvalidArgument,
            "rewards has 0 steps",
        ),
        (
            "mismatched actions",
            |u| u.actions.truncate(u.actions.len() - 1),
            Code::InvalidArgument,
            "actions has",
        ),
        (
            "NaN frame",
            |u| u.frames[3] = f32::NAN,
            Code::InvalidArgument,
            "frames[3]",
        ),
        (
            "too many circles",
            |u| {
                let s = u.scene.as_mut().unwrap();
                s.circles = vec![s.circles[0].clone(); 65];
            },
            Code::InvalidArgument,
            "at most 64",
        ),
        (
            "unknown run",
            |u| u.run = "nope".into(),
            Code::NotFound,
            "nope",
        ),
        (
            "too large",
            |u| {
                // 2.2 M frame values: over 8 MiB encoded, under the server's message limit.
                u.frames = vec![0.5; 2_200_000];
            },
            Code::InvalidArgument,
            "at most 8388608",
        ),
    ];
    let mut failures = Vec::new();
    for (name, spoil, code, needle) in cases {
        let mut up = upload(100, 0, proto::ReplayPick::Costliest, 20);
        spoil(&mut up);
        match app.client.put_replay(up).await {
            Ok(r) => failures.push(format!("{name}: accepted: {:?}", r.into_inner())),
            Err(s) if s.code() != code || !s.message().contains(needle) => {
                failures.push(format!("{name}: got {:?} {:?}", s.code(), s.message()))
            }
            Err(_) => {}
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    let store = app.store().await;
    assert_eq!(store.replay_count(run).await.unwrap(), 0, "no row");
    assert!(
        replay_files(&app).is_empty(),
        "no file: {:?}",
        replay_files(&app)
    );
    // The same upload unspoilt is taken.
    let ok = app
        .client
        .put_replay(upload(100, 0, proto::ReplayPick::Costliest, 20))
        .await;
    assert!(!ok.unwrap().into_inner().duplicate);
    assert_eq!(store.replay_count(run).await.unwrap(), 1);
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resent_upload_is_a_duplicate_and_rewrites_nothing() {
    let mut app = TestApp::spawn().await;
    let run = upload_run(&mut app).await;
    let up = upload(200, 1, proto::ReplayPick::Median, 30);
    let first = app
        .client
        .put_replay(up.clone())
        .await
        .unwrap()
        .into_inner();
    assert!(!first.duplicate && first.bytes > 0);
    let store = app.store().await;
    let row = store.replay(run, first.id).await.unwrap().expect("stored");
    assert_eq!(row.replay.path, "replays/run-1/200-1-median.json");
    let written = read(&app, &row);
    assert_eq!(written["frames"].as_array().unwrap().len(), 31);
    // Marked, so a rewrite would show.
    let path = app.dir.path().join("data").join(&row.replay.path);
    std::fs::write(&path, b"marker").unwrap();
    let again = app.client.put_replay(up).await.unwrap().into_inner();
    assert_eq!(
        (again.id, again.bytes, again.duplicate),
        (first.id, first.bytes, true)
    );
    assert_eq!(std::fs::read(&path).unwrap(), b"marker", "not rewritten");
    assert_eq!(store.replay_count(run).await.unwrap(), 1);
    assert_eq!(app.run("pg").await.episode_replays, 1);
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_keeps_the_newest_rounds_rows_and_files() {
    let mut app = TestApp::spawn_with(|o| {
        o.retention = Retention {
            keep: 2,
            milestone_every: 0,
        };
    })
    .await;
    let run = upload_run(&mut app).await;
    for round in [100, 200, 300] {
        for (episode, pick) in [
            (2, proto::ReplayPick::Costliest),
            (0, proto::ReplayPick::Median),
        ] {
            let up = upload(round, episode, pick, 10);
            app.client.put_replay(up).await.expect("stored");
        }
    }
    let rows = app.store().await.replays(run).await.unwrap();
    let kept: Vec<(u64, ReplayPick)> = rows
        .iter()
        .map(|r| (r.replay.round_env_step, r.replay.pick))
        .collect();
    use ReplayPick::{Costliest, Median};
    assert_eq!(
        kept,
        [
            (200, Costliest),
            (200, Median),
            (300, Costliest),
            (300, Median)
        ]
    );
    let want: Vec<PathBuf> = rows
        .iter()
        .map(|r| app.dir.path().join("data").join(&r.replay.path))
        .collect();
    let mut want_sorted = want.clone();
    want_sorted.sort();
    assert_eq!(
        replay_files(&app),
        want_sorted,
        "the first round's files are gone"
    );
    assert_eq!(app.run("pg").await.episode_replays, 4);
    app.shutdown().await;
}
