use super::*;
use crate::algo::testing::{filled_buffer, tiny_config, tiny_spec};
use crate::config::LagrangeMethod;

/// Makes a valid batch invalid in one named way.
type Spoil = fn(&mut Batch);

fn learner(algo: Algorithm, seed: u64) -> Td3Learner {
    Td3Learner::new(algo, tiny_config(seed), tiny_spec()).unwrap()
}

fn batches(l: &dyn Learner, buf: &mut ReplayBuffer, count: usize) -> Vec<Batch> {
    (0..count)
        .map(|_| {
            let mut b = Batch::new(buf.dims(), 16);
            l.sample(buf, &mut b).unwrap();
            b
        })
        .collect()
}

#[test]
fn new_refuses_bad_specs_and_configs() {
    let mut spec = tiny_spec();
    spec.cost_limits.pop();
    assert!(
        Td3Learner::new(Algorithm::Td3Lag, tiny_config(1), spec).is_err(),
        "a limit short"
    );
    let mut cfg = tiny_config(1);
    cfg.td3.hidden.clear();
    assert!(
        Td3Learner::new(Algorithm::Td3Lag, cfg, tiny_spec()).is_err(),
        "no hidden layers"
    );
}

#[test]
fn update_refuses_a_batch_of_the_wrong_shape_and_changes_nothing() {
    let mut l = learner(Algorithm::UspcTd3Lag, 3);
    let mut buf = filled_buffer(&l.base.spec, 64);
    let good = batches(&l, &mut buf, 1).remove(0);
    let before = l.to_checkpoint().unwrap();
    let cases: [(&str, Spoil); 4] = [
        ("obs of another width", |b| b.obs.truncate(b.size * 2)),
        ("one cost column", |b| b.costs.truncate(b.size)),
        ("actions one short", |b| {
            b.act.pop();
        }),
        ("no rows", |b| b.size = 0),
    ];
    for (name, spoil) in cases {
        let mut b = good.clone();
        spoil(&mut b);
        assert!(l.update(&b).is_err(), "{name}: accepted");
        assert!(l.td_targets(&b).is_err(), "{name}: td_targets accepted");
        assert_eq!(l.updates(), 0, "{name}: counted an update");
        assert!(
            l.to_checkpoint().unwrap() == before,
            "{name}: state changed"
        );
    }
    assert!(l.update(&good).is_ok(), "the unspoilt batch");
    assert_eq!(l.updates(), 1);
}

/// One update on a buffer of `n` transitions (so `n` env steps collected); the lambdas after.
fn lambdas_after_update_at(l: &mut Td3Learner, n: usize) -> Vec<f64> {
    let mut buf = filled_buffer(&l.base.spec, n);
    let b = batches(&*l, &mut buf, 1).remove(0);
    l.update(&b).unwrap();
    l.lambdas()
}

#[test]
fn lambda_stays_frozen_for_exactly_the_warmup_steps() {
    for method in [LagrangeMethod::Adam, LagrangeMethod::Pid] {
        let mut cfg = tiny_config(9);
        cfg.lagrange.warmup_steps = 5;
        cfg.lagrange.init = 0.25;
        cfg.lagrange.method = method;
        let mut l = Td3Learner::new(Algorithm::Td3Lag, cfg, tiny_spec()).unwrap();
        // Above both limits (5 and 2): lambda rises once it may move.
        l.record_episode_costs(&[30.0, 30.0]).unwrap();
        let start = l.lambdas();
        for n in 1..=5 {
            let got = lambdas_after_update_at(&mut l, n);
            assert_eq!(got, start, "{method:?}: moved after {n} env steps");
        }
        let got = lambdas_after_update_at(&mut l, 6);
        assert!(
            got.iter().zip(&start).all(|(g, s)| g > s),
            "{method:?}: still frozen after 6 env steps: {got:?}"
        );
        assert_eq!(
            l.updates(),
            6,
            "{method:?}: the networks trained throughout"
        );
    }
}

#[test]
fn the_learner_runs_the_configured_method() {
    let mut cfg = tiny_config(10);
    cfg.lagrange.method = LagrangeMethod::Pid;
    cfg.lagrange.pid_ki = 0.01;
    let mut l = Td3Learner::new(Algorithm::Td3Lag, cfg.clone(), tiny_spec()).unwrap();
    let mut want: Vec<Lagrange> = [5.0, 2.0]
        .iter()
        .map(|&h| Lagrange::from_config(&cfg.lagrange, cfg.lagrange.init, h))
        .collect();
    assert_eq!(l.lambdas(), vec![0.0, 0.0], "a PID lambda starts at 0");
    for (i, costs) in [[9.0, 1.0], [12.0, 4.0], [3.0, 0.0]].iter().enumerate() {
        l.record_episode_costs(costs).unwrap();
        for (w, &c) in want.iter_mut().zip(costs) {
            w.record_episode(c);
            w.update();
        }
        let got = lambdas_after_update_at(&mut l, 8);
        let want_l: Vec<f64> = want.iter().map(|w| w.lambda).collect();
        assert_eq!(got, want_l, "update {i}");
    }
    assert!(l.lagrange.iter().all(|m| m.method() == LagrangeMethod::Pid));
}

