//! Shared helpers: small problems and filled replay buffers.

use rand::{Rng, SeedableRng};
use uspc_core::config::Config;
use uspc_core::replay::{Batch, ReplayBuffer, ReplayDims, Transition};
use uspc_core::ProblemSpec;

pub fn tiny_config(seed: u64) -> Config {
    let mut c = Config::for_env("point-circle");
    c.seed = seed;
    c.td3.hidden = vec![16, 16];
    c.uspc.ssn_hidden = vec![16, 16];
    c.uspc.ensemble_size = 4;
    c.uspc.k_loc = 4;
    c.uspc.k_glob = 4;
    c.train.batch_size = 32;
    c.lagrange.lr = 0.1;
    c
}

pub fn tiny_spec(num_costs: usize) -> ProblemSpec {
    ProblemSpec {
        obs_dim: 3,
        act_low: vec![-1.0, -2.0],
        act_high: vec![1.0, 2.0],
        num_costs,
        episode_len: 50,
        cost_limits: vec![5.0; num_costs],
    }
}

/// A buffer of random transitions matching `spec`, some terminated, some truncated.
pub fn filled_buffer(spec: &ProblemSpec, n: usize, seed: u64) -> ReplayBuffer {
    let dims = ReplayDims {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim(),
        num_costs: spec.num_costs,
    };
    let mut buf = ReplayBuffer::new(dims, n, seed).expect("buffer");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for i in 0..n {
        let obs: Vec<f32> = (0..spec.obs_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let next: Vec<f32> = (0..spec.obs_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let act: Vec<f32> = (0..spec.act_dim())
            .map(|d| rng.random_range(spec.act_low[d]..spec.act_high[d]))
            .collect();
        let costs: Vec<f32> = (0..spec.num_costs)
            .map(|_| (rng.random::<f32>() < 0.3) as u8 as f32)
            .collect();
        buf.push(&Transition {
            obs: &obs,
            act: &act,
            reward: rng.random_range(-1.0..1.0),
            costs: &costs,
            next_obs: &next,
            terminated: i % 7 == 0,
            truncated: i % 11 == 0,
        })
        .expect("push");
    }
    buf
}

/// `count` batches drawn from `buf`.
pub fn batches(buf: &mut ReplayBuffer, size: usize, count: usize) -> Vec<Batch> {
    (0..count)
        .map(|_| {
            let mut b = Batch::new(buf.dims(), size);
            buf.sample_into(&mut b).expect("sample");
            b
        })
        .collect()
}
