use candle_core::Device;
use proptest::prelude::*;

use super::*;
use crate::nn::host::{linear, HostLayer};
use crate::nn::Mlp;
use crate::rng::rng_for;
use crate::snapshot::{PolicyHead, PolicySnapshot};

/// A policy that always answers the middle of the box.
fn centred_policy(obs_dim: usize, low: Vec<f32>, high: Vec<f32>) -> PolicySnapshot {
    let d = low.len();
    PolicySnapshot {
        net: HostMlp::new(vec![HostLayer {
            din: obs_dim,
            dout: d,
            w: vec![0.0; obs_dim * d],
            b: vec![0.0; d],
        }])
        .unwrap(),
        head: PolicyHead::Deterministic,
        low,
        high,
        obs_norm: None,
    }
}

fn ssn_head(ssn: HostMlp, threshold_q: f32) -> HeadSnapshot {
    HeadSnapshot {
        kind: SurrogateKind::Ssn,
        members: vec![linear(vec![0.0, 0.0], 0.0)],
        ssn: Some(ssn),
        beta: 2.0,
        eps: 1e-3,
        threshold_q,
    }
}

/// toy-1d's truth as a safe set: S(s, a) = a - 0.5 s, certified iff a <= 0.5 s - margin.
fn toy(bias: f32) -> InferenceSnapshot {
    InferenceSnapshot {
        version: 7,
        obs_dim: 1,
        policy: centred_policy(1, vec![-1.0], vec![1.0]),
        heads: vec![ssn_head(linear(vec![-0.5, 1.0], bias), 0.0)],
    }
}

fn run(snap: &InferenceSnapshot, obs: &[f32], acts: &[f32], opts: &FilterOptions) -> Filtered {
    filter(snap, obs, acts, opts, &mut rng_for(3, 4)).unwrap()
}

#[test]
fn a_certified_proposal_comes_back_unmodified() {
    let f = run(
        &toy(0.0),
        &[0.8, -0.4],
        &[0.2, -0.9],
        &FilterOptions::default(),
    );
    assert_eq!(f.actions, vec![0.2, -0.9]);
    assert_eq!(f.certified, vec![true, true]);
    assert_eq!(f.modified, vec![false, false]);
    assert_eq!(f.distance, vec![0.0, 0.0]);
}

#[test]
fn closest_lands_just_inside_the_boundary_for_each_margin() {
    let cases = [
        ("no margin", 0.4f32, 0.9f32, 0.0f32),
        ("margin 0.1", 0.4, 0.9, 0.1),
        ("negative state", -0.8, 0.5, 0.0),
        ("proposal at the top of the box", 0.0, 1.0, 0.05),
    ];
    for (name, s, a, margin) in cases {
        let opts = FilterOptions {
            margin,
            ..FilterOptions::default()
        };
        let f = run(&toy(0.0), &[s], &[a], &opts);
        let edge = 0.5 * s - margin;
        let got = f.actions[0];
        assert!(f.certified[0] && f.modified[0], "{name}: {f:?}");
        assert!(
            got <= edge && got > edge - 0.01,
            "{name}: {got} vs edge {edge}"
        );
        assert!((f.distance[0] - (a - got)).abs() < 1e-6, "{name}: distance");
        let s_val = f.scores[0].ssn.as_ref().unwrap()[0];
        assert!(s_val <= -margin, "{name}: S {s_val} at the returned action");
    }
}

#[test]
fn safest_returns_a_lower_surrogate_than_closest() {
    let pick = |prefer| {
        let opts = FilterOptions {
            prefer,
            ..FilterOptions::default()
        };
        run(&toy(0.0), &[0.4], &[0.9], &opts)
    };
    let (close, safe) = (pick(Prefer::Closest), pick(Prefer::Safest));
    assert!(close.certified[0] && safe.certified[0]);
    let s = |f: &Filtered| f.scores[0].ssn.as_ref().unwrap()[0];
    assert!(
        s(&safe) < s(&close) - 0.3,
        "safest {safe:?} closest {close:?}"
    );
    assert!(safe.distance[0] > close.distance[0]);
}

