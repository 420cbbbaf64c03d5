use super::super::fixtures::*;
use super::*;
use proptest::prelude::*;

/// Sample `rows` n-step rows and return, per distinct start id, the row's
/// `(reward, costs, next_obs[0], done, truncated, discount)`.
#[allow(clippy::type_complexity)]
fn nstep_rows(
    b: &mut ReplayBuffer,
    n: usize,
    gamma: f32,
    rows: usize,
) -> std::collections::BTreeMap<usize, (f32, [f32; 2], f32, f32, f32, f32)> {
    let mut batch = Batch::new(&D, rows);
    b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
    let mut out = std::collections::BTreeMap::new();
    for r in 0..rows {
        let id = batch.obs[r * D.obs_dim] as usize;
        let row = (
            batch.reward[r],
            [batch.costs[r * 2], batch.costs[r * 2 + 1]],
            batch.next_obs[r * D.obs_dim],
            batch.done[r],
            batch.truncated[r],
            batch.discount[r],
        );
        // The same start always yields the same row, and obs/act are the start's.
        assert_eq!(&batch.act[r * 2..r * 2 + 2], &[-(id as f32), 1.0]);
        if let Some(prev) = out.insert(id, row) {
            assert_eq!(prev, row, "start {id}");
        }
    }
    out
}

#[test]
fn nstep_accumulates_discounted_rewards_and_costs() {
    let mut b = ReplayBuffer::new(D, 16, 5).expect("valid");
    for (t, r) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
        b.push(&tr(&step(t, 0, r, false, false))).expect("valid");
    }
    let rows = nstep_rows(&mut b, 3, 0.5, 200);
    let r0 = 1.0 + 0.5 * 2.0 + 0.25 * 3.0;
    assert_eq!(r0, 2.75);
    assert_eq!(rows[&0], (r0, [2.0 * r0, -r0], 2.5, 0.0, 0.0, 0.125));
    let r1 = 2.0 + 0.5 * 3.0 + 0.25 * 4.0;
    assert_eq!(rows[&1], (r1, [2.0 * r1, -r1], 3.5, 0.0, 0.0, 0.125));
    // Near the end of the stored stream the walk is cut short by the missing successor.
    let r2 = 3.0 + 0.5 * 4.0;
    assert_eq!(rows[&2], (r2, [2.0 * r2, -r2], 3.5, 0.0, 0.0, 0.25));
    assert_eq!(rows[&3], (4.0, [8.0, -4.0], 3.5, 0.0, 0.0, 0.5));
    assert_eq!(rows.len(), 4);
}

#[test]
fn termination_and_truncation_stop_the_walk() {
    for (terminated, truncated) in [(true, false), (false, true)] {
        let mut b = ReplayBuffer::new(D, 16, 9).expect("valid");
        // Episode ending after 2 steps, then the next episode of the same stream.
        b.push(&tr(&step(0, 0, 1.0, false, false))).expect("valid");
        b.push(&tr(&step(1, 0, 2.0, terminated, truncated)))
            .expect("valid");
        for t in 2..5 {
            b.push(&tr(&step(t, 0, 8.0, false, false))).expect("valid");
        }
        let rows = nstep_rows(&mut b, 3, 0.5, 300);
        let done = f32::from(u8::from(terminated));
        let trunc = f32::from(u8::from(truncated));
        assert_eq!(rows[&0], (2.0, [4.0, -2.0], 1.5, done, trunc, 0.25));
        assert_eq!(rows[&1], (2.0, [4.0, -2.0], 1.5, done, trunc, 0.5));
        // The next episode walks normally.
        assert_eq!(
            rows[&2],
            (8.0 + 4.0 + 2.0, [28.0, -14.0], 4.5, 0.0, 0.0, 0.125)
        );
    }
}

