//! `apply`'s all-or-nothing rule on a real run state (toy-1d's shapes), no server.

use super::apply;
use crate::proto::TransitionBatch;
use crate::service::run::LiveRun;
use crate::service::testutil::live_run;

/// `n` transitions of episode `ep`, the last one ending it when `end`.
fn batch(ep: u64, n: usize, end: bool) -> TransitionBatch {
    let mut terminated = vec![false; n];
    if end {
        terminated[n - 1] = true;
    }
    // Per test thread: each test's batches are numbered 1, 2, 3, ... (gaps are refused).
    thread_local!(static SEQ: std::cell::Cell<u64> = const { std::cell::Cell::new(0) });
    TransitionBatch {
        run: "r".into(),
        worker_id: "w".into(),
        seq: SEQ.with(|s| {
            s.set(s.get() + 1);
            s.get()
        }),
        episode_id: vec![ep; n],
        obs: vec![0.5; n],
        action: vec![0.25; n],
        reward: vec![1.0; n],
        costs: vec![0.5; n],
        next_obs: vec![0.5; n],
        terminated,
        truncated: vec![false; n],
        eval: vec![],
        model_version: None,
        ..Default::default()
    }
}

/// A live run that has applied `b`, and `b`.
fn run_after(b: TransitionBatch) -> (LiveRun, TransitionBatch) {
    let run = live_run();
    apply(&run, &b).unwrap();
    (run, b)
}

/// Everything `apply` may change, for before/after comparisons.
fn state(run: &LiveRun) -> (u64, usize, usize, u32, u64, u64, usize) {
    let d = run.lock_ingest();
    (
        d.env_steps,
        d.buffer.len(),
        d.open.len(),
        d.next_stream,
        d.stats.train,
        d.stats.eval,
        d.pending_costs.len(),
    )
}

#[test]
fn a_good_batch_is_stored_and_its_episodes_accounted() {
    let run = live_run();
    let a = apply(&run, &batch(7, 2, false)).unwrap();
    assert_eq!((a.accepted, a.env_steps, a.finished.len()), (2, 2, 0));
    let a = apply(&run, &batch(7, 1, true)).unwrap();
    assert_eq!((a.accepted, a.env_steps), (1, 3));
    let ep = &a.finished[0];
    assert_eq!(
        (ep.length, ep.reward, ep.costs.clone()),
        (3, 3.0, vec![1.5])
    );
    assert!(ep.violated, "1.5 > limit 0.1");
    assert_eq!(state(&run), (3, 3, 0, 1, 1, 0, 1));
}

#[test]
fn evaluation_rows_are_accounted_but_never_learned_from() {
    let run = live_run();
    let mut b = batch(1, 2, true);
    b.eval = vec![true, true];
    let a = apply(&run, &b).unwrap();
    assert_eq!((a.accepted, a.env_steps, a.finished.len()), (2, 0, 1));
    assert!(a.finished[0].eval);
    let (steps, replay, _, _, train, eval, pending) = state(&run);
    assert_eq!((steps, replay, train, eval, pending), (0, 0, 0, 1, 0));
}

