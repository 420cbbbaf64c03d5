//! The on-policy family against its definitions: the Fisher-vector product against finite
//! differences of the KL's gradient, each algorithm's epoch update, checkpoints and snapshots.

use candle_core::{Device, Tensor};

use super::actor::{kl_mean_all, OnPolicyActor};
use super::rollout::{Rollout, RolloutBuilder};
use super::OnPolicyLearner;
use crate::algo::testing::{tiny_config, tiny_spec};
use crate::algo::Learner;
use crate::config::{Algorithm, Config};
use crate::nn::tensor2;
use crate::problem::ProblemSpec;
use crate::replay::{ReplayDims, Transition};
use crate::rng::{fill_normal, rng_for};

const ON_POLICY: [Algorithm; 4] = [
    Algorithm::Ppo,
    Algorithm::PpoLag,
    Algorithm::CppoPid,
    Algorithm::Cpo,
];

fn one_cost_spec() -> ProblemSpec {
    ProblemSpec {
        num_costs: 1,
        cost_limits: vec![2.0],
        ..tiny_spec()
    }
}

fn config(seed: u64) -> Config {
    let mut c = tiny_config(seed);
    c.onpolicy.hidden = vec![16, 16];
    c.onpolicy.steps_per_epoch = 96;
    c.onpolicy.update_iters = 3;
    c.onpolicy.batch_size = 32;
    c
}

/// A fresh learner of `algo` on `one_cost_spec()` with `config(seed)`, and that spec.
fn learner(algo: Algorithm, seed: u64) -> (OnPolicyLearner, ProblemSpec) {
    let spec = one_cost_spec();
    let l = OnPolicyLearner::new(algo, config(seed), spec.clone()).unwrap();
    (l, spec)
}

/// `n` transitions of two interleaved environments, episodes of 10 steps, cost where the
/// first action is positive.
fn rollout(spec: &ProblemSpec, n: usize, seed: u64) -> Rollout {
    let dims = ReplayDims {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim(),
        num_costs: spec.num_costs,
    };
    let mut rng = rng_for(seed, 99);
    let mut b = RolloutBuilder::new(dims);
    for i in 0..n {
        let mut obs = vec![0f32; spec.obs_dim];
        let mut act = vec![0f32; spec.act_dim()];
        fill_normal(&mut rng, &mut obs);
        fill_normal(&mut rng, &mut act);
        for (a, (l, h)) in act.iter_mut().zip(spec.act_low.iter().zip(&spec.act_high)) {
            *a = a.clamp(*l, *h);
        }
        let costs = vec![(act[0] > 0.0) as u8 as f32; spec.num_costs];
        let next: Vec<f32> = obs.iter().map(|x| x * 0.9).collect();
        let t = Transition {
            obs: &obs,
            act: &act,
            reward: -act.iter().map(|a| a * a).sum::<f32>(),
            costs: &costs,
            next_obs: &next,
            terminated: false,
            truncated: (i / 2) % 10 == 9,
        };
        b.push((i % 2) as u32, &t).unwrap();
    }
    b.take()
}

#[test]
fn the_fisher_vector_product_matches_finite_differences_of_the_kl_gradient() {
    let dev = Device::Cpu;
    let actor = OnPolicyActor::new(3, &[5, 4], 2, &mut rng_for(3, 1), &dev).unwrap();
    actor
        .log_std
        .set(&Tensor::new(&[-0.3f32, 0.4], &dev).unwrap())
        .unwrap();
    let mut xs = vec![0f32; 7 * 3];
    fill_normal(&mut rng_for(4, 1), &mut xs);
    let obs = tensor2(&xs, 7, 3, &dev).unwrap();
    let old = actor.dist_detached(&obs).unwrap();
    let theta = actor.flat_params().unwrap();
    let mut vf = vec![0f32; theta.len()];
    fill_normal(&mut rng_for(5, 1), &mut vf);
    let v: Vec<f64> = vf.iter().map(|&x| x as f64).collect();
    let grad_at = |t: &[f64]| {
        actor.set_flat_params(t).unwrap();
        let kl = kl_mean_all(&old, &actor.dist(&obs).unwrap()).unwrap();
        actor.flat_grad(&kl.backward().unwrap()).unwrap()
    };
    let eps = 1e-2;
    let plus: Vec<f64> = theta.iter().zip(&v).map(|(t, x)| t + eps * x).collect();
    let minus: Vec<f64> = theta.iter().zip(&v).map(|(t, x)| t - eps * x).collect();
    let (gp, gm) = (grad_at(&plus), grad_at(&minus));
    actor.set_flat_params(&theta).unwrap();
    let fd: Vec<f64> = gp
        .iter()
        .zip(&gm)
        .map(|(p, m)| (p - m) / (2.0 * eps))
        .collect();
    let damping = 0.1;
    let fvp = actor.fvp(&obs, &v, damping).unwrap();
    let norm = fd.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(norm > 1e-3, "a degenerate test: |Hv| = {norm}");
    for (i, ((f, h), vi)) in fvp.iter().zip(&fd).zip(&v).enumerate() {
        let want = h + damping * vi;
        assert!(
            (f - want).abs() < 2e-3 * norm.max(1.0),
            "component {i}: fvp {f}, finite differences {want}"
        );
    }
}