#[test]
fn interleaved_streams_never_mix() {
    let mut b = ReplayBuffer::new(D, 64, 2).expect("valid");
    // Stream 0 has rewards 1..=6, stream 1 has rewards 100..=600; alternately pushed, half
    // through push_many_stream and half through push_stream (and stream 0 through push).
    let owned: Vec<(u32, Owned)> = (0..12)
        .map(|k| {
            let s = (k % 2) as u32;
            let r = (k / 2 + 1) as f32 * if s == 0 { 1.0 } else { 100.0 };
            (s, step(k, s, r, false, false))
        })
        .collect();
    let (first, second) = owned.split_at(6);
    let items: Vec<(u32, Transition)> = first.iter().map(|(s, o)| (*s, tr(o))).collect();
    b.push_many_stream(&items).expect("valid");
    for (s, o) in second {
        if *s == 0 {
            b.push(&tr(o)).expect("valid");
        } else {
            b.push_stream(*s, &tr(o)).expect("valid");
        }
    }
    let rows = nstep_rows(&mut b, 3, 0.5, 600);
    assert_eq!(rows.len(), 12);
    for (&id, &(r, c, next, done, trunc, disc)) in &rows {
        let s = id % 2;
        let scale = if s == 0 { 1.0 } else { 100.0 };
        let t = (id / 2) as f32 + 1.0;
        // Steps available in this stream from t (6 per stream), at most 3.
        let m = (7 - (id / 2 + 1)).min(3);
        let want: f32 = (0..m)
            .map(|k| 0.5f32.powi(k as i32) * (t + k as f32) * scale)
            .sum();
        assert_eq!(r, want, "start {id}");
        assert_eq!(c, [2.0 * want, -want]);
        // next_obs is the same stream's transition m - 1 steps later.
        assert_eq!(next, (id + 2 * (m - 1)) as f32 + 0.5, "start {id}");
        assert_eq!((done, trunc), (0.0, 0.0));
        assert_eq!(disc, 0.5f32.powi(m as i32));
    }
}

#[test]
fn ring_overwrite_never_links_into_a_replaced_slot() {
    let mut b = ReplayBuffer::new(D, 4, 3).expect("valid");
    b.push_stream(1, &tr(&step(0, 1, 100.0, false, false)))
        .expect("valid");
    for k in 1..5 {
        // k = 4 overwrites slot 0, which held stream 1's newest transition.
        b.push_stream(0, &tr(&step(k, 0, k as f32, false, false)))
            .expect("valid");
    }
    // Stream 1 continues: its predecessor is gone, so nothing links to it, and in particular
    // the stream-0 transition now in slot 0 must not.
    b.push_stream(1, &tr(&step(5, 1, 200.0, false, false)))
        .expect("valid");
    assert_eq!(b.next_in_stream[0], NO_LINK);
    let rows = nstep_rows(&mut b, 3, 0.5, 300);
    assert_eq!(rows.keys().copied().collect::<Vec<_>>(), vec![2, 3, 4, 5]);
    assert_eq!(rows[&4], (4.0, [8.0, -4.0], 4.5, 0.0, 0.0, 0.5));
    assert_eq!(rows[&5], (200.0, [400.0, -200.0], 5.5, 0.0, 0.0, 0.5));
    assert_eq!(rows[&2].0, 2.0 + 1.5 + 1.0);

    // A link whose target slot no longer carries the recorded serial stops the walk (the
    // check that guards against stale links, exercised directly).
    let from = 2; // slot of id 2, linked to id 3 in slot 3
    assert_eq!(b.next_in_stream[from], 3);
    b.next_serial[from] += 4;
    let rows = nstep_rows(&mut b, 3, 0.5, 300);
    assert_eq!(rows[&2], (2.0, [4.0, -2.0], 2.5, 0.0, 0.0, 0.5));
}

#[test]
fn nstep_with_n_one_equals_sample_into() {
    let mut a = filled(40, 97, 11);
    let mut b = filled(40, 97, 11);
    let mut ba = Batch::new(&D, 128);
    let mut bb = Batch::new(&D, 128);
    for _ in 0..4 {
        a.sample_into(&mut ba).expect("valid");
        b.sample_nstep_into(&mut bb, 1, 0.99).expect("valid");
        assert!(bb.discount.iter().all(|&g| g == 0.99));
        // sample_into leaves discount alone.
        assert!(ba.discount.iter().all(|&g| g == 0.0));
        let mut bb_cmp = bb.clone();
        bb_cmp.discount = ba.discount.clone();
        assert_eq!(ba, bb_cmp);
        check_rows(&ba, &D, 57..97);
    }
    // Deeper walks consume the RNG identically: the start rows stay in step.
    a.sample_into(&mut ba).expect("valid");
    b.sample_nstep_into(&mut bb, 4, 0.9).expect("valid");
    assert_eq!(ba.obs, bb.obs);
    assert_eq!(ba.act, bb.act);
}

#[test]
fn nstep_argument_errors() {
    let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
    let mut batch = Batch::new(&D, 8);
    assert!(matches!(
        b.sample_nstep_into(&mut batch, 2, 0.9),
        Err(Error::Input(_))
    ));
    b.push(&tr(&step(0, 0, 1.0, false, false))).expect("valid");
    for (n, g) in [(0, 0.9), (2, f32::NAN), (2, 1.5), (2, -0.1)] {
        assert!(matches!(
            b.sample_nstep_into(&mut batch, n, g),
            Err(Error::Input(_))
        ));
    }
    let mut short = Batch::new(&D, 8);
    short.discount.pop();
    assert!(matches!(
        b.sample_nstep_into(&mut short, 2, 0.9),
        Err(Error::Input(_))
    ));
    // The 1-step sampler does not need `discount`.
    b.sample_into(&mut short).expect("valid");
    b.sample_nstep_into(&mut batch, 2, 1.0).expect("valid");
    assert_eq!(batch.discount, vec![1.0; 8]);
    // A huge horizon just walks what is there.
    b.sample_nstep_into(&mut batch, usize::MAX, 0.5)
        .expect("valid");
    assert_eq!(batch.discount, vec![0.5; 8]);
}

