//! The SQLite store against real database files in a temporary directory.

use serde_json::json;
use sqlx::Row;
use uspc_store::{NewEpisode, NewRun, RunStatus, Shielding, Store, StoreError};

fn new_run(name: &str) -> NewRun {
    NewRun {
        name: name.to_string(),
        algorithm: "td3lag".to_string(),
        env_spec: json!({"env": "toy-1d", "obs": 1, "act": [-1.0, 1.0], "limits": [25.0]}),
        config: json!({"gamma": 0.99, "surrogate": "ssn"}),
        seed: 7,
    }
}

fn episode(
    worker: &str,
    id: u32,
    eval: bool,
    reward: f64,
    costs: &[f64],
    violated: bool,
) -> NewEpisode {
    NewEpisode {
        worker_id: worker.to_string(),
        episode_id: format!("ep-{id}"),
        eval,
        reward,
        costs: costs.to_vec(),
        length: 100,
        violated,
        env_step: 100 * u64::from(id + 1),
        shield: Default::default(),
    }
}

async fn open_temp() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    (dir, store)
}

#[tokio::test]
async fn open_applies_migrations_in_wal_mode_and_reopen_keeps_data() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("uspc.db");
    let store = Store::open(&path).await.unwrap();

    let mode: String = sqlx::query("PRAGMA journal_mode")
        .fetch_one(store.pool())
        .await
        .unwrap()
        .get(0);
    assert_eq!(mode, "wal");
    let fk: i64 = sqlx::query("PRAGMA foreign_keys")
        .fetch_one(store.pool())
        .await
        .unwrap()
        .get(0);
    assert_eq!(fk, 1);
    let tables: Vec<String> = sqlx::query(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE '\\_%' ESCAPE '\\'
         AND name NOT LIKE 'sqlite%' ORDER BY name",
    )
    .fetch_all(store.pool())
    .await
    .unwrap()
    .iter()
    .map(|r| r.get(0))
    .collect();
    assert_eq!(
        tables,
        [
            "checkpoints",
            "episodes",
            "experiment_runs",
            "experiments",
            "media",
            "metrics",
            "replays",
            "runs",
            "settings"
        ]
    );
    let index: i64 = sqlx::query(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'index' AND name = 'metrics_run_update'",
    )
    .fetch_one(store.pool())
    .await
    .unwrap()
    .get(0);
    assert_eq!(index, 1);

    let run = store.create_run(new_run("keep")).await.unwrap();
    store.update_counters(run.id, 500, 20).await.unwrap();
    store.close().await;
    drop(store);

    // Reopening runs the migrator again, which must see them applied and keep the data.
    let store = Store::open(&path).await.unwrap();
    let again = store.get_run_by_name("keep").await.unwrap();
    assert_eq!(again.id, run.id);
    assert_eq!(again.env_steps, 500);
    assert_eq!(again.updates, 20);
    assert_eq!(again.env_spec, new_run("keep").env_spec);
    let applied: i64 = sqlx::query("SELECT COUNT(*) FROM _sqlx_migrations")
        .fetch_one(store.pool())
        .await
        .unwrap()
        .get(0);
    assert_eq!(applied, 7);
}

#[tokio::test]
async fn create_get_list_runs() {
    let (_dir, store) = open_temp().await;
    let a = store.create_run(new_run("alpha")).await.unwrap();
    assert_eq!(a.name, "alpha");
    assert_eq!(a.algorithm, "td3lag");
    assert_eq!(a.seed, 7);
    assert_eq!(a.status, RunStatus::Running);
    assert_eq!(a.config, json!({"gamma": 0.99, "surrogate": "ssn"}));
    assert_eq!(
        (a.env_steps, a.updates, a.episodes, a.eval_episodes),
        (0, 0, 0, 0)
    );
    assert_eq!(a.last_checkpoint_ms, None);
    assert!(
        a.created_ms > 1_600_000_000_000,
        "created_ms {} is not unix ms",
        a.created_ms
    );
    assert_eq!(a.created_ms, a.updated_ms);

    let mut b_spec = new_run("beta");
    b_spec.algorithm = "cvpo".into();
    b_spec.seed = 42;
    let b = store.create_run(b_spec).await.unwrap();
    assert_ne!(a.id, b.id);

    assert_eq!(store.get_run(a.id).await.unwrap(), a);
    assert_eq!(store.get_run_by_name("beta").await.unwrap(), b);
    let names: Vec<_> = store
        .list_runs()
        .await
        .unwrap()
        .into_iter()
        .map(|r| r.name)
        .collect();
    assert_eq!(names, ["alpha", "beta"]);
}

