use super::super::fixtures::*;
use super::*;
use proptest::prelude::*;

#[test]
fn config_errors() {
    assert!(matches!(ReplayBuffer::new(D, 0, 0), Err(Error::Config(_))));
    for d in [
        ReplayDims { obs_dim: 0, ..D },
        ReplayDims { act_dim: 0, ..D },
        ReplayDims { num_costs: 0, ..D },
    ] {
        assert!(matches!(ReplayBuffer::new(d, 10, 0), Err(Error::Config(_))));
    }
    let huge = ReplayDims {
        obs_dim: usize::MAX / 2,
        ..D
    };
    assert!(matches!(
        ReplayBuffer::new(huge, 10, 0),
        Err(Error::Config(_))
    ));
}

#[test]
fn empty_sample_and_mismatched_batch_are_input_errors() {
    let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
    assert!(b.is_empty());
    let mut batch = Batch::new(&D, 8);
    assert!(matches!(b.sample_into(&mut batch), Err(Error::Input(_))));
    b.push(&tr(&pattern(1, &D))).expect("valid");
    let other = ReplayDims { obs_dim: 4, ..D };
    let mut wrong = Batch::new(&other, 8);
    assert!(matches!(b.sample_into(&mut wrong), Err(Error::Input(_))));
    let mut short = Batch::new(&D, 8);
    short.done.pop();
    assert!(matches!(b.sample_into(&mut short), Err(Error::Input(_))));
    b.sample_into(&mut batch).expect("valid");
    assert_eq!(check_rows(&batch, &D, 1..2), vec![1; 8]);
}

#[test]
fn ring_overwrite_keeps_newest_capacity_items() {
    let b = filled(5, 13, 0);
    assert_eq!(b.len(), 5);
    assert_eq!(b.capacity(), 5);
    assert_eq!(b.total_inserted(), 13);
    let mut stored: Vec<f32> = b.reward.clone();
    stored.sort_by(f32::total_cmp);
    assert_eq!(stored, vec![8.0, 9.0, 10.0, 11.0, 12.0]);
    // Oldest slot is next to be overwritten.
    assert_eq!(b.cursor, 13 % 5);
    assert_eq!(b.reward[b.cursor], 8.0);
}

#[test]
fn sampled_rows_are_real_transitions_and_cover_the_stored_range() {
    let mut b = filled(50, 120, 3);
    let mut batch = Batch::new(&D, 256);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..20 {
        b.sample_into(&mut batch).expect("valid");
        seen.extend(check_rows(&batch, &D, 70..120));
    }
    // Uniform over 50 items with 5120 draws: all of them show up.
    assert_eq!(seen.len(), 50);
}

#[test]
fn done_marks_terminated_only() {
    let mut b = ReplayBuffer::new(D, 8, 1).expect("valid");
    // Row `k` (its reward) with the given end flags.
    let ended = |k: usize, terminated: bool, truncated: bool| {
        let mut o = pattern(k, &D);
        o.terminated = terminated;
        o.truncated = truncated;
        o
    };
    let term = ended(1, true, false);
    let trunc = ended(2, false, true);
    let both = ended(3, true, true);
    let neither = ended(4, false, false);
    b.push_many(&[tr(&term), tr(&trunc), tr(&both), tr(&neither)])
        .expect("valid");
    let mut batch = Batch::new(&D, 400);
    b.sample_into(&mut batch).expect("valid");
    let mut kinds = [0usize; 5];
    for r in 0..batch.size {
        let k = batch.reward[r] as usize;
        kinds[k] += 1;
        let (d, t) = (batch.done[r], batch.truncated[r]);
        match k {
            1 => assert_eq!((d, t), (1.0, 0.0)),
            2 => assert_eq!((d, t), (0.0, 1.0)),
            3 => assert_eq!((d, t), (1.0, 1.0)),
            4 => assert_eq!((d, t), (0.0, 0.0)),
            _ => panic!("unexpected row {k}"),
        }
    }
    assert!(kinds[1..].iter().all(|&c| c > 50), "{kinds:?}");
}