#[test]
fn an_all_unsafe_model_certifies_nothing_and_returns_the_least_unsafe_candidate() {
    let obs = [0.5, -0.5, 0.0];
    let f = run(
        &toy(1e6),
        &obs,
        &[0.9, 0.0, -0.3],
        &FilterOptions::default(),
    );
    assert_eq!(f.certified, vec![false; 3]);
    for (r, a) in f.actions.iter().enumerate() {
        // S grows with a: the least-S candidate is far below every proposal.
        assert!(*a < -0.5, "row {r}: {a}");
    }
}

#[test]
fn every_constraint_must_certify_and_ucb_heads_decide_by_their_ucb() {
    // Constraint 1: S = a0 - 0.5 (a0 <= 0.5). Constraint 2: a UCB over two critics that
    // disagree by 0.2 on a1: mean a1, std ~0.141, UCB(beta 1) = a1 + 0.141 <= 0.
    let ucb = HeadSnapshot {
        kind: SurrogateKind::Ucb,
        members: vec![
            linear(vec![0.0, 0.0, 1.0], 0.1),
            linear(vec![0.0, 0.0, 1.0], -0.1),
        ],
        ssn: None,
        beta: 1.0,
        eps: 1e-3,
        threshold_q: 0.0,
    };
    let snap = InferenceSnapshot {
        version: 1,
        obs_dim: 1,
        policy: centred_policy(1, vec![-1.0, -1.0], vec![1.0, 1.0]),
        heads: vec![ssn_head(linear(vec![0.0, 1.0, 0.0], -0.5), 0.0), ucb],
    };
    let f = run(&snap, &[0.0], &[0.9, 0.9], &FilterOptions::default());
    assert!(f.certified[0], "{f:?}");
    let (a0, a1) = (f.actions[0], f.actions[1]);
    assert!(a0 <= 0.5 && a0 > 0.45, "a0 {a0}");
    let edge = -(0.02f32 + 1e-6).sqrt();
    assert!(a1 <= edge && a1 > edge - 0.05, "a1 {a1} vs {edge}");
    assert!(f.scores[1].ucb[0] <= 0.0);
}

#[test]
fn bad_options_and_shapes_are_refused() {
    let snap = toy(0.0);
    let cases: [(&str, FilterOptions, Vec<f32>, Vec<f32>); 5] = [
        (
            "negative margin",
            FilterOptions {
                margin: -1.0,
                ..Default::default()
            },
            vec![0.0],
            vec![0.0],
        ),
        (
            "too many candidates",
            FilterOptions {
                candidates: MAX_CANDIDATES + 1,
                ..Default::default()
            },
            vec![0.0],
            vec![0.0],
        ),
        (
            "too many steps",
            FilterOptions {
                gradient_steps: MAX_GRADIENT_STEPS + 1,
                ..Default::default()
            },
            vec![0.0],
            vec![0.0],
        ),
        ("no observations", FilterOptions::default(), vec![], vec![]),
        (
            "one proposal short",
            FilterOptions::default(),
            vec![0.0, 0.1],
            vec![0.0],
        ),
    ];
    for (name, opts, obs, acts) in cases {
        let r = filter(&snap, &obs, &acts, &opts, &mut rng_for(0, 0));
        assert!(r.is_err(), "case {name}: accepted");
    }
}

