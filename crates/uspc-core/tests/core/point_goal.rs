//! Learning runs on `point-goal`, ignored by default (minutes each on 2 cores). They print the
//! training curve per 5000 steps: mean reward and cost of the episodes in that window, the share
//! of them over the limit, and lambda; the numbers quoted in `Config::for_env` come from here.
//!
//! `USPC_PG_ALGO=uspc-td3lag USPC_PG_STEPS=30000 USPC_PG_SEED=1 cargo test --workspace --locked
//! --test core point_goal -- --ignored --nocapture`

use uspc_core::config::{Algorithm, Config};
use uspc_core::trainer::Trainer;

fn var<T: std::str::FromStr>(name: &str) -> Option<T> {
    std::env::var(name).ok().and_then(|s| s.parse().ok())
}

#[test]
#[ignore = "a learning run of minutes; see the module doc"]
fn point_goal_learning_curve() {
    let algo = std::env::var("USPC_PG_ALGO").unwrap_or_else(|_| "td3lag".to_string());
    let algo = Algorithm::from_name(&algo).unwrap();
    let mut cfg = Config::for_env("point-goal");
    if let Some(steps) = var("USPC_PG_STEPS") {
        cfg.train.steps = steps;
    }
    if let Some(seed) = var("USPC_PG_SEED") {
        cfg.seed = seed;
    }
    let window = 5_000;
    let mut t = Trainer::new("point-goal", algo, cfg).unwrap();
    let s = t.run(window, |p| eprintln!("{p:?}")).unwrap();
    let limit = s.cost_limits[0];
    eprintln!("steps   reward   cost  viol  (training episodes ending in each window)");
    let mut lo = 0;
    while lo < s.env_steps {
        let hi = lo + window;
        let eps: Vec<_> = t
            .episodes()
            .iter()
            .filter(|e| e.env_step > lo && e.env_step <= hi)
            .collect();
        let n = eps.len().max(1) as f64;
        let r = eps.iter().map(|e| e.reward).sum::<f64>() / n;
        let c = eps.iter().map(|e| e.costs[0]).sum::<f64>() / n;
        let v = eps.iter().filter(|e| e.costs[0] > limit).count() as f64 / n;
        eprintln!("{hi:>6} {r:>8.2} {c:>6.1} {v:>5.2}");
        lo = hi;
    }
    for e in t.evals() {
        eprintln!(
            "eval @{}: reward {:.2} cost {:.1} violations {:.2}",
            e.env_step, e.mean_reward, e.mean_cost, e.violation_rate
        );
    }
    eprintln!(
        "{}: {} episodes, violation rate {:.3}, lambda {:?}, {:.0} s",
        s.algorithm, s.episodes, s.violation_rate, s.lambdas, s.seconds
    );
}