#[tokio::test]
async fn duplicate_name_is_already_exists_and_changes_nothing() {
    let (_dir, store) = open_temp().await;
    let first = store.create_run(new_run("dup")).await.unwrap();
    let mut second = new_run("dup");
    second.seed = 99;
    second.config = json!({"other": true});
    let err = store.create_run(second).await.unwrap_err();
    assert!(matches!(err, StoreError::AlreadyExists(_)), "{err:?}");
    let runs = store.list_runs().await.unwrap();
    assert_eq!(runs, vec![first]);
}

#[tokio::test]
async fn unknown_run_is_not_found() {
    let (_dir, store) = open_temp().await;
    assert!(matches!(
        store.get_run(12345).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.get_run_by_name("nope").await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.set_status(9, RunStatus::Paused).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.update_counters(9, 1, 1).await,
        Err(StoreError::NotFound(_))
    ));
    let ep = episode("w", 0, false, 1.0, &[0.0], false);
    assert!(matches!(
        store.record_episodes(9, &[ep]).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.episodes(9, 10, None).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.violation_rate(9, false).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.record_metrics(9, 1, 1, &json!({"loss": 1.0})).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.save_checkpoint(9, 1, 1, b"x", None).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.latest_checkpoint(9).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.delete_run(9).await,
        Err(StoreError::NotFound(_))
    ));
    // Nothing was written by any of the refused calls.
    assert!(store.list_runs().await.unwrap().is_empty());
    let episodes: i64 = sqlx::query("SELECT COUNT(*) FROM episodes")
        .fetch_one(store.pool())
        .await
        .unwrap()
        .get(0);
    assert_eq!(episodes, 0);
}

#[tokio::test]
async fn invalid_run_input_is_refused() {
    let (_dir, store) = open_temp().await;
    for name in ["", "   "] {
        let err = store.create_run(new_run(name)).await.unwrap_err();
        assert!(matches!(err, StoreError::Invalid(_)), "{err:?}");
    }
    let mut big_seed = new_run("big-seed");
    big_seed.seed = u64::MAX;
    assert!(matches!(
        store.create_run(big_seed).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(store.list_runs().await.unwrap().is_empty());
}

#[tokio::test]
async fn record_episodes_counts_rates_and_separates_eval() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("eps")).await.unwrap();
    let train = vec![
        episode("w0", 0, false, 10.0, &[30.0, 1.0], true),
        episode("w0", 1, false, 20.0, &[26.0, 0.0], true),
        episode("w1", 0, false, 30.0, &[40.0, 2.0], true),
        episode("w1", 1, false, 40.0, &[5.0, 0.5], false),
    ];
    // Same worker and episode ids as training episodes, but eval: distinct records.
    let eval = vec![
        episode("w0", 0, true, 50.0, &[1.0, 0.0], false),
        episode("w0", 1, true, 70.0, &[30.0, 0.0], true),
    ];
    assert_eq!(store.record_episodes(run.id, &train).await.unwrap(), 4);
    assert_eq!(store.record_episodes(run.id, &eval).await.unwrap(), 2);

    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.episodes, row.eval_episodes), (4, 2));
    assert_eq!(
        store.violation_rate(run.id, false).await.unwrap(),
        Some(0.75)
    );
    assert_eq!(store.violation_rate(run.id, true).await.unwrap(), Some(0.5));

    let all = store.episodes(run.id, 100, None).await.unwrap();
    assert_eq!(all.len(), 6);
    let train_rows = store.episodes(run.id, 100, Some(false)).await.unwrap();
    assert_eq!(train_rows.len(), 4);
    // Newest first, values as recorded.
    assert_eq!(train_rows[0].episode.worker_id, "w1");
    assert_eq!(train_rows[0].episode.episode_id, "ep-1");
    assert_eq!(train_rows[0].episode.reward, 40.0);
    assert_eq!(train_rows[0].episode.costs, vec![5.0, 0.5]);
    assert!(!train_rows[0].episode.violated);
    assert!(!train_rows[0].episode.eval);
    assert_eq!(train_rows[0].episode.length, 100);
    assert_eq!(train_rows[0].episode.env_step, 200);
    assert_eq!(train_rows[0].run_id, run.id);
    let latest_two = store.episodes(run.id, 2, Some(false)).await.unwrap();
    assert_eq!(latest_two, train_rows[..2].to_vec());
    let eval_rows = store.episodes(run.id, 100, Some(true)).await.unwrap();
    assert!(eval_rows.iter().all(|e| e.episode.eval));
    assert_eq!(eval_rows.len(), 2);

    // Last 2 training episodes: rewards 30, 40; cost totals 42, 5.5.
    let s = store
        .last_episodes_summary(run.id, 2, false)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.episodes, 2);
    assert_eq!(s.mean_reward, 35.0);
    assert_eq!(s.mean_cost_total, 23.75);
    let s = store
        .last_episodes_summary(run.id, 10, false)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.episodes, 4);
    assert_eq!(s.mean_reward, 25.0);
    assert_eq!(s.mean_cost_total, (31.0 + 26.0 + 42.0 + 5.5) / 4.0);
    let s = store
        .last_episodes_summary(run.id, 10, true)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.mean_reward, 60.0);
    assert_eq!(s.mean_cost_total, 15.5);
}