/// A random ReLU S network and a 2-D box, for the property test.
fn random_snap(seed: u64, threshold_q: f32) -> InferenceSnapshot {
    let ssn = Mlp::new(&[3, 16, 16, 1], &mut rng_for(seed, 9), &Device::Cpu)
        .unwrap()
        .to_host()
        .unwrap();
    let pol = Mlp::new(&[1, 8, 2], &mut rng_for(seed, 10), &Device::Cpu)
        .unwrap()
        .to_host()
        .unwrap();
    InferenceSnapshot {
        version: 0,
        obs_dim: 1,
        policy: PolicySnapshot {
            net: pol,
            head: PolicyHead::Deterministic,
            low: vec![-1.0, 0.0],
            high: vec![1.0, 2.0],
            obs_norm: None,
        },
        heads: vec![ssn_head(ssn, threshold_q)],
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Whatever the network and the proposals: answers stay in the box, a certified answer
    /// scores within the threshold when scored alone (as a `ScoreAction` call would), a
    /// certified proposal is returned as is, and the distance is the L2 distance.
    #[test]
    fn certified_answers_score_within_the_threshold_alone(
        seed in 0u64..1000,
        threshold in -0.3f32..0.3,
        margin in 0.0f32..0.2,
        rows in proptest::collection::vec((-2.0f32..2.0, -1.0f32..1.0, 0.0f32..2.0), 1..12),
    ) {
        let snap = random_snap(seed, threshold);
        let obs: Vec<f32> = rows.iter().map(|r| r.0).collect();
        let props: Vec<f32> = rows.iter().flat_map(|r| [r.1, r.2]).collect();
        let opts = FilterOptions { margin, ..FilterOptions::default() };
        let f = filter(&snap, &obs, &props, &opts, &mut rng_for(seed, 1)).unwrap();
        for r in 0..rows.len() {
            let a = &f.actions[r * 2..r * 2 + 2];
            prop_assert!((-1.0..=1.0).contains(&a[0]) && (0.0..=2.0).contains(&a[1]));
            let alone = snap.score(&obs[r..r + 1], a, 1).unwrap();
            let s = alone[0].ssn.as_ref().unwrap()[0];
            if f.certified[r] {
                prop_assert!(s <= threshold - margin, "row {} certified at S {}", r, s);
            }
            // Clear of the guard band, the two agree both ways.
            let clear = certified_limit(threshold, margin)
                - GUARD * (1.0 + (threshold - margin).abs());
            if s <= clear {
                prop_assert!(f.certified[r], "row {} S {} is certifiable", r, s);
            }
            let p = &props[r * 2..r * 2 + 2];
            let s_prop = snap.score(&obs[r..r + 1], p, 1).unwrap()[0].ssn.as_ref().unwrap()[0];
            if s_prop <= clear {
                prop_assert_eq!(a, p, "a certified proposal was moved");
            }
            prop_assert!((f.distance[r] - l2(a, p)).abs() < 1e-6);
            prop_assert_eq!(f.modified[r], a != p);
        }
    }
}

/// Three calls gathered into one search: each call's answer is what it gets alone (its own
/// candidate stream, its own rows), up to the float order of the shared passes.
#[test]
fn gathered_calls_get_what_each_gets_alone() {
    let snap = random_snap(11, 0.0);
    let calls: [(&str, Vec<f32>, Vec<f32>); 3] = [
        ("two rows", vec![0.5, -1.5], vec![0.9, 1.9, -0.8, 0.1]),
        ("one row", vec![1.2], vec![0.0, 1.0]),
        (
            "three rows",
            vec![-0.3, 0.8, 1.9],
            vec![0.2, 0.4, -1.0, 2.0, 1.0, 0.0],
        ),
    ];
    let opts = FilterOptions::default();
    let alone: Vec<Filtered> = (calls.iter().enumerate())
        .map(|(c, (_, o, p))| filter(&snap, o, p, &opts, &mut rng_for(5, c as u64)).unwrap())
        .collect();
    // The search itself is under test, not only certified proposals coming back.
    assert!(alone.iter().any(|f| f.modified.contains(&true)));
    let obs: Vec<f32> = calls.iter().flat_map(|c| c.1.clone()).collect();
    let props: Vec<f32> = calls.iter().flat_map(|c| c.2.clone()).collect();
    let mut rngs: Vec<CoreRng> = (0..3).map(|c| rng_for(5, c)).collect();
    let mut shares: Vec<CallRows> = (rngs.iter_mut().zip(&calls))
        .map(|(rng, c)| CallRows {
            rows: c.1.len(),
            rng,
        })
        .collect();
    let all = filter_calls(&snap, &obs, &props, &opts, &mut shares).unwrap();
    let mut first = 0;
    for ((name, o, _), alone) in calls.iter().zip(&alone) {
        let got = all.slice(first..first + o.len());
        first += o.len();
        assert_eq!(got.certified, alone.certified, "{name}");
        assert_eq!(got.modified, alone.modified, "{name}");
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4);
        assert!(
            close(&got.actions, &alone.actions),
            "{name}: {got:?} vs {alone:?}"
        );
        assert!(close(&got.distance, &alone.distance), "{name}");
    }
    // Rows that do not add up are refused.
    let mut rng = rng_for(5, 0);
    let short = &mut [CallRows {
        rows: 2,
        rng: &mut rng,
    }];
    assert!(filter_calls(&snap, &obs, &props, &opts, short).is_err());
}

