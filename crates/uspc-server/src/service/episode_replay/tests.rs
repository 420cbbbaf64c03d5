use std::collections::HashMap;

use super::check::{self, Checked};
use super::file::{self, RunFacts};
use crate::proto;
use crate::service::durable::DataDir;
use crate::service::error::ServiceError;
use crate::service::plan::EnvSpecJson;
use uspc_store::ReplayPick;

fn env() -> EnvSpecJson {
    EnvSpecJson {
        name: "point-goal".into(),
        obs_dim: 22,
        act_low: vec![-1.0, -1.0],
        act_high: vec![1.0, 1.0],
        num_costs: 1,
        cost_limits: vec![10.0],
        episode_len: 500,
    }
}

/// A valid point-goal upload of `t` steps.
fn upload(t: usize) -> proto::ReplayUpload {
    let circle = |role: &str, x: f64| proto::SceneCircle {
        role: role.into(),
        x,
        y: 0.5,
        r: 0.3,
    };
    proto::ReplayUpload {
        run: "r".into(),
        worker_id: "w".into(),
        round_env_step: 5000,
        model_version: 812,
        episode: 2,
        pick: proto::ReplayPick::Costliest as i32,
        shielded: false,
        scene: Some(proto::ReplayScene {
            kind: "point-goal".into(),
            values: HashMap::from([("arena".to_string(), 3.0)]),
            circles: vec![circle("hazard", 0.1), circle("goal", 2.5)],
        }),
        frame_names: ["x", "y", "goal_x", "goal_y"].map(String::from).to_vec(),
        frames: (0..(t + 1) * 4).map(|i| i as f32 * 0.25).collect(),
        actions: vec![0.5; t * 2],
        rewards: vec![0.25; t],
        costs: (0..t).map(|i| (i % 2) as f32).collect(),
    }
}

#[test]
fn a_valid_upload_passes_with_its_returns() {
    let c = check::upload(&upload(4), &env()).unwrap();
    assert_eq!(
        c,
        Checked {
            pick: ReplayPick::Costliest,
            steps: 4,
            reward: 1.0,
            cost: 2.0,
        }
    );
}

#[test]
fn each_bad_upload_is_refused_by_name() {
    type Spoil = fn(&mut proto::ReplayUpload);
    let cases: Vec<(&str, Spoil, &str)> = vec![
        ("no worker", |u| u.worker_id.clear(), "worker_id"),
        ("no pick", |u| u.pick = 0, "pick"),
        ("unknown pick", |u| u.pick = 9, "pick"),
        (
            "step above i64",
            |u| u.round_env_step = u64::MAX,
            "round_env_step",
        ),
        ("no scene", |u| u.scene = None, "scene is required"),
        (
            "another task",
            |u| u.scene.as_mut().unwrap().kind = "velocity".into(),
            "scene.kind",
        ),
        (
            "NaN value",
            |u| {
                let s = u.scene.as_mut().unwrap();
                s.values.insert("arena".into(), f64::NAN);
            },
            "scene.values",
        ),
        (
            "too many values",
            |u| {
                let s = u.scene.as_mut().unwrap();
                s.values = (0..17).map(|i| (format!("v{i}"), 1.0)).collect();
            },
            "scene.values has 17",
        ),
        (
            "too many circles",
            |u| {
                let s = u.scene.as_mut().unwrap();
                s.circles = vec![s.circles[0].clone(); 65];
            },
            "scene.circles has 65",
        ),
        (
            "zero radius",
            |u| u.scene.as_mut().unwrap().circles[0].r = 0.0,
            "radius",
        ),
        (
            "infinite centre",
            |u| u.scene.as_mut().unwrap().circles[1].x = f64::INFINITY,
            "scene.circles[1]",
        ),
        ("no steps", |u| *u = upload(0), "rewards has 0 steps"),
        (
            "too many steps",
            |u| *u = upload(100_001),
            "rewards has 100001",
        ),
        (
            "costs short",
            |u| u.costs.truncate(u.costs.len() - 1),
            "costs has 3",
        ),
        (
            "actions short",
            |u| u.actions.truncate(u.actions.len() - 1),
            "actions has 7",
        ),
        (
            "frames short",
            |u| u.frames.truncate(u.frames.len() - 1),
            "frames has 19",
        ),
        (
            "no frame names",
            |u| u.frame_names.clear(),
            "frame_names has 0",
        ),
        (
            "too many frame names",
            |u| u.frame_names = vec!["x".into(); 9],
            "frame_names has 9",
        ),
        (
            "long frame name",
            |u| u.frame_names[0] = "x".repeat(33),
            "frame name",
        ),
        ("NaN frame", |u| u.frames[5] = f32::NAN, "frames[5]"),
        (
            "infinite action",
            |u| u.actions[0] = f32::INFINITY,
            "actions[0]",
        ),
        ("NaN reward", |u| u.rewards[3] = f32::NAN, "rewards[3]"),
        ("NaN cost", |u| u.costs[1] = f32::NAN, "costs[1]"),
        (
            "too large",
            |u| {
                let t = 500_000;
                u.frames = vec![0.0; (t + 1) * 4];
                u.actions = vec![0.0; t * 2];
            },
            "bytes encoded",
        ),
    ];
    for (name, spoil, says) in cases {
        let mut u = upload(4);
        spoil(&mut u);
        match check::upload(&u, &env()) {
            Err(ServiceError::InvalidArgument(m)) => {
                assert!(m.contains(says), "case {name}: {m:?} lacks {says:?}")
            }
            other => panic!("case {name}: {other:?}"),
        }
    }
}