#[tokio::test]
async fn rates_and_summaries_are_none_before_any_episode() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("empty")).await.unwrap();
    assert_eq!(store.violation_rate(run.id, false).await.unwrap(), None);
    assert_eq!(store.violation_rate(run.id, true).await.unwrap(), None);
    assert_eq!(
        store
            .last_episodes_summary(run.id, 10, false)
            .await
            .unwrap(),
        None
    );
    assert!(store.episodes(run.id, 10, None).await.unwrap().is_empty());
    assert_eq!(store.record_episodes(run.id, &[]).await.unwrap(), 0);
}

#[tokio::test]
async fn re_recording_episodes_inserts_nothing_and_counters_do_not_double() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("resend")).await.unwrap();
    let batch = vec![
        episode("w0", 0, false, 1.0, &[0.0], false),
        episode("w0", 1, false, 2.0, &[9.0], true),
        episode("w0", 0, true, 3.0, &[0.0], false),
    ];
    assert_eq!(store.record_episodes(run.id, &batch).await.unwrap(), 3);
    assert_eq!(store.record_episodes(run.id, &batch).await.unwrap(), 0);
    // A re-sent batch that overlaps partly counts only the new episode.
    let mut overlap = batch.clone();
    overlap.push(episode("w0", 2, false, 4.0, &[0.0], false));
    assert_eq!(store.record_episodes(run.id, &overlap).await.unwrap(), 1);

    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.episodes, row.eval_episodes), (3, 1));
    assert_eq!(store.episodes(run.id, 100, None).await.unwrap().len(), 4);
    assert_eq!(
        store.violation_rate(run.id, false).await.unwrap(),
        Some(1.0 / 3.0)
    );
    // The first recording wins: the stored reward is not overwritten by the re-send.
    let first = store.episodes(run.id, 100, Some(false)).await.unwrap();
    assert_eq!(first.last().unwrap().episode.reward, 1.0);
}

#[tokio::test]
async fn a_batch_with_one_invalid_episode_writes_nothing() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("atomic")).await.unwrap();
    let good = episode("w0", 0, false, 1.0, &[0.0], false);
    let bad_cases = [
        episode("w0", 1, false, f64::NAN, &[0.0], false),
        episode("w0", 1, false, 1.0, &[0.0, f64::INFINITY], false),
        episode("w0", 1, false, 1.0, &[f64::NAN], false),
        episode("w0", 1, false, f64::NEG_INFINITY, &[0.0], false),
        NewEpisode {
            worker_id: String::new(),
            ..good.clone()
        },
        NewEpisode {
            episode_id: String::new(),
            ..good.clone()
        },
        NewEpisode {
            env_step: u64::MAX,
            ..good.clone()
        },
        NewEpisode {
            shield: Shielding {
                steps: 10,
                modified: 11,
                distance: 1.0,
            },
            ..good.clone()
        },
        NewEpisode {
            shield: Shielding {
                steps: 101,
                modified: 0,
                distance: 0.0,
            },
            ..good.clone()
        },
        NewEpisode {
            shield: Shielding {
                steps: 10,
                modified: 1,
                distance: f64::NAN,
            },
            ..good.clone()
        },
    ];
    for bad in bad_cases {
        let err = store
            .record_episodes(run.id, &[good.clone(), bad])
            .await
            .unwrap_err();
        assert!(matches!(err, StoreError::Invalid(_)), "{err:?}");
    }
    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.episodes, row.eval_episodes), (0, 0));
    assert_eq!(row.updated_ms, run.updated_ms);
    assert!(store.episodes(run.id, 100, None).await.unwrap().is_empty());
    // The good episode alone is still new afterwards.
    assert_eq!(store.record_episodes(run.id, &[good]).await.unwrap(), 1);
}

