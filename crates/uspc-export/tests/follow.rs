//! `export_tensorboard` against a real SQLite store: every episode and metrics row reaches
//! the event file, and with `follow` so does everything recorded while the export runs, up to
//! the run's end. The exporter stops only once the run has stopped and a pass found nothing
//! new, so what these tests see does not depend on timing.

use std::time::Duration;

use prost::Message;
use serde_json::json;
use uspc_export::proto::{event, summary, Event};
use uspc_export::{export_tensorboard, read_records, ExportOptions, Target};
use uspc_store::{NewEpisode, NewRun, RunStatus, Shielding, Store};

fn episode(i: u64, eval: bool) -> NewEpisode {
    NewEpisode {
        worker_id: "w".into(),
        episode_id: format!("{}{i}", if eval { "e" } else { "t" }),
        eval,
        reward: i as f64 * 0.5,
        costs: vec![i as f64, 1.0],
        length: 10,
        violated: i % 2 == 1,
        env_step: 10 * (i + 1),
        shield: Shielding::default(),
    }
}

async fn store_with_run(dir: &std::path::Path) -> (Store, i64) {
    let store = Store::open(dir.join("uspc.db")).await.expect("open store");
    let run = store
        .create_run(NewRun {
            name: "exp/toy-1d/td3lag/base/s0".into(),
            algorithm: "td3lag".into(),
            env_spec: json!({}),
            config: json!({"train": {"eval_episodes": 2}}),
            seed: 0,
        })
        .await
        .expect("create run");
    (store, run.id)
}

/// Every (tag, step, value) in the run's one event file, after checking its framing.
fn read_scalars(dir: &std::path::Path) -> Vec<(String, i64, f32)> {
    let run_dir = dir.join("tb/exp/toy-1d/td3lag/base/s0");
    let files: Vec<_> = std::fs::read_dir(&run_dir)
        .expect("run directory")
        .map(|e| e.expect("entry").path())
        .collect();
    assert_eq!(files.len(), 1, "one event file: {files:?}");
    let bytes = std::fs::read(&files[0]).expect("read event file");
    let records = read_records(&bytes).expect("intact TFRecord framing");
    let events: Vec<Event> = records
        .iter()
        .map(|r| Event::decode(r.as_slice()).expect("an Event"))
        .collect();
    assert!(matches!(&events[0].what, Some(event::What::FileVersion(v)) if v == "brain.Event:2"));
    let mut out = Vec::new();
    for e in &events[1..] {
        let Some(event::What::Summary(s)) = &e.what else {
            panic!("a summary event: {e:?}")
        };
        for v in &s.value {
            let Some(summary::value::Value::SimpleValue(x)) = v.value else {
                panic!("a simple value: {v:?}")
            };
            out.push((v.tag.clone(), e.step, x));
        }
    }
    out
}

fn values(all: &[(String, i64, f32)], tag: &str) -> Vec<(i64, f32)> {
    all.iter()
        .filter(|(t, _, _)| t == tag)
        .map(|(_, s, x)| (*s, *x))
        .collect()
}

fn options(dir: &std::path::Path, follow: bool) -> ExportOptions {
    ExportOptions {
        dir: dir.join("tb"),
        follow,
        poll: Duration::from_millis(20),
    }
}

#[tokio::test]
async fn an_export_holds_every_row_and_round() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (store, id) = store_with_run(tmp.path()).await;
    let eps: Vec<NewEpisode> = (0..3)
        .map(|i| episode(i, false))
        .chain((0..4).map(|i| episode(i, true)))
        .collect();
    store.record_episodes(id, &eps).await.expect("episodes");
    store
        .record_metrics(id, 7, 70, &json!({"lambdas": [0.25], "loss": 1.5}))
        .await
        .expect("metrics");
    let target = Target::resolve(&store, "exp/toy-1d/td3lag/base/s0")
        .await
        .expect("resolve");
    assert_eq!(target, Target::Run(id));
    let summary = export_tensorboard(&store, &target, &options(tmp.path(), false))
        .await
        .expect("export");
    // 7 episodes, 2 rounds of 2 evaluation episodes, 1 metrics row.
    assert_eq!((summary.runs, summary.events), (1, 10));
    let all = read_scalars(tmp.path());
    assert_eq!(
        values(&all, "train/reward"),
        vec![(10, 0.0), (20, 0.5), (30, 1.0)]
    );
    assert_eq!(
        values(&all, "eval/cost/0"),
        vec![(10, 0.0), (20, 1.0), (30, 2.0), (40, 3.0)]
    );
    assert_eq!(
        values(&all, "eval/cost"),
        vec![(10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0)]
    );
    assert_eq!(
        values(&all, "eval_round/violation_rate"),
        vec![(20, 0.5), (40, 0.5)]
    );
    assert_eq!(
        values(&all, "eval_round/reward"),
        vec![(20, 0.25), (40, 1.25)]
    );
    assert_eq!(values(&all, "metrics/lambdas/0"), vec![(70, 0.25)]);
    assert_eq!(values(&all, "metrics/loss"), vec![(70, 1.5)]);

    // Exporting again replaces the file rather than doubling its events.
    export_tensorboard(&store, &target, &options(tmp.path(), false))
        .await
        .expect("second export");
    assert_eq!(read_scalars(tmp.path()), all);
}

#[tokio::test]
async fn follow_exports_what_arrives_until_the_run_stops() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (store, id) = store_with_run(tmp.path()).await;
    store
        .record_episodes(id, &[episode(0, false)])
        .await
        .expect("first");
    let target = Target::Run(id);
    let opts = options(tmp.path(), true);
    let exporter = {
        let (store, target) = (store.clone(), target.clone());
        tokio::spawn(async move { export_tensorboard(&store, &target, &opts).await })
    };
    for i in 1..20 {
        store
            .record_episodes(id, &[episode(i, false)])
            .await
            .expect("more");
        tokio::task::yield_now().await;
    }
    store
        .set_status(id, RunStatus::Stopped)
        .await
        .expect("stop");
    let summary = exporter.await.expect("join").expect("export");
    assert_eq!(summary.events, 20);
    let steps: Vec<i64> = values(&read_scalars(tmp.path()), "train/reward")
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, (1..=20).map(|i| 10 * i).collect::<Vec<i64>>());
}

#[tokio::test]
async fn unknown_names_are_refused() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (store, _) = store_with_run(tmp.path()).await;
    for name in ["nope", "999", ""] {
        let err = Target::resolve(&store, name).await.expect_err(name);
        assert!(
            matches!(err, uspc_export::ExportError::NotFound(_)),
            "{name}: {err}"
        );
    }
}
