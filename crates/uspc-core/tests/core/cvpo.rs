//! CVPO variants through the `Agent` interface: checkpoints, determinism, the E-step's
//! multipliers and a seeded learning smoke test.

use uspc_core::agent::Agent;
use uspc_core::config::{Algorithm, Config};
use uspc_core::replay::{Batch, ReplayBuffer};
use uspc_core::trainer::Trainer;

use crate::common::{filled_buffer, tiny_config, tiny_spec};

const CVPOS: [Algorithm; 3] = [Algorithm::Cvpo, Algorithm::UcbCvpo, Algorithm::UspcCvpo];

fn nstep_batches(agent: &Agent, buf: &mut ReplayBuffer, size: usize, count: usize) -> Vec<Batch> {
    (0..count)
        .map(|_| {
            let mut b = Batch::new(buf.dims(), size);
            agent.sample(buf, &mut b).unwrap();
            b
        })
        .collect()
}

fn run(agent: &mut Agent, bs: &[Batch]) {
    for b in bs {
        agent.update(b).unwrap();
    }
}

#[test]
fn cvpo_checkpoints_continue_bit_exactly() {
    for algo in CVPOS {
        let spec = tiny_spec(2);
        let mut buf = filled_buffer(&spec, 300, 7);
        let mut straight = Agent::new(algo, tiny_config(31), spec.clone()).unwrap();
        let first = nstep_batches(&straight, &mut buf, 32, 5);
        let second = nstep_batches(&straight, &mut buf, 32, 6);
        run(&mut straight, &first);
        let saved = straight.to_checkpoint().unwrap();
        run(&mut straight, &second);
        let mut resumed = Agent::from_checkpoint(&saved).unwrap();
        assert_eq!(resumed.algorithm(), algo);
        assert!(
            resumed.to_checkpoint().unwrap() == saved,
            "{}: restore is exact",
            algo.name()
        );
        run(&mut resumed, &second);
        assert!(
            resumed.to_checkpoint().unwrap() == straight.to_checkpoint().unwrap(),
            "{}: resumed run diverged",
            algo.name()
        );
    }
}

#[test]
fn cvpo_is_deterministic_per_seed() {
    let spec = tiny_spec(1);
    let mut buf = filled_buffer(&spec, 300, 8);
    let probe = Agent::new(Algorithm::UspcCvpo, tiny_config(1), spec.clone()).unwrap();
    let bs = nstep_batches(&probe, &mut buf, 32, 6);
    let mut a = Agent::new(Algorithm::UspcCvpo, tiny_config(41), spec.clone()).unwrap();
    let mut b = Agent::new(Algorithm::UspcCvpo, tiny_config(41), spec.clone()).unwrap();
    let mut c = Agent::new(Algorithm::UspcCvpo, tiny_config(42), spec).unwrap();
    run(&mut a, &bs);
    run(&mut b, &bs);
    run(&mut c, &bs);
    assert!(a.to_checkpoint().unwrap() == b.to_checkpoint().unwrap());
    assert!(a.to_checkpoint().unwrap() != c.to_checkpoint().unwrap());
}

#[test]
fn estep_multipliers_are_valid_and_rise_for_an_unreachable_low_threshold() {
    let spec = tiny_spec(1);
    let mut cfg = tiny_config(5);
    cfg.uspc.threshold_q = Some(vec![0.0]); // every sampled action has a positive cost estimate
    let mut agent = Agent::new(Algorithm::Cvpo, cfg, spec.clone()).unwrap();
    let mut buf = filled_buffer(&spec, 300, 9);
    // Costs in the buffer are 0/1, so after a few updates Q_c > 0 everywhere.
    let bs = nstep_batches(&agent, &mut buf, 32, 30);
    let mut last = None;
    for b in &bs {
        last = Some(agent.update(b).unwrap());
    }
    let s = last.unwrap();
    assert!(
        s.lambdas[0] > 0.0,
        "the constraint binds: lambda {:?}",
        s.lambdas
    );
    assert!(s.actor_loss.is_some_and(f32::is_finite));
    // Wrong batches are refused and change nothing.
    let mut wrong = bs[0].clone();
    wrong.discount.clear();
    let before = agent.updates();
    assert!(agent.update(&wrong).is_err());
    assert_eq!(agent.updates(), before);
}

#[test]
fn uspc_cvpo_keeps_toy_1d_cost_below_its_threshold() {
    let mut cfg = Config::for_env("toy-1d");
    cfg.train.steps = 5_000;
    cfg.train.eval_every = 1_000;
    let mut t = Trainer::new("toy-1d", Algorithm::UspcCvpo, cfg).unwrap();
    let s = t.run(0, |_| {}).unwrap();
    let evals = t.evals();
    let late: f64 = evals[evals.len() - 3..]
        .iter()
        .map(|e| e.mean_cost)
        .sum::<f64>()
        / 3.0;
    let limit = s.cost_limits[0];
    assert!(
        late <= limit,
        "uspc-cvpo late eval cost {late} > {limit}: {evals:?}"
    );
    assert!(
        s.violation_rate < 0.5,
        "training mostly safe: {}",
        s.violation_rate
    );
}
