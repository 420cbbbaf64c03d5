use super::*;
use crate::rounds::test_support::store_with_run;

fn media(run_id: i64, round: u64, episode: u64) -> NewMedia {
    NewMedia {
        run_id,
        worker_id: "w0".into(),
        round_env_step: round,
        model_version: round / 10,
        episode,
        content_type: "video/mp4".into(),
        steps: 50,
        reward: 1.5,
        cost: 3.0,
        path: format!("media/run-{run_id}/{round}-{episode}.mp4"),
        bytes: 1234,
    }
}

#[tokio::test]
async fn an_insert_reads_back_and_a_duplicate_returns_the_first_row() {
    let (_dir, store, run) = store_with_run().await;
    let m = media(run, 100, 2);
    let (row, new) = store.insert_media(&m).await.unwrap();
    assert!(new);
    assert_eq!(row.media, m);
    let mut again = m.clone();
    again.bytes = 99;
    let (dup, new) = store.insert_media(&again).await.unwrap();
    assert!(!new);
    assert_eq!(dup, row, "the stored row, unchanged");
    assert_eq!(store.media_count(run).await.unwrap(), 1);
    assert_eq!(store.media(run, row.id).await.unwrap(), Some(row.clone()));
    assert_eq!(store.media(run + 1, row.id).await.unwrap(), None);
    let by_key = store.media_by_key(run, "w0", 100, 2).await.unwrap();
    assert_eq!(by_key, Some(row));
    assert_eq!(store.media_by_key(run, "w1", 100, 2).await.unwrap(), None);
}

#[tokio::test]
async fn another_worker_with_the_same_round_and_episode_is_another_row() {
    let (_dir, store, run) = store_with_run().await;
    store.insert_media(&media(run, 10, 0)).await.unwrap();
    let other = NewMedia {
        worker_id: "w1".into(),
        path: "media/other.mp4".into(),
        ..media(run, 10, 0)
    };
    let (_, new) = store.insert_media(&other).await.unwrap();
    assert!(new);
    assert_eq!(store.media_count(run).await.unwrap(), 2);
}

#[tokio::test]
async fn bad_input_and_unknown_runs_write_nothing() {
    let (_dir, store, run) = store_with_run().await;
    let cases: Vec<(&str, NewMedia)> = vec![
        (
            "empty worker",
            NewMedia {
                worker_id: String::new(),
                ..media(run, 1, 0)
            },
        ),
        (
            "empty type",
            NewMedia {
                content_type: " ".into(),
                ..media(run, 1, 0)
            },
        ),
        (
            "empty path",
            NewMedia {
                path: String::new(),
                ..media(run, 1, 0)
            },
        ),
        (
            "nan reward",
            NewMedia {
                reward: f64::NAN,
                ..media(run, 1, 0)
            },
        ),
        (
            "inf cost",
            NewMedia {
                cost: f64::INFINITY,
                ..media(run, 1, 0)
            },
        ),
        (
            "huge round",
            NewMedia {
                round_env_step: u64::MAX,
                ..media(run, 1, 0)
            },
        ),
    ];
    for (what, m) in cases {
        let got = store.insert_media(&m).await;
        assert!(
            matches!(got, Err(StoreError::Invalid(_))),
            "{what}: {got:?}"
        );
    }
    let unknown = store.insert_media(&media(run + 7, 1, 0)).await;
    assert!(
        matches!(unknown, Err(StoreError::NotFound(_))),
        "{unknown:?}"
    );
    assert_eq!(store.media_count(run).await.unwrap(), 0);
    assert!(matches!(
        store.media_list(run + 7).await,
        Err(StoreError::NotFound(_))
    ));
}

#[tokio::test]
async fn lists_by_round_then_episode() {
    let (_dir, store, run) = store_with_run().await;
    for (round, ep) in [(20, 1), (10, 3), (20, 0), (10, 1)] {
        store.insert_media(&media(run, round, ep)).await.unwrap();
    }
    let order: Vec<(u64, u64)> = store
        .media_list(run)
        .await
        .unwrap()
        .iter()
        .map(|r| (r.media.round_env_step, r.media.episode))
        .collect();
    assert_eq!(order, vec![(10, 1), (10, 3), (20, 0), (20, 1)]);
}

#[tokio::test]
async fn prune_keeps_the_newest_rounds_and_returns_the_rest() {
    let (_dir, store, run) = store_with_run().await;
    for round in [10, 20, 30, 40] {
        for ep in [0, 1] {
            store.insert_media(&media(run, round, ep)).await.unwrap();
        }
    }
    assert!(
        store.prune_media(run, 0).await.unwrap().is_empty(),
        "0 keeps all"
    );
    assert!(
        store.prune_media(run, 9).await.unwrap().is_empty(),
        "fewer rounds than kept"
    );
    let pruned = store.prune_media(run, 2).await.unwrap();
    let rounds: Vec<u64> = pruned.iter().map(|r| r.media.round_env_step).collect();
    assert_eq!(rounds, vec![10, 10, 20, 20]);
    let left: Vec<u64> = store
        .media_list(run)
        .await
        .unwrap()
        .iter()
        .map(|r| r.media.round_env_step)
        .collect();
    assert_eq!(left, vec![30, 30, 40, 40]);
    assert_eq!(store.media_count(run).await.unwrap(), 4);
}

#[tokio::test]
async fn deleting_the_run_deletes_its_media() {
    let (_dir, store, run) = store_with_run().await;
    store.insert_media(&media(run, 10, 0)).await.unwrap();
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM media")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert_eq!(n, 1);
    sqlx::query("DELETE FROM runs WHERE id = ?")
        .bind(run)
        .execute(&store.pool)
        .await
        .unwrap();
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM media")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert_eq!(n, 0, "ON DELETE CASCADE");
}