#[tokio::test]
async fn counters_never_go_backwards() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("counters")).await.unwrap();
    store.update_counters(run.id, 1000, 50).await.unwrap();
    store.update_counters(run.id, 400, 10).await.unwrap();
    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.env_steps, row.updates), (1000, 50));
    // Each counter moves independently.
    store.update_counters(run.id, 900, 60).await.unwrap();
    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.env_steps, row.updates), (1000, 60));
    store.update_counters(run.id, 2000, 0).await.unwrap();
    let row = store.get_run(run.id).await.unwrap();
    assert_eq!((row.env_steps, row.updates), (2000, 60));
    assert!(matches!(
        store.update_counters(run.id, u64::MAX, 0).await,
        Err(StoreError::Invalid(_))
    ));
    assert_eq!(store.get_run(run.id).await.unwrap().env_steps, 2000);
}

#[tokio::test]
async fn status_transitions_persist_and_resume_lists_only_running() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("uspc.db");
    let store = Store::open(&path).await.unwrap();
    let a = store.create_run(new_run("a")).await.unwrap();
    let b = store.create_run(new_run("b")).await.unwrap();
    let c = store.create_run(new_run("c")).await.unwrap();
    let d = store.create_run(new_run("d")).await.unwrap();
    store.set_status(a.id, RunStatus::Paused).await.unwrap();
    store.set_status(a.id, RunStatus::Running).await.unwrap();
    store.set_status(b.id, RunStatus::Paused).await.unwrap();
    store.set_status(c.id, RunStatus::Stopped).await.unwrap();
    store.set_status(d.id, RunStatus::Failed).await.unwrap();
    store.close().await;

    let store = Store::open(&path).await.unwrap();
    assert_eq!(
        store.get_run(a.id).await.unwrap().status,
        RunStatus::Running
    );
    assert_eq!(store.get_run(b.id).await.unwrap().status, RunStatus::Paused);
    assert_eq!(
        store.get_run(c.id).await.unwrap().status,
        RunStatus::Stopped
    );
    assert_eq!(store.get_run(d.id).await.unwrap().status, RunStatus::Failed);
    let resume: Vec<_> = store
        .runs_to_resume()
        .await
        .unwrap()
        .into_iter()
        .map(|r| r.name)
        .collect();
    assert_eq!(resume, ["a"]);
}

#[test]
fn status_text_round_trips() {
    for s in [
        RunStatus::Running,
        RunStatus::Paused,
        RunStatus::Stopped,
        RunStatus::Failed,
    ] {
        assert_eq!(RunStatus::parse(s.as_str()).unwrap(), s);
        assert_eq!(s.as_str().parse::<RunStatus>().unwrap(), s);
        assert_eq!(s.to_string(), s.as_str());
    }
    assert!(matches!(
        RunStatus::parse("Running"),
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(RunStatus::parse(""), Err(StoreError::Invalid(_))));
}

#[tokio::test]
async fn metrics_round_trip() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("metrics")).await.unwrap();
    let other = store.create_run(new_run("other")).await.unwrap();
    let v1 = json!({"critic_loss": 0.5, "lambda": [0.1, 0.0], "mean_s": 3.25, "replay_size": 1000});
    let v2 =
        json!({"critic_loss": 0.25, "lambda": [0.2, 0.0], "mean_ucb": 4.5, "steps_per_s": 812.5});
    let id1 = store.record_metrics(run.id, 100, 1000, &v1).await.unwrap();
    let id2 = store.record_metrics(run.id, 200, 2000, &v2).await.unwrap();
    store
        .record_metrics(other.id, 1, 1, &json!({"x": 1}))
        .await
        .unwrap();
    assert!(id2 > id1);

    let rows = store.metrics(run.id, 10).await.unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(
        (rows[0].id, rows[0].update_step, rows[0].env_step),
        (id2, 200, 2000)
    );
    assert_eq!(rows[0].values, v2);
    assert_eq!(
        (rows[1].id, rows[1].update_step, rows[1].env_step),
        (id1, 100, 1000)
    );
    assert_eq!(rows[1].values, v1);
    assert!(rows.iter().all(|r| r.run_id == run.id && r.ts_ms > 0));
    assert_eq!(store.metrics(run.id, 1).await.unwrap(), rows[..1].to_vec());

    assert!(matches!(
        store
            .record_metrics(run.id, 300, 3000, &json!([1, 2]))
            .await,
        Err(StoreError::Invalid(_))
    ));
    assert_eq!(store.metrics(run.id, 10).await.unwrap().len(), 2);
}

