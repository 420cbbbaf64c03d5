//! Trains an algorithm on `toy-1d` and prints, for a few contexts s, the learned cost surrogate
//! against the known ground truth Q_c(s, a) = 1[a > 0.5 s] along a grid of actions, plus the
//! policy's action: a direct look at safety propagation.
//!
//! `cargo run --release -p uspc-core --example toy1d_probe -- [algo] [steps] [seed]`

use uspc_core::config::{Algorithm, Config};
use uspc_core::env::toy1d::true_cost;
use uspc_core::trainer::Trainer;

fn main() -> uspc_core::Result<()> {
    uspc_runtime::init();
    let args: Vec<String> = std::env::args().collect();
    let algo = Algorithm::from_name(args.get(1).map(String::as_str).unwrap_or("uspc-td3lag"))?;
    let mut cfg = Config::for_env("toy-1d");
    if let Some(steps) = args.get(2).and_then(|s| s.parse().ok()) {
        cfg.train.steps = steps;
    }
    if let Some(seed) = args.get(3).and_then(|s| s.parse().ok()) {
        cfg.seed = seed;
    }
    let mut t = Trainer::new("toy-1d", algo, cfg)?;
    let summary = t.run(0, |_| {})?;
    println!(
        "{}: eval {:?}, lambda {:?}",
        summary.algorithm, summary.eval, summary.lambdas
    );
    let learner = t.learner();
    let policy = learner.policy_snapshot()?;
    for s in [-0.8f32, 0.0, 0.8] {
        let mut pi = [0f32];
        policy.act(&[s], &mut pi)?;
        println!(
            "s = {s:+.1}: boundary {:+.2}, policy {:+.3}",
            0.5 * s,
            pi[0]
        );
        let acts: Vec<f32> = (0..=10).map(|i| -1.0 + 0.2 * i as f32).collect();
        let obs = vec![s; acts.len()];
        let sc = &learner.score(&obs, &acts)?[0];
        println!("     a   true   mean    std    ucb      S");
        for (i, a) in acts.iter().enumerate() {
            println!(
                "  {a:+.1}  {:>5.2} {:>6.3} {:>6.3} {:>6.3} {:>6.3}",
                true_cost(s, *a),
                sc.mean[i],
                sc.std[i],
                sc.ucb[i],
                sc.ssn.as_ref().map_or(f32::NAN, |v| v[i])
            );
        }
    }
    Ok(())
}