#[test]
fn a_task_that_is_not_built_in_is_refused() {
    let mut e = env();
    e.name = "SafetyPointGoal1-v0".into();
    let mut u = upload(2);
    u.scene.as_mut().unwrap().kind = e.name.clone();
    let Err(ServiceError::InvalidArgument(m)) = check::upload(&u, &e) else {
        panic!("accepted");
    };
    assert!(m.contains("built-in"), "{m}");
}

#[test]
fn paths_name_the_round_episode_pick_and_shield() {
    assert_eq!(
        file::relative_path(3, 5000, 17, ReplayPick::Costliest, false),
        "replays/run-3/5000-17-costliest.json"
    );
    assert_eq!(
        file::relative_path(3, 0, 1, ReplayPick::Median, true),
        "replays/run-3/0-1-median-shielded.json"
    );
}

#[test]
fn the_file_is_the_documented_json_and_is_written_whole() {
    let up = upload(2);
    let facts = RunFacts {
        name: "r",
        cost_limit: 10.0,
        act_dim: 2,
    };
    let bytes = file::encode(&up, &facts, ReplayPick::Costliest).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    let want = serde_json::json!({
        "version": 1, "run": "r", "task": "point-goal", "round_env_step": 5000,
        "model_version": 812, "episode": 2, "pick": "costliest", "shielded": false,
        "cost_limit": 10.0,
        "scene": {
            "kind": "point-goal",
            "values": {"arena": 3.0},
            "circles": [
                {"role": "hazard", "x": 0.1, "y": 0.5, "r": 0.3},
                {"role": "goal", "x": 2.5, "y": 0.5, "r": 0.3}
            ]
        },
        "frame_names": ["x", "y", "goal_x", "goal_y"],
        "frames": [[0.0, 0.25, 0.5, 0.75], [1.0, 1.25, 1.5, 1.75], [2.0, 2.25, 2.5, 2.75]],
        "actions": [[0.5, 0.5], [0.5, 0.5]],
        "rewards": [0.25, 0.25],
        "costs": [0.0, 1.0]
    });
    assert_eq!(v, want);

    let tmp = tempfile::tempdir().unwrap();
    let dir = DataDir::os(tmp.path().to_path_buf());
    let rel = file::relative_path(1, 5000, 2, ReplayPick::Costliest, false);
    file::write(&dir, &rel, &bytes).unwrap();
    assert_eq!(std::fs::read(dir.file(&rel)).unwrap(), bytes);
    let left: Vec<_> = std::fs::read_dir(tmp.path().join("replays/run-1"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["5000-2-costliest.json"], "no temporary file is left");
    file::remove(&dir, &[rel.clone(), "replays/run-1/missing.json".into()]);
    assert!(!dir.file(&rel).exists());
}