#[tokio::test]
async fn checkpoints_latest_list_and_cascade_on_delete() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("ckpt")).await.unwrap();
    let keep = store.create_run(new_run("keep")).await.unwrap();
    assert_eq!(store.latest_checkpoint(run.id).await.unwrap(), None);

    let old: Vec<u8> = (0..=255u8).cycle().take(4096).collect();
    let new: Vec<u8> = (0..10_000u32).map(|i| (i * 31 % 251) as u8).collect();
    let id1 = store
        .save_checkpoint(run.id, 100, 1000, &old, None)
        .await
        .unwrap();
    let id2 = store
        .save_checkpoint(run.id, 200, 2000, &new, Some("replay/ckpt-200.bin"))
        .await
        .unwrap();
    assert!(id2 > id1);
    store
        .save_checkpoint(keep.id, 5, 50, b"other", None)
        .await
        .unwrap();

    let latest = store.latest_checkpoint(run.id).await.unwrap().unwrap();
    assert_eq!(latest.meta.id, id2);
    assert_eq!((latest.meta.update_step, latest.meta.env_step), (200, 2000));
    assert_eq!(
        latest.meta.replay_path.as_deref(),
        Some("replay/ckpt-200.bin")
    );
    assert_eq!(latest.meta.bytes, 10_000);
    assert_eq!(latest.learner, new);

    let list = store.list_checkpoints(run.id).await.unwrap();
    assert_eq!(list.iter().map(|c| c.id).collect::<Vec<_>>(), [id1, id2]);
    assert_eq!(
        list.iter().map(|c| c.bytes).collect::<Vec<_>>(),
        [4096, 10_000]
    );
    assert_eq!(list[0].replay_path, None);
    assert_eq!(list[1], latest.meta);

    let row = store.get_run(run.id).await.unwrap();
    assert_eq!(row.last_checkpoint_ms, Some(latest.meta.created_ms));

    assert!(matches!(
        store.save_checkpoint(run.id, 300, 3000, &[], None).await,
        Err(StoreError::Invalid(_))
    ));
    assert_eq!(store.list_checkpoints(run.id).await.unwrap().len(), 2);

    store
        .record_episodes(run.id, &[episode("w", 0, false, 1.0, &[0.0], false)])
        .await
        .unwrap();
    store
        .record_metrics(run.id, 1, 1, &json!({"loss": 1.0}))
        .await
        .unwrap();
    store.delete_run(run.id).await.unwrap();
    assert!(matches!(
        store.get_run(run.id).await,
        Err(StoreError::NotFound(_))
    ));
    for table in ["episodes", "metrics", "checkpoints"] {
        let n: i64 = sqlx::query(&format!("SELECT COUNT(*) FROM {table} WHERE run_id = ?"))
            .bind(run.id)
            .fetch_one(store.pool())
            .await
            .unwrap()
            .get(0);
        assert_eq!(n, 0, "{table} kept rows of the deleted run");
    }
    // The other run's records are untouched.
    let kept = store.latest_checkpoint(keep.id).await.unwrap().unwrap();
    assert_eq!(kept.learner, b"other");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_episode_recording_both_succeed() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("concurrent")).await.unwrap();
    let tasks: Vec<_> = ["w0", "w1"]
        .into_iter()
        .map(|worker| {
            let store = store.clone();
            tokio::spawn(async move {
                let mut new = 0;
                for chunk in 0..20u32 {
                    let batch: Vec<_> = (0..10)
                        .map(|i| {
                            episode(worker, chunk * 10 + i, i % 5 == 0, 1.0, &[0.5], i % 2 == 0)
                        })
                        .collect();
                    new += store.record_episodes(run.id, &batch).await.unwrap();
                    store
                        .update_counters(run.id, u64::from(chunk) * 100, u64::from(chunk))
                        .await
                        .unwrap();
                }
                new
            })
        })
        .collect();
    let mut total = 0;
    for t in tasks {
        total += t.await.unwrap();
    }
    assert_eq!(total, 400);
    let row = store.get_run(run.id).await.unwrap();
    assert_eq!(row.episodes + row.eval_episodes, 400);
    assert_eq!(row.eval_episodes, 80);
    assert_eq!((row.env_steps, row.updates), (1900, 19));
    assert_eq!(store.episodes(run.id, 1000, None).await.unwrap().len(), 400);
}

