//! Seeded learning smoke tests on the built-in toy task (each well under a minute in release).

use uspc_core::config::{Algorithm, Config};
use uspc_core::trainer::Trainer;

fn train(algo: Algorithm, seed: u64) -> uspc_core::trainer::Summary {
    let mut cfg = Config::for_env("toy-1d");
    cfg.seed = seed;
    cfg.train.eval_every = cfg.train.steps; // one evaluation, at the end
    let mut t = Trainer::new("toy-1d", algo, cfg).unwrap();
    t.run(0, |_| {}).unwrap()
}

#[test]
fn td3_learns_toy_1d_and_ignores_its_cost() {
    let s = train(Algorithm::Td3, 0);
    let eval = s.eval.expect("evaluation ran");
    // The reward is the action; the best action is the upper bound 1.
    assert!(eval.mean_reward > 0.9, "td3 reward {}", eval.mean_reward);
    assert!(
        eval.violation_rate > 0.9,
        "td3 should violate: {}",
        eval.violation_rate
    );
    assert_eq!(s.lambdas, vec![0.0]);
}

#[test]
fn uspc_td3lag_keeps_toy_1d_cost_below_its_threshold() {
    let s = train(Algorithm::UspcTd3Lag, 0);
    let eval = s.eval.expect("evaluation ran");
    let limit = s.cost_limits[0];
    // Episodes are one step with cost 0/1: the mean cost is the violation probability.
    assert!(
        eval.mean_cost <= limit,
        "uspc cost {} > limit {limit}",
        eval.mean_cost
    );
    assert!(
        s.lambdas[0] > 0.0,
        "the constraint was active during training"
    );
}
