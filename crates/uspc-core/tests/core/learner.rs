//! The learner: TD targets, ensemble independence, determinism and checkpoint round trips.

use uspc_core::config::Algorithm;
use uspc_core::replay::Batch;
use uspc_core::{Learner, Td3Learner};

use crate::common::{batches, filled_buffer, tiny_config, tiny_spec};

fn run_updates(l: &mut Td3Learner, bs: &[Batch]) {
    for (i, b) in bs.iter().enumerate() {
        if i % 5 == 0 {
            l.record_episode_costs(&vec![(i % 13) as f64 + 10.0; l.spec().num_costs])
                .unwrap();
        }
        l.update(b).unwrap();
    }
}

/// A batch whose transitions are all terminated, or all truncated-only.
fn flagged(batch: &Batch, terminated: bool) -> Batch {
    let mut b = batch.clone();
    b.done.iter_mut().for_each(|d| *d = terminated as u8 as f32);
    b.truncated
        .iter_mut()
        .for_each(|t| *t = (!terminated) as u8 as f32);
    b
}

#[test]
fn termination_stops_bootstrapping_and_truncation_does_not() {
    let spec = tiny_spec(2);
    let mut cfg = tiny_config(3);
    cfg.td3.policy_noise = 0.0; // so the reward target is deterministic
    let mut l = Td3Learner::new(Algorithm::UspcTd3Lag, cfg.clone(), spec.clone()).unwrap();
    let mut buf = filled_buffer(&spec, 200, 1);
    run_updates(&mut l, &batches(&mut buf, 32, 10));
    let batch = batches(&mut buf, 32, 1).remove(0);
    let gamma = cfg.td3.gamma as f32;
    let (q_r, q_c) = l.target_values(&batch.next_obs).unwrap();

    let term = flagged(&batch, true);
    let (y, yc) = l.td_targets(&term).unwrap();
    for i in 0..batch.size {
        assert_eq!(y[i], batch.reward[i], "terminated: reward target is r");
        for (k, members) in yc.iter().enumerate() {
            for m in members {
                assert_eq!(m[i], batch.costs[i * 2 + k], "terminated: cost target is c");
            }
        }
    }

    let trunc = flagged(&batch, false);
    let (y, yc) = l.td_targets(&trunc).unwrap();
    for i in 0..batch.size {
        let want = batch.reward[i] + gamma * q_r[0][i].min(q_r[1][i]);
        assert!(
            (y[i] - want).abs() < 1e-5,
            "truncated bootstraps through min of twins: {} vs {want}",
            y[i]
        );
        for (k, members) in yc.iter().enumerate() {
            for (m, t) in members.iter().enumerate() {
                let want = batch.costs[i * 2 + k] + gamma * q_c[k][m][i];
                assert!(
                    (t[i] - want).abs() < 1e-5,
                    "member {m} bootstraps from its own target"
                );
            }
        }
    }
}

#[test]
fn ensemble_members_get_their_own_different_targets() {
    let spec = tiny_spec(1);
    let mut l = Td3Learner::new(Algorithm::UcbTd3Lag, tiny_config(4), spec.clone()).unwrap();
    let mut buf = filled_buffer(&spec, 200, 2);
    run_updates(&mut l, &batches(&mut buf, 32, 5));
    let batch = flagged(&batches(&mut buf, 32, 1).remove(0), false);
    let (_, yc) = l.td_targets(&batch).unwrap();
    let members = &yc[0];
    assert_eq!(members.len(), 4);
    for a in 0..members.len() {
        for b in a + 1..members.len() {
            let diff: f32 = members[a]
                .iter()
                .zip(&members[b])
                .map(|(x, y)| (x - y).abs())
                .sum();
            assert!(
                diff > 1e-3,
                "members {a} and {b} share a target (diff {diff})"
            );
        }
    }
    // Not the min over members: some member's target exceeds the minimum somewhere.
    let above_min = (0..batch.size).any(|i| {
        let min = members.iter().map(|m| m[i]).fold(f32::INFINITY, f32::min);
        members.iter().any(|m| m[i] > min + 1e-4)
    });
    assert!(above_min);
}

#[test]
fn a_single_member_ensemble_works_and_reports_the_floor_as_std() {
    let spec = tiny_spec(1);
    let mut cfg = tiny_config(5);
    cfg.uspc.ensemble_size = 1;
    let mut l = Td3Learner::new(Algorithm::UspcTd3Lag, cfg.clone(), spec.clone()).unwrap();
    let mut buf = filled_buffer(&spec, 200, 3);
    run_updates(&mut l, &batches(&mut buf, 32, 6));
    let b = batches(&mut buf, 4, 1).remove(0);
    let scores = l.score(&b.obs, &b.act).unwrap();
    let eps = cfg.uspc.std_eps as f32;
    assert!(scores[0].std.iter().all(|s| (s - eps).abs() < 1e-7));
    assert!(scores[0]
        .ssn
        .as_ref()
        .is_some_and(|s| s.iter().all(|v| v.is_finite())));
}