#[test]
fn episode_costs_need_one_finite_value_per_constraint() {
    let mut l = learner(Algorithm::Td3Lag, 4);
    let cases: [(&str, &[f64]); 3] = [
        ("one value for two constraints", &[1.0]),
        ("three values", &[1.0, 2.0, 3.0]),
        ("NaN", &[1.0, f64::NAN]),
    ];
    for (name, costs) in cases {
        assert!(l.record_episode_costs(costs).is_err(), "{name}: accepted");
    }
    assert!(l.record_episode_costs(&[1.0, 2.0]).is_ok());
}

#[test]
fn the_policy_snapshot_is_deterministic_with_one_output_per_action() {
    let l = learner(Algorithm::Td3, 5);
    let p = l.policy_snapshot().unwrap();
    assert_eq!(p.head, PolicyHead::Deterministic);
    assert!(!p.is_stochastic());
    assert_eq!(p.net.dout(), l.base.spec.act_dim());
    assert_eq!(
        (p.low.as_slice(), p.high.as_slice()),
        (&[-1.0, -2.0][..], &[1.0, 2.0][..])
    );
}

#[test]
fn thresholds_are_the_configured_h_q_of_each_head() {
    let l = learner(Algorithm::UcbTd3Lag, 6);
    let want: Vec<f32> = l
        .base
        .cfg
        .thresholds_q(&l.base.spec.cost_limits, l.base.spec.episode_len)
        .unwrap()
        .iter()
        .map(|&h| h as f32)
        .collect();
    assert_eq!(l.thresholds_q(), want);
    let scores = l.score(&[0.1, 0.2, 0.3], &[0.5, -0.5]).unwrap();
    let from_scores: Vec<f32> = scores.iter().map(|s| s.threshold_q).collect();
    assert_eq!(from_scores, want);
}

#[test]
fn dispatch_through_dyn_learner_gives_the_concrete_answers() {
    for algo in [
        Algorithm::Td3,
        Algorithm::Td3Lag,
        Algorithm::UcbTd3Lag,
        Algorithm::UspcTd3Lag,
    ] {
        let name = algo.name();
        let mut concrete = learner(algo, 8);
        let mut boxed: Box<dyn Learner> = Box::new(learner(algo, 8));
        let mut buf = filled_buffer(&concrete.base.spec, 128);
        let bs = batches(&concrete, &mut buf, 6);
        for (i, b) in bs.iter().enumerate() {
            if i % 2 == 0 {
                let costs = [i as f64 + 3.0, 1.0];
                concrete.record_episode_costs(&costs).unwrap();
                boxed.record_episode_costs(&costs).unwrap();
            }
            let want = concrete.update(b).unwrap();
            assert_eq!(boxed.update(b).unwrap(), want, "{name}: update {i}");
        }
        let dynamic: &dyn Learner = boxed.as_ref();
        assert_eq!(dynamic.algorithm(), concrete.algorithm(), "{name}");
        assert_eq!(dynamic.updates(), 6, "{name}");
        assert_eq!(dynamic.lambdas(), concrete.lambdas(), "{name}");
        assert_eq!(dynamic.thresholds_q(), concrete.thresholds_q(), "{name}");
        assert_eq!(dynamic.flops(), concrete.flops(), "{name}");
        assert_eq!(dynamic.spec(), concrete.spec(), "{name}");
        let (obs, act) = (&bs[0].obs[..6], &bs[0].act[..4]);
        assert_eq!(
            dynamic.score(obs, act).unwrap(),
            concrete.score(obs, act).unwrap(),
            "{name}"
        );
        assert_eq!(
            dynamic.policy_snapshot().unwrap(),
            concrete.policy_snapshot().unwrap(),
            "{name}"
        );
        assert_eq!(
            dynamic.inference_snapshot().unwrap(),
            concrete.inference_snapshot().unwrap(),
            "{name}"
        );
        assert!(
            dynamic.to_checkpoint().unwrap() == concrete.to_checkpoint().unwrap(),
            "{name}: checkpoints differ"
        );
    }
}