#[test]
fn sampling_is_deterministic_per_seed() {
    let sample = |seed| {
        let mut b = filled(30, 30, seed);
        let mut batch = Batch::new(&D, 64);
        let mut out = Vec::new();
        for _ in 0..3 {
            b.sample_into(&mut batch).expect("valid");
            out.push(batch.clone());
        }
        out
    };
    assert_eq!(sample(7), sample(7));
    assert_ne!(sample(7), sample(8));
}

#[test]
fn push_validates_and_push_many_is_atomic() {
    let mut b = filled(10, 4, 0);
    let good = pattern(100, &D);
    let mut nan = pattern(101, &D);
    nan.next_obs[1] = f32::NAN;
    let mut short = pattern(102, &D);
    short.act.pop();
    let mut inf_r = pattern(103, &D);
    inf_r.reward = f32::INFINITY;
    for bad in [&nan, &short, &inf_r] {
        assert!(matches!(b.push(&tr(bad)), Err(Error::Input(_))));
    }
    let before = (b.len(), b.cursor, b.total_inserted(), b.reward.clone());
    let err = b.push_many(&[tr(&good), tr(&good), tr(&nan)]);
    match err {
        Err(Error::Input(m)) => assert!(m.contains("element 2"), "{m}"),
        other => panic!("expected input error, got {other:?}"),
    }
    assert_eq!(
        (b.len(), b.cursor, b.total_inserted(), b.reward.clone()),
        before
    );
    b.push_many(&[tr(&good), tr(&good)]).expect("valid");
    assert_eq!(b.len(), 6);
    assert_eq!(b.total_inserted(), 6);
}

#[test]
fn memory_matches_raw_bytes() {
    let dims = ReplayDims {
        obs_dim: 28,
        act_dim: 2,
        num_costs: 1,
    };
    let b = ReplayBuffer::new(dims, 100_000, 0).expect("valid");
    let raw = b.raw_bytes();
    // Fields, two flag bytes, and stream id + serial + link slot + link serial.
    assert_eq!(raw, 100_000 * ((2 * 28 + 2 + 1 + 1) * 4 + 2 + 24));
    let mem = b.memory_bytes();
    let ratio = mem as f64 / raw as f64;
    assert!((0.9..=1.1).contains(&ratio), "mem {mem} raw {raw}");
}

#[test]
fn capacity_must_fit_a_u32_link() {
    // Rejected before any allocation.
    assert!(matches!(
        ReplayBuffer::new(D, u32::MAX as usize, 0),
        Err(Error::Config(_))
    ));
}

proptest! {
    #[test]
    fn len_is_min_of_pushed_and_capacity(
        cap in 1usize..40,
        chunks in proptest::collection::vec(0usize..12, 0..20),
    ) {
        let mut b = ReplayBuffer::new(D, cap, 0).expect("valid");
        let mut pushed = 0usize;
        for (i, c) in chunks.iter().enumerate() {
            let owned: Vec<Owned> = (pushed..pushed + c).map(|k| pattern(k, &D)).collect();
            if i % 2 == 0 {
                let ts: Vec<Transition> = owned.iter().map(tr).collect();
                b.push_many(&ts).expect("valid");
            } else {
                for o in &owned {
                    b.push(&tr(o)).expect("valid");
                }
            }
            pushed += c;
            prop_assert_eq!(b.len(), pushed.min(cap));
            prop_assert_eq!(b.total_inserted(), pushed as u64);
        }
        // The stored items are exactly the newest min(pushed, cap) ones.
        let mut stored: Vec<usize> = b.reward[..b.len()].iter().map(|&r| r as usize).collect();
        stored.sort_unstable();
        let want: Vec<usize> = (pushed - pushed.min(cap)..pushed).collect();
        prop_assert_eq!(stored, want);
    }
}
