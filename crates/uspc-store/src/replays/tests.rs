use super::*;
use crate::rounds::test_support::store_with_run;

fn replay(run_id: i64, round: u64, episode: u64, pick: ReplayPick, shielded: bool) -> NewReplay {
    let tail = if shielded { "-shielded" } else { "" };
    NewReplay {
        run_id,
        worker_id: "w0".into(),
        round_env_step: round,
        model_version: round / 10,
        episode,
        pick,
        shielded,
        steps: 50,
        reward: 1.5,
        cost: 3.0,
        path: format!("replays/run-{run_id}/{round}-{episode}-{pick}{tail}.json"),
        bytes: 1234,
    }
}

#[test]
fn picks_round_trip_through_their_text() {
    for pick in [ReplayPick::Costliest, ReplayPick::Median] {
        assert_eq!(pick.as_str().parse::<ReplayPick>().unwrap(), pick);
    }
    assert!(matches!(
        "best".parse::<ReplayPick>(),
        Err(StoreError::Invalid(_))
    ));
}

#[tokio::test]
async fn an_insert_reads_back_and_a_duplicate_returns_the_first_row() {
    let (_dir, store, run) = store_with_run().await;
    let r = replay(run, 100, 2, ReplayPick::Costliest, false);
    let (row, new) = store.insert_replay(&r).await.unwrap();
    assert!(new);
    assert_eq!(row.replay, r);
    let mut again = r.clone();
    again.bytes = 99;
    let (dup, new) = store.insert_replay(&again).await.unwrap();
    assert!(!new);
    assert_eq!(dup, row, "the stored row, unchanged");
    assert_eq!(store.replay_count(run).await.unwrap(), 1);
    assert_eq!(store.replay(run, row.id).await.unwrap(), Some(row.clone()));
    assert_eq!(store.replay(run + 1, row.id).await.unwrap(), None);
    // Another worker, shield flag or pick is another replay.
    let mut other = r.clone();
    other.worker_id = "w1".into();
    assert!(store.insert_replay(&other).await.unwrap().1);
    assert!(
        store
            .insert_replay(&replay(run, 100, 2, ReplayPick::Costliest, true))
            .await
            .unwrap()
            .1
    );
    assert!(
        store
            .insert_replay(&replay(run, 100, 2, ReplayPick::Median, false))
            .await
            .unwrap()
            .1
    );
    assert_eq!(store.replay_count(run).await.unwrap(), 4);
}

/// A case's name and how it spoils a good replay.
type Spoil = (&'static str, fn(&mut NewReplay));

#[tokio::test]
async fn bad_replays_and_unknown_runs_are_refused_and_write_nothing() {
    let (_dir, store, run) = store_with_run().await;
    let good = replay(run, 100, 0, ReplayPick::Median, false);
    let cases: [Spoil; 5] = [
        ("empty worker", |r| r.worker_id.clear()),
        ("empty path", |r| r.path = " ".into()),
        ("NaN reward", |r| r.reward = f64::NAN),
        ("infinite cost", |r| r.cost = f64::INFINITY),
        ("step above i64::MAX", |r| r.round_env_step = u64::MAX),
    ];
    for (name, spoil) in cases {
        let mut r = good.clone();
        spoil(&mut r);
        let e = store.insert_replay(&r).await.unwrap_err();
        assert!(matches!(e, StoreError::Invalid(_)), "{name}: {e}");
    }
    let mut unknown = good.clone();
    unknown.run_id = run + 7;
    let e = store.insert_replay(&unknown).await.unwrap_err();
    assert!(matches!(e, StoreError::NotFound(_)), "{e}");
    assert!(matches!(
        store.replays(run + 7).await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.replay_count(run + 7).await,
        Err(StoreError::NotFound(_))
    ));
    assert_eq!(store.replay_count(run).await.unwrap(), 0);
}

#[tokio::test]
async fn replays_list_by_round_then_unshielded_then_costliest() {
    let (_dir, store, run) = store_with_run().await;
    let inserted = [
        replay(run, 200, 1, ReplayPick::Median, false),
        replay(run, 100, 0, ReplayPick::Costliest, true),
        replay(run, 100, 3, ReplayPick::Median, false),
        replay(run, 100, 0, ReplayPick::Costliest, false),
        replay(run, 200, 4, ReplayPick::Costliest, false),
    ];
    for r in &inserted {
        store.insert_replay(r).await.unwrap();
    }
    let listed: Vec<_> = store
        .replays(run)
        .await
        .unwrap()
        .into_iter()
        .map(|row| row.replay)
        .collect();
    let order = [3, 2, 1, 4, 0];
    let want: Vec<_> = order.iter().map(|&i| inserted[i].clone()).collect();
    assert_eq!(listed, want);
}

#[tokio::test]
async fn pruning_keeps_the_newest_rounds_and_returns_the_rest() {
    let (_dir, store, run) = store_with_run().await;
    for round in [300, 100, 200] {
        for pick in [ReplayPick::Costliest, ReplayPick::Median] {
            store
                .insert_replay(&replay(run, round, 1, pick, false))
                .await
                .unwrap();
        }
    }
    assert!(store.prune_replays(run, 0).await.unwrap().is_empty());
    assert!(store.prune_replays(run, 3).await.unwrap().is_empty());
    assert_eq!(store.replay_count(run).await.unwrap(), 6);
    let pruned = store.prune_replays(run, 2).await.unwrap();
    let rounds: Vec<_> = pruned
        .iter()
        .map(|r| (r.replay.round_env_step, r.replay.pick))
        .collect();
    assert_eq!(
        rounds,
        [(100, ReplayPick::Costliest), (100, ReplayPick::Median)]
    );
    let left: Vec<_> = store
        .replays(run)
        .await
        .unwrap()
        .iter()
        .map(|r| r.replay.round_env_step)
        .collect();
    assert_eq!(left, [200, 200, 300, 300]);
    assert!(store.prune_replays(run, 2).await.unwrap().is_empty());
    assert_eq!(store.prune_replays(run, 1).await.unwrap().len(), 2);
    assert_eq!(store.replay_count(run).await.unwrap(), 2);
}

#[tokio::test]
async fn deleting_the_run_deletes_its_replays() {
    let (_dir, store, run) = store_with_run().await;
    store
        .insert_replay(&replay(run, 1, 0, ReplayPick::Median, false))
        .await
        .unwrap();
    store.delete_run(run).await.unwrap();
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM replays")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(n, 0);
}