#[test]
fn push_many_stream_is_atomic() {
    let mut b = ReplayBuffer::new(D, 8, 0).expect("valid");
    let good = step(0, 3, 1.0, false, false);
    let mut bad = step(1, 3, 1.0, false, false);
    bad.costs[0] = f32::INFINITY;
    match b.push_many_stream(&[(3, tr(&good)), (4, tr(&bad))]) {
        Err(Error::Input(m)) => assert!(m.contains("element 1"), "{m}"),
        other => panic!("expected input error, got {other:?}"),
    }
    assert!(b.is_empty());
    assert!(b.last_in_stream.is_empty());
    assert!(matches!(b.push_stream(3, &tr(&bad)), Err(Error::Input(_))));
    assert!(b.last_in_stream.is_empty());
    b.push_many_stream(&[(3, tr(&good)), (3, tr(&good))])
        .expect("valid");
    assert_eq!((b.stream[0], b.stream[1]), (3, 3));
    assert_eq!((b.serial[0], b.serial[1]), (0, 1));
    assert_eq!((b.next_in_stream[0], b.next_serial[0]), (1, 1));
    assert_eq!(b.last_in_stream.get(&3), Some(&(1, 1)));
}

#[test]
fn stream_map_drops_overwritten_entries_when_large() {
    let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
    let o = step(0, 0, 1.0, false, false);
    for s in 0..100 {
        b.push_stream(s, &tr(&o)).expect("valid");
        assert!(b.last_in_stream.len() <= 8);
    }
    // The newest streams are still linkable.
    b.push_stream(99, &tr(&o)).expect("valid");
    assert_eq!(b.next_in_stream[99 % 4], 100 % 4);
}

proptest! {
    #[test]
    fn nstep_rows_match_a_reference_walk(
        cap in 1usize..24,
        pushes in proptest::collection::vec((0u32..3, 0u8..8), 1..70),
        n in 1usize..6,
        seed in 0u64..1000,
    ) {
        let gamma = 0.75f32;
        let owned: Vec<(u32, Owned)> = pushes
            .iter()
            .enumerate()
            .map(|(k, &(s, f))| (s, step(k, s, (k % 7) as f32 - 2.0, f == 0, f == 1)))
            .collect();
        let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
        for (s, o) in &owned {
            b.push_stream(*s, &tr(o)).expect("valid");
        }
        let total = owned.len();
        let oldest = total - total.min(cap);
        let mut batch = Batch::new(&D, 64);
        b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
        for r in 0..batch.size {
            let k = batch.obs[r * D.obs_dim] as usize;
            prop_assert!((oldest..total).contains(&k));
            // Reference: follow the next push of the same stream.
            let (s, first) = &owned[k];
            let (mut rew, mut c) = (first.reward, first.costs.clone());
            let (mut g, mut j) = (1.0f32, k);
            for _ in 1..n {
                let cur = &owned[j].1;
                if cur.terminated || cur.truncated {
                    break;
                }
                let Some(nx) = (j + 1..total).find(|&q| owned[q].0 == *s) else { break };
                g *= gamma;
                rew += g * owned[nx].1.reward;
                for (ci, x) in c.iter_mut().zip(&owned[nx].1.costs) {
                    *ci += g * x;
                }
                j = nx;
            }
            let last = &owned[j].1;
            prop_assert_eq!(batch.reward[r], rew);
            prop_assert_eq!(&batch.costs[r * 2..r * 2 + 2], &c[..]);
            prop_assert_eq!(&batch.next_obs[r * 3..r * 3 + 3], &last.next_obs[..]);
            prop_assert_eq!(batch.done[r], f32::from(u8::from(last.terminated)));
            prop_assert_eq!(batch.truncated[r], f32::from(u8::from(last.truncated)));
            prop_assert_eq!(batch.discount[r], g * gamma);
        }
        // And a save/restore keeps the walk identical.
        let mut c = ReplayBuffer::from_safetensors(&b.to_safetensors().expect("ser"))
            .expect("restore");
        let mut bb = batch.clone();
        b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
        c.sample_nstep_into(&mut bb, n, gamma).expect("valid");
        prop_assert_eq!(batch, bb);
    }
}