#[test]
fn every_bad_batch_is_refused_and_changes_nothing() {
    type Edit = fn(&mut TransitionBatch);
    let cases: Vec<(&str, Edit, &str)> = vec![
        ("no transitions", |b| b.episode_id.clear(), "no transitions"),
        ("no worker id", |b| b.worker_id.clear(), "worker_id"),
        ("short obs", |b| b.obs.truncate(2), "obs has"),
        ("long next_obs", |b| b.next_obs.push(0.0), "next_obs has"),
        ("short action", |b| b.action.truncate(1), "action has"),
        ("short reward", |b| b.reward.truncate(1), "reward has"),
        ("long costs", |b| b.costs.push(0.0), "costs has"),
        (
            "short terminated",
            |b| b.terminated.truncate(1),
            "terminated has",
        ),
        (
            "short truncated",
            |b| b.truncated.truncate(1),
            "truncated has",
        ),
        ("ragged eval", |b| b.eval = vec![true], "eval has"),
        ("nan obs", |b| b.obs[1] = f32::NAN, "obs[1] is not finite"),
        ("inf reward", |b| b.reward[0] = f32::INFINITY, "reward[0]"),
        ("nan cost", |b| b.costs[2] = f32::NAN, "costs[2]"),
        (
            "action outside the box",
            |b| b.action[2] = 1.5,
            "action[2] = 1.5",
        ),
        (
            "an episode ended twice",
            |b| b.truncated[1] = true,
            "row 2 continues episode 1 after row 1",
        ),
    ];
    let (run, _) = run_after(batch(1, 2, false));
    let before = state(&run);
    let mut failures = Vec::new();
    for (name, edit, needle) in cases {
        let mut b = batch(1, 3, true);
        edit(&mut b);
        match apply(&run, &b) {
            Ok(_) => failures.push(format!("{name}: accepted")),
            Err(e) if !e.to_string().contains(needle) => {
                failures.push(format!("{name}: {e:?} lacks {needle:?}"))
            }
            Err(_) => {}
        }
        if state(&run) != before {
            failures.push(format!("{name}: changed the run"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn a_batch_split_differently_gives_the_same_state() {
    let (one, two) = (live_run(), live_run());
    apply(&one, &batch(4, 3, true)).unwrap();
    for (n, end) in [(1, false), (1, false), (1, true)] {
        apply(&two, &batch(4, n, end)).unwrap();
    }
    assert_eq!(state(&one), state(&two));
}

#[test]
fn a_resent_seq_is_acked_as_a_duplicate_and_changes_nothing() {
    let (run, b) = run_after(batch(3, 2, true));
    let before = state(&run);
    let again = apply(&run, &b).unwrap();
    assert!(again.duplicate);
    assert_eq!((again.accepted, again.finished.len()), (0, 0));
    assert_eq!(state(&run), before, "nothing applied twice");
    let mut zero = batch(4, 1, true);
    zero.seq = 0;
    assert!(apply(&run, &zero).is_err(), "seq 0 is refused");
}

#[test]
fn a_batch_that_skips_seqs_is_refused_and_changes_nothing() {
    let (run, first) = run_after(batch(1, 1, true));
    let before = state(&run);
    let mut ahead = batch(2, 1, true);
    ahead.seq = first.seq + 2;
    let e = apply(&run, &ahead).unwrap_err();
    assert!(
        matches!(&e, crate::service::error::ServiceError::FailedPrecondition(m)
            if m.contains(&format!("send batches {} to {} first", first.seq + 1, first.seq + 1))),
        "{e:?}"
    );
    assert_eq!(state(&run), before);
    ahead.seq = first.seq + 1;
    assert!(
        !apply(&run, &ahead).unwrap().duplicate,
        "the next seq is taken"
    );
}

#[test]
fn a_gap_the_worker_gave_up_on_is_taken_and_its_seqs_are_spent() {
    let (run, first) = run_after(batch(1, 1, true));
    let mut after = batch(2, 1, true);
    after.seq = first.seq + 2;
    after.after_given_up = true;
    assert!(!apply(&run, &after).unwrap().duplicate);
    let mut late = batch(3, 1, true);
    late.seq = first.seq + 1;
    assert!(apply(&run, &late).unwrap().duplicate, "never applied");
}

#[test]
fn a_duplicate_another_stream_applied_waits_for_the_originals_log_record() {
    let run = live_run();
    let b = batch(1, 2, true);
    let original = apply(&run, &b).unwrap();
    // The worker's resend, on a new stream, arriving while the original is still being
    // flushed: its ack must wait for the same record.
    let again = apply(&run, &b).unwrap();
    assert!(again.duplicate);
    assert!(
        again.lsn >= original.lsn && original.lsn.is_some(),
        "{:?} < {:?}",
        again.lsn,
        original.lsn
    );
}

#[test]
fn replaying_the_log_rebuilds_the_state_exactly() {
    let run = live_run();
    for (ep, n, end) in [(1, 2, false), (2, 1, true), (1, 2, true), (3, 1, false)] {
        apply(&run, &batch(ep, n, end)).unwrap();
    }
    let (want, spec) = (state(&run), run.plan.spec.clone());
    // Replay a copy of the run's log into a second, empty run's state.
    let dir = tempfile::tempdir().unwrap();
    let fresh = live_run();
    let mut data = fresh.lock_ingest();
    for e in std::fs::read_dir(run.wal.dir()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    let fs = std::sync::Arc::new(uspc_wal::vfs::OsFs);
    let r = crate::service::durable::replay(fs, dir.path(), 1, &mut data, &spec).unwrap();
    assert_eq!(r.batches, 4);
    drop(data);
    assert_eq!(state(&fresh), want);
}

mod properties {
    use proptest::prelude::*;
    use prost::Message;

    use super::*;
    use crate::service::ingest::validate;

    fn floats() -> impl Strategy<Value = f32> {
        prop_oneof![
            8 => -2.0f32..2.0,
            1 => Just(f32::NAN),
            1 => Just(f32::INFINITY),
        ]
    }

    /// A batch whose every column has an arbitrary length and arbitrary values.
    fn any_batch() -> impl Strategy<Value = TransitionBatch> {
        let col = |n| prop::collection::vec(floats(), 0..n);
        let flags = |n| prop::collection::vec(any::<bool>(), 0..n);
        (
            (prop::collection::vec(0u64..4, 0..5), col(6), col(6), col(6)),
            (col(6), col(6), flags(5), flags(5), flags(5)),
            (0u64..3, "[a-z]{0,3}"),
        )
            .prop_map(
                |(
                    (ids, obs, action, reward),
                    (costs, next_obs, term, trunc, eval),
                    (seq, worker),
                )| {
                    TransitionBatch {
                        run: "r".into(),
                        worker_id: worker,
                        seq,
                        episode_id: ids,
                        obs,
                        action,
                        reward,
                        costs,
                        next_obs,
                        terminated: term,
                        truncated: trunc,
                        eval,
                        ..Default::default()
                    }
                },
            )
    }

    /// What the proto and toy-1d's spec (obs 1, action 1 in [-1, 1], one cost) demand.
    fn well_formed(b: &TransitionBatch) -> bool {
        let n = b.episode_id.len();
        let all_finite = [&b.obs, &b.action, &b.reward, &b.costs, &b.next_obs]
            .iter()
            .all(|c| c.iter().all(|x| x.is_finite()));
        n > 0
            && !b.worker_id.is_empty()
            && b.seq > 0
            && [
                b.obs.len(),
                b.action.len(),
                b.reward.len(),
                b.costs.len(),
                b.next_obs.len(),
            ]
            .iter()
            .all(|&l| l == n)
            && b.terminated.len() == n
            && b.truncated.len() == n
            && (b.eval.is_empty() || b.eval.len() == n)
            && all_finite
            && b.action.iter().all(|a| (-1.0..=1.0).contains(a))
            && no_row_after_its_episodes_end(b)
    }

    /// Stated independently of `validate`: for every pair of rows of one episode (id and eval
    /// flag), the earlier one does not end it.
    fn no_row_after_its_episodes_end(b: &TransitionBatch) -> bool {
        let n = b.episode_id.len();
        let eval = |i: usize| b.eval.get(i).copied().unwrap_or(false);
        (0..n).all(|i| {
            let ends = b.terminated[i] || b.truncated[i];
            !ends || (i + 1..n).all(|j| b.episode_id[j] != b.episode_id[i] || eval(j) != eval(i))
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        /// Validation accepts exactly the well-formed batches, and a refused batch changes
        /// nothing.
        #[test]
        fn validation_accepts_exactly_the_well_formed(b in any_batch()) {
            let run = live_run();
            let before = state(&run);
            let ok = validate(&b, &run.plan.spec).is_ok();
            prop_assert_eq!(ok, well_formed(&b));
            match apply(&run, &b) {
                Ok(a) => prop_assert_eq!(a.accepted as usize, b.episode_id.len()),
                Err(_) => prop_assert_eq!(state(&run), before),
            }
        }

        /// Arbitrary bytes never panic the decoder or the checks behind it.
        #[test]
        fn arbitrary_bytes_decode_or_fail_cleanly(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
            if let Ok(b) = TransitionBatch::decode(bytes.as_slice()) {
                let run = live_run();
                let _ = apply(&run, &b);
            }
        }

        /// A well-formed batch survives its own encoding cut anywhere: the prefix decodes to
        /// an error or to some batch, never to a panic.
        #[test]
        fn truncated_encodings_fail_cleanly(b in any_batch(), cut in any::<prop::sample::Index>()) {
            let bytes = b.encode_to_vec();
            let cut = cut.index(bytes.len() + 1);
            if let Ok(partial) = TransitionBatch::decode(&bytes[..cut]) {
                let _ = validate(&partial, &live_run().plan.spec);
            }
        }
    }
}