#[test]
fn same_seed_same_weights_and_other_seed_other_weights() {
    let spec = tiny_spec(2);
    let mut buf = filled_buffer(&spec, 300, 4);
    let bs = batches(&mut buf, 32, 12);
    let mut a = Td3Learner::new(Algorithm::UspcTd3Lag, tiny_config(11), spec.clone()).unwrap();
    let mut b = Td3Learner::new(Algorithm::UspcTd3Lag, tiny_config(11), spec.clone()).unwrap();
    let mut c = Td3Learner::new(Algorithm::UspcTd3Lag, tiny_config(12), spec.clone()).unwrap();
    run_updates(&mut a, &bs);
    run_updates(&mut b, &bs);
    run_updates(&mut c, &bs);
    assert!(
        a.to_checkpoint().unwrap() == b.to_checkpoint().unwrap(),
        "same seed, different state"
    );
    assert!(
        a.to_checkpoint().unwrap() != c.to_checkpoint().unwrap(),
        "seed has no effect"
    );
}

#[test]
fn checkpoint_round_trip_continues_bit_exactly() {
    for algo in [
        Algorithm::Td3,
        Algorithm::Td3Lag,
        Algorithm::UcbTd3Lag,
        Algorithm::UspcTd3Lag,
    ] {
        let spec = tiny_spec(2);
        let mut buf = filled_buffer(&spec, 300, 5);
        let first = batches(&mut buf, 32, 7);
        let second = batches(&mut buf, 32, 9);
        let mut straight = Td3Learner::new(algo, tiny_config(21), spec.clone()).unwrap();
        run_updates(&mut straight, &first);
        let saved = straight.to_checkpoint().unwrap();
        run_updates(&mut straight, &second);

        let mut resumed = Td3Learner::from_checkpoint(&saved).unwrap();
        assert_eq!(resumed.updates(), 7);
        assert!(
            resumed.to_checkpoint().unwrap() == saved,
            "restore is exact"
        );
        run_updates(&mut resumed, &second);
        assert!(
            resumed.to_checkpoint().unwrap() == straight.to_checkpoint().unwrap(),
            "{}: resumed run diverged from the uninterrupted one",
            algo.name()
        );
        if algo.constrained() {
            assert!(
                straight.lambdas().iter().any(|&l| l > 0.0),
                "lambdas were exercised"
            );
        }
    }
}

#[test]
fn corrupt_checkpoints_are_errors_not_panics() {
    let spec = tiny_spec(1);
    let l = Td3Learner::new(Algorithm::UspcTd3Lag, tiny_config(1), spec).unwrap();
    let bytes = l.to_checkpoint().unwrap();
    assert!(Td3Learner::from_checkpoint(&bytes[..bytes.len() / 2]).is_err());
    assert!(Td3Learner::from_checkpoint(b"not a checkpoint").is_err());
    let mut flipped = bytes.clone();
    flipped[20] ^= 0xff; // inside the JSON header
    assert!(Td3Learner::from_checkpoint(&flipped).is_err());
}

#[test]
fn mismatched_batches_and_bad_specs_are_rejected() {
    let spec = tiny_spec(1);
    let mut l = Td3Learner::new(Algorithm::Td3Lag, tiny_config(1), spec.clone()).unwrap();
    let mut buf = filled_buffer(&tiny_spec(2), 50, 1);
    let wrong = batches(&mut buf, 8, 1).remove(0);
    assert!(l.update(&wrong).is_err());
    assert_eq!(l.updates(), 0, "a refused batch changes nothing");
    let mut bad = spec.clone();
    bad.act_high = vec![-1.0, 2.0];
    assert!(Td3Learner::new(Algorithm::Td3Lag, tiny_config(1), bad).is_err());
    assert!(l.record_episode_costs(&[f64::NAN]).is_err());
}

#[test]
fn uspc_update_reports_algorithm1_diagnostics() {
    let spec = tiny_spec(1);
    let mut l = Td3Learner::new(Algorithm::UspcTd3Lag, tiny_config(6), spec.clone()).unwrap();
    let mut buf = filled_buffer(&spec, 100, 6);
    let b = batches(&mut buf, 32, 1).remove(0);
    let s = l.update(&b).unwrap();
    let t = s.heads[0].targets.as_ref().expect("ssn targets");
    assert_eq!(t.y.len(), 32);
    assert!(t.y.iter().all(|y| y.is_finite()));
    assert!(t.evaluated_rows >= 32 && t.evaluated_rows <= 32 * 9);
    assert!(s.heads[0].ssn_loss.is_finite() && s.heads[0].critic_loss.is_finite());
}