/// The distance from `x` to the next f32 away from zero.
fn ulp(x: f32) -> f32 {
    let a = x.abs();
    f32::from_bits(a.to_bits() + 1) - a
}

/// The band below the boundary `h - margin` is many ulps of the boundary value wide for every
/// threshold and margin, and stays a small share of it.
#[test]
fn the_guard_band_is_wide_at_the_boundary_for_any_margin() {
    let cases = [
        ("zero threshold, no margin", 0.0f32, 0.0f32),
        ("small threshold and margin", 0.1, 0.05),
        ("zero threshold, margin 1000", 0.0, 1000.0),
        ("negative threshold, margin 1e4", -50.0, 1e4),
        ("threshold 1000, no margin", 1000.0, 0.0),
        ("margin equal to the threshold", 250.0, 250.0),
        ("large threshold, larger margin", 3e5, 7e5),
    ];
    for (name, h, margin) in cases {
        let edge = h - margin;
        let band = edge - certified_limit(h, margin);
        assert!(band >= 16.0 * ulp(edge), "{name}: band {band} at {edge}");
        assert!(
            band <= 2.0 * GUARD * (1.0 + edge.abs()),
            "{name}: band {band} too wide"
        );
    }
}

/// The random S network shifted down by `shift`, so its values sit around `-shift`.
fn shifted_snap(seed: u64, shift: f32) -> InferenceSnapshot {
    let mut snap = random_snap(seed, 0.0);
    let ssn = snap.heads[0].ssn.take().unwrap();
    let mut layers = ssn.layers().to_vec();
    layers.last_mut().unwrap().b[0] -= shift;
    snap.heads[0].ssn = Some(HostMlp::new(layers).unwrap());
    snap
}

/// With a margin of 1000 the boundary value is -1000, where an ulp is 6e-5: a certified answer
/// of a 1-row and a 257-row call still scores within `h - margin` alone and in a 257-row batch.
#[test]
fn certified_answers_hold_with_a_large_margin_at_batch_1_and_257() {
    let (margin, shift) = (1000.0f32, 1000.0f32);
    let snap = shifted_snap(21, shift);
    let mut rng = rng_for(8, 8);
    let n = 257;
    let obs: Vec<f32> = (0..n).map(|i| -2.0 + 4.0 * i as f32 / n as f32).collect();
    let mut props = vec![0f32; n * 2];
    fill_uniform_box(&mut rng, &[-1.0, 0.0], &[1.0, 2.0], &mut props);
    for (name, prefer) in [("closest", Prefer::Closest), ("safest", Prefer::Safest)] {
        let opts = FilterOptions {
            margin,
            prefer,
            ..FilterOptions::default()
        };
        let whole = filter(&snap, &obs, &props, &opts, &mut rng_for(1, 2)).unwrap();
        let batch = snap.score(&obs, &whole.actions, 1).unwrap()[0]
            .ssn
            .clone()
            .unwrap();
        for r in 0..n {
            let one = filter(
                &snap,
                &obs[r..r + 1],
                &props[r * 2..r * 2 + 2],
                &opts,
                &mut rng_for(1, r as u64),
            )
            .unwrap();
            for (call, f, row) in [("257 rows", &whole, r), ("1 row", &one, 0)] {
                if !f.certified[row] {
                    continue;
                }
                let a = &f.actions[row * 2..row * 2 + 2];
                let alone = snap.score(&obs[r..r + 1], a, 1).unwrap()[0]
                    .ssn
                    .as_ref()
                    .unwrap()[0];
                assert!(alone <= -margin, "{name}, {call}, row {r}: alone {alone}");
            }
            if whole.certified[r] {
                assert!(
                    batch[r] <= -margin,
                    "{name}, row {r}: in the batch {}",
                    batch[r]
                );
            }
        }
        assert!(
            whole.certified.iter().any(|&c| c),
            "{name}: nothing certified"
        );
    }
}