#[tokio::test]
async fn experiments_link_each_cell_to_one_run_and_list_in_grid_order() {
    use uspc_store::Cell;
    let (_dir, store) = open_temp().await;
    let spec = serde_json::json!({"name": "grid", "seeds": [0, 1]});
    let e = store.upsert_experiment("grid", &spec).await.unwrap();
    let again = store
        .upsert_experiment("grid", &serde_json::json!({"seeds": [0, 1, 2]}))
        .await
        .unwrap();
    assert_eq!(again.id, e.id, "the same experiment, its file updated");
    assert_eq!(again.spec["seeds"], serde_json::json!([0, 1, 2]));
    assert!(store.upsert_experiment(" grid", &spec).await.is_err());

    let cell = |algo: &str, seed: u64| Cell {
        env: "toy-1d".into(),
        algorithm: algo.into(),
        variant: String::new(),
        seed,
    };
    let a = store.create_run(new_run("a")).await.unwrap();
    let b = store.create_run(new_run("b")).await.unwrap();
    store
        .link_experiment_run(e.id, b.id, &cell("td3lag", 1))
        .await
        .unwrap();
    store
        .link_experiment_run(e.id, a.id, &cell("td3lag", 0))
        .await
        .unwrap();
    // Linking again is a no-op; a second run for a taken cell is refused.
    store
        .link_experiment_run(e.id, a.id, &cell("td3lag", 0))
        .await
        .unwrap();
    let c = store.create_run(new_run("c")).await.unwrap();
    let err = store
        .link_experiment_run(e.id, c.id, &cell("td3lag", 0))
        .await;
    assert!(matches!(err, Err(StoreError::AlreadyExists(_))), "{err:?}");

    let runs = store.experiment_runs(e.id).await.unwrap();
    let got: Vec<(u64, &str)> = runs
        .iter()
        .map(|r| (r.cell.seed, r.run.name.as_str()))
        .collect();
    assert_eq!(got, vec![(0, "a"), (1, "b")]);
    assert_eq!(store.list_experiments().await.unwrap().len(), 1);
    assert!(matches!(
        store.experiment("nope").await,
        Err(StoreError::NotFound(_))
    ));
}

#[tokio::test]
async fn shield_interventions_round_trip_and_default_to_none() {
    let (_dir, store) = open_temp().await;
    let run = store.create_run(new_run("shielded")).await.unwrap();
    let plain = episode("w0", 0, true, 1.0, &[0.0], false);
    let shielded = NewEpisode {
        shield: Shielding {
            steps: 100,
            modified: 7,
            distance: 1.75,
        },
        ..episode("w0", 1, true, 2.0, &[0.0], false)
    };
    store
        .record_episodes(run.id, &[plain, shielded])
        .await
        .unwrap();
    let rows = store.episodes(run.id, 10, Some(true)).await.unwrap();
    let (newest, oldest) = (&rows[0].episode.shield, &rows[1].episode.shield);
    assert_eq!(*oldest, Shielding::default());
    assert!(!oldest.shielded() && oldest.modified_share().is_none());
    assert_eq!(newest.steps, 100);
    assert_eq!(newest.modified_share(), Some(0.07));
    assert_eq!(newest.mean_distance(), Some(0.25));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn processes_opening_a_fresh_database_at_once_both_migrate_it() {
    // Two stores are two connection pools, as two processes (a server and an experiment
    // reading its results) would have.
    for round in 0..64 {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fresh.db");
        let (a, b) = tokio::join!(Store::open(&path), Store::open(&path));
        let (a, b) = (a.unwrap_or_else(|e| panic!("round {round}, first: {e}")), b);
        let b = b.unwrap_or_else(|e| panic!("round {round}, second: {e}"));
        let run = a.create_run(new_run("r")).await.unwrap();
        assert_eq!(b.get_run_by_name("r").await.unwrap().id, run.id);
        let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
            .fetch_one(b.pool())
            .await
            .unwrap();
        let sql = std::fs::read_dir("migrations").unwrap().filter(|e| {
            let p = e.as_ref().unwrap().path();
            p.extension().is_some_and(|x| x == "sql")
        });
        assert_eq!(applied as usize, sql.count(), "round {round}");
    }
}