#[test]
fn every_on_policy_algorithm_updates_once_per_epoch_and_moves_the_policy() {
    for algo in ON_POLICY {
        let (mut l, spec) = learner(algo, 1);
        l.record_episode_costs(&[5.0]).unwrap();
        let before = l.policy_snapshot().unwrap();
        let r = rollout(&spec, 96, 1);
        let stats = l.update_epoch(&r).unwrap();
        assert_eq!(l.updates(), 1, "{algo:?}: one version per epoch");
        assert!(stats.reward_loss.is_finite(), "{algo:?}");
        assert!(stats.actor_loss.is_some_and(f32::is_finite), "{algo:?}");
        assert_ne!(
            l.policy_snapshot().unwrap(),
            before,
            "{algo:?}: policy unchanged"
        );
        let lambda = l.lambdas()[0];
        match algo {
            Algorithm::Ppo => assert_eq!(lambda, 0.0, "ppo ignores costs"),
            Algorithm::PpoLag | Algorithm::CppoPid => {
                assert!(
                    lambda > 0.001,
                    "{algo:?}: J_c 5 > 2 must raise lambda, got {lambda}"
                )
            }
            _ => {}
        }
    }
}

#[test]
fn cpo_keeps_its_step_inside_the_trust_region() {
    for (name, cost) in [("feasible", 0.0), ("violating", 10.0)] {
        let (mut l, spec) = learner(Algorithm::Cpo, 2);
        l.record_episode_costs(&[cost]).unwrap();
        let r = rollout(&spec, 96, 2);
        let obs = tensor2(&r.obs, r.len(), spec.obs_dim, &Device::Cpu).unwrap();
        let old = l.actor.dist_detached(&obs).unwrap();
        l.update_epoch(&r).unwrap();
        let kl = kl_mean_all(&old, &l.actor.dist(&obs).unwrap())
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let target = l.config().onpolicy.target_kl as f32;
        assert!(kl <= target * 1.0001, "{name}: KL {kl} over {target}");
    }
}

#[test]
fn a_restored_learner_continues_bit_for_bit() {
    for algo in ON_POLICY {
        let (mut a, spec) = learner(algo, 3);
        a.record_episode_costs(&[4.0]).unwrap();
        a.update_epoch(&rollout(&spec, 96, 3)).unwrap();
        let bytes = a.to_checkpoint().unwrap();
        let mut b = OnPolicyLearner::from_checkpoint(&bytes).unwrap();
        let next = rollout(&spec, 96, 4);
        assert_eq!(a.lambdas(), b.lambdas(), "{algo:?}: multipliers");
        assert_eq!(
            a.policy_snapshot().unwrap(),
            b.policy_snapshot().unwrap(),
            "{algo:?}"
        );
        assert_eq!(
            a.update_epoch(&next).unwrap(),
            b.update_epoch(&next).unwrap(),
            "{algo:?}"
        );
        assert!(
            a.to_checkpoint().unwrap() == b.to_checkpoint().unwrap(),
            "{algo:?}"
        );
        assert_eq!(a.policy_snapshot().unwrap(), b.policy_snapshot().unwrap());
    }
}

#[test]
fn the_snapshot_acts_as_the_actor_behind_the_normaliser() {
    let (mut l, spec) = learner(Algorithm::PpoLag, 4);
    l.update_epoch(&rollout(&spec, 96, 5)).unwrap();
    let snap = l.policy_snapshot().unwrap();
    let scale = snap.obs_norm.clone().expect("normaliser after an epoch");
    let obs = [0.3f32, -1.2, 2.0, 1.0, 0.0, -0.5];
    let mut act = vec![0f32; 4];
    snap.act(&obs, &mut act).unwrap();
    let x = tensor2(&scale.apply(&obs), 2, 3, &Device::Cpu).unwrap();
    let mean: Vec<f32> = l
        .actor
        .dist(&x)
        .unwrap()
        .mean
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (i, (a, m)) in act.iter().zip(&mean).enumerate() {
        let d = i % 2;
        let (lo, hi) = (spec.act_low[d], spec.act_high[d]);
        let want = ((lo + hi) / 2.0 + (hi - lo) / 2.0 * m).clamp(lo, hi);
        assert!(
            (a - want).abs() < 1e-5,
            "row {} dim {d}: {a} vs {want}",
            i / 2
        );
    }
    assert!(snap.is_stochastic());
}

#[test]
fn replay_batches_and_mismatched_epochs_are_refused() {
    let (mut l, spec) = learner(Algorithm::Ppo, 5);
    let mut bad = rollout(&spec, 10, 6);
    bad.obs.pop();
    let cases: [(&str, bool); 3] = [
        (
            "an empty epoch",
            l.update_epoch(&Rollout::default()).is_err(),
        ),
        ("an epoch of the wrong width", l.update_epoch(&bad).is_err()),
        (
            "a replay batch",
            l.update(&crate::replay::Batch::new(
                &ReplayDims {
                    obs_dim: 3,
                    act_dim: 2,
                    num_costs: 1,
                },
                4,
            ))
            .is_err(),
        ),
    ];
    for (name, refused) in cases {
        assert!(refused, "{name} was accepted");
    }
    assert_eq!(l.updates(), 0, "a refusal changes nothing");
    assert!(
        OnPolicyLearner::new(Algorithm::Cpo, config(5), tiny_spec()).is_err(),
        "cpo with two constraints"
    );
    assert!(OnPolicyLearner::new(Algorithm::Td3Lag, config(5), spec).is_err());
}
