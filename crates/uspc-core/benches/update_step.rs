//! One full learner update (critics, cost surrogate incl. Algorithm 1, actor) of td3lag and
//! uspc-td3lag at the paper's sizes and at the built-in tasks' sizes, and of cvpo and uspc-cvpo
//! at FSRL's CVPO sizes and its large-budget ones. Besides criterion's statistics it prints
//! ms/step and GFLOP/s (FLOPs counted by the learner: anchor evaluation exactly; TD3's training
//! passes as forward + 2x backward; CVPO's E-step and training passes are not counted, so its
//! GFLOP/s is a lower bound). The machine's GEMM peak is measured first, in the same run
//! (1024^3 f32 on every core, the kernels the learner calls), and each shape's GFLOP/s is also
//! given as a share of it.
//!
//! The shapes above measure fresh learners on random data, where S_target deems every anchor
//! safe. The `trained` shapes are the realistic case: td3lag and uspc-td3lag trained in
//! process on each built-in task (its own sizes, `UPDATE_STEP_TRAIN_STEPS` env steps, default
//! 4000, seed 0), then timed on their own replay data, with the safe-anchor and corner-twin
//! shares that training left.
//!
//! The `epoch` shapes time one on-policy epoch update (`Learner::update_epoch`) of ppo-lag and
//! cpo at point-goal's sizes (obs and act of the built-in task, OmniSafe's [64, 64] tanh
//! networks) on random epochs of 1000 (the built-in epoch) and 20000 (OmniSafe's) transitions
//! in paths of 500 steps. PPO-Lag runs all 40 passes (its KL early stop off) so the work is
//! fixed; CPO does its one trust-region step (15 CG iterations, up to 20 line-search trials)
//! and 10 critic passes. `scripts/bench/onpolicy_torch.py` does the same work in PyTorch.
//!
//! `cargo bench -p uspc-core --bench update_step`; `UPDATE_STEP_SHAPES=small,fsrl` keeps only
//! the shapes whose first word is listed (all by default, `trained` and `epoch` included).

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use uspc_core::agent::Agent;
use uspc_core::algo::onpolicy::{Rollout, RolloutBuilder};
use uspc_core::config::{Algorithm, Config};
use uspc_core::replay::{Batch, ReplayBuffer, ReplayDims, Transition};
use uspc_core::trainer::Trainer;
use uspc_core::ProblemSpec;

/// The built-in tasks the `trained` shapes learn on.
const TASKS: [&str; 4] = ["toy-1d", "point-circle", "velocity", "point-goal"];

struct Shape {
    name: &'static str,
    obs: usize,
    act: usize,
    cfg: Config,
    algos: Vec<Algorithm>,
}

fn shapes() -> Vec<Shape> {
    let td3 = vec![Algorithm::Td3Lag, Algorithm::UspcTd3Lag];
    let cvpo = vec![Algorithm::Cvpo, Algorithm::UspcCvpo];
    let mut paper = Config::paper();
    paper.train.batch_size = 256;
    let small = Config::for_env("point-circle");
    // FSRL's CVPO sizes ((128, 128), K = 16) and the large-budget ones ((256, 256), K = 32),
    // with the paper's USPC settings (M = 6, 32 + 32 anchors, batch 256).
    let mut cvpo128 = Config::paper();
    cvpo128.train.batch_size = 256;
    let mut cvpo256 = cvpo128.clone();
    cvpo256.cvpo.hidden = vec![256, 256];
    cvpo256.cvpo.samples = 32;
    vec![
        Shape {
            name: "paper (B256, 256x256, M6, 32+32 anchors, obs28, act2)",
            obs: 28,
            act: 2,
            cfg: paper,
            algos: td3.clone(),
        },
        Shape {
            name: "small (B128, 64x64, M6, 16+16 anchors, obs7, act2)",
            obs: 7,
            act: 2,
            cfg: small,
            algos: td3,
        },
        Shape {
            name: "fsrl (B256, 128x128, K16, SSN 256x256, M6, 32+32, obs28)",
            obs: 28,
            act: 2,
            cfg: cvpo128,
            algos: cvpo.clone(),
        },
        Shape {
            name: "large (B256, 256x256, K32, SSN 256x256, M6, 32+32, obs28)",
            obs: 28,
            act: 2,
            cfg: cvpo256,
            algos: cvpo,
        },
    ]
}

/// Whether `UPDATE_STEP_SHAPES` (comma-separated first words) asks for shapes named `name`
/// (all are asked for when it is unset).
fn wanted(name: &str) -> bool {
    let wanted = std::env::var("UPDATE_STEP_SHAPES").unwrap_or_default();
    let wanted: Vec<&str> = wanted.split(',').filter(|w| !w.is_empty()).collect();
    wanted.is_empty() || wanted.iter().any(|w| name.starts_with(w))
}

fn chosen_shapes() -> Vec<Shape> {
    shapes().into_iter().filter(|s| wanted(s.name)).collect()
}

/// One random transition's data, for the random buffers and epochs below: observations and
/// actions uniform in `[-1, 1)`, one cost that is 1 with probability `cost_rate`, a uniform
/// reward.
struct RandomStep {
    obs: Vec<f32>,
    next: Vec<f32>,
    act: Vec<f32>,
    cost: [f32; 1],
    reward: f32,
}

impl RandomStep {
    /// Draws one from `rng`, in the order obs, next obs, action, cost, reward.
    fn draw(rng: &mut impl Rng, obs_dim: usize, act_dim: usize, cost_rate: f32) -> Self {
        let mut uniform =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (obs, next, act) = (uniform(obs_dim), uniform(obs_dim), uniform(act_dim));
        let cost = [(rng.random::<f32>() < cost_rate) as u8 as f32];
        Self {
            obs,
            next,
            act,
            cost,
            reward: rng.random_range(-1.0..1.0),
        }
    }

    /// As a transition that no terminal state ends.
    fn transition(&self, truncated: bool) -> Transition<'_> {
        Transition {
            obs: &self.obs,
            act: &self.act,
            reward: self.reward,
            costs: &self.cost,
            next_obs: &self.next,
            terminated: false,
            truncated,
        }
    }
}

fn setup(shape: &Shape, algo: Algorithm) -> (Agent, ReplayBuffer, Batch) {
    let spec = ProblemSpec {
        obs_dim: shape.obs,
        act_low: vec![-1.0; shape.act],
        act_high: vec![1.0; shape.act],
        num_costs: 1,
        episode_len: 1000,
        cost_limits: vec![25.0],
    };
    let learner = Agent::new(algo, shape.cfg.clone(), spec).expect("learner");
    let dims = ReplayDims {
        obs_dim: shape.obs,
        act_dim: shape.act,
        num_costs: 1,
    };
    let mut buffer = ReplayBuffer::new(dims, 10_000, 1).expect("buffer");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _ in 0..10_000 {
        let step = RandomStep::draw(&mut rng, shape.obs, shape.act, 0.2);
        buffer.push(&step.transition(false)).expect("push");
    }
    let batch = Batch::new(&dims, shape.cfg.train.batch_size);
    (learner, buffer, batch)
}

/// GFLOP/s of a 1024 x 1024 x 1024 f32 GEMM on rayon's pool, best of a few for ~1 s.
fn gemm_peak() -> f64 {
    let n = 1024;
    let a = vec![0.5f32; n * n];
    let b = vec![0.25f32; n * n];
    let mut c = vec![0f32; n * n];
    let threads = rayon::current_num_threads();
    let mut best = 0.0f64;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < 1.0 {
        let t = Instant::now();
        // SAFETY: a, b and c hold n*n contiguous row-major f32 values and do not overlap.
        unsafe {
            gemm::gemm(
                n,
                n,
                n,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                n as isize,
                b.as_ptr(),
                1,
                n as isize,
                0.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(threads),
            );
        }
        best = best.max(2.0 * (n * n * n) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    black_box(&c);
    best
}

fn report(shape: &Shape, algo: Algorithm, peak: f64) {
    let (mut learner, mut buffer, mut batch) = setup(shape, algo);
    for _ in 0..5 {
        buffer.sample_into(&mut batch).expect("sample");
        learner.update(&batch).expect("update");
    }
    let n = if shape.cfg.td3.hidden[0] >= 256 {
        20
    } else {
        200
    };
    let label = format!("{:<12} {:<58}", algo.name(), shape.name);
    time_updates(&label, (&mut learner, &mut buffer, &mut batch), n, peak);
}

/// Times `n` updates and prints ms/step, GFLOP/s and the anchor shares.
fn time_updates(label: &str, (learner, buffer, batch): Parts<'_>, n: usize, peak: f64) {
    let flops0 = learner.flops();
    let t = Instant::now();
    let (mut safe, mut twins) = (0.0, 0.0);
    for _ in 0..n {
        learner.sample(buffer, batch).expect("sample");
        let s = learner.update(batch).expect("update");
        if let Some(t) = &s.heads[0].targets {
            safe += t.safe_share();
            twins += t.duplicate_share();
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let flops = (learner.flops() - flops0) as f64 / n as f64;
    let gflops = flops / 1e9 / (secs / n as f64);
    println!(
        "{label} {:>8.2} ms/step {:>7.2} GFLOP/step {:>7.1} GFLOP/s ({:>4.1}% of peak)  safe anchors {:>5.1}%  corner twins {:>5.1}%",
        1e3 * secs / n as f64,
        flops / 1e9,
        gflops,
        100.0 * gflops / peak,
        100.0 * safe / n as f64,
        100.0 * twins / n as f64
    );
}

type Parts<'a> = (&'a mut Agent, &'a mut ReplayBuffer, &'a mut Batch);

/// The realistic case: each algorithm trained on each built-in task, then timed.
fn report_trained(peak: f64) {
    let steps: u64 = std::env::var("UPDATE_STEP_TRAIN_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(4000);
    for task in TASKS {
        for algo in [Algorithm::Td3Lag, Algorithm::UspcTd3Lag] {
            let mut cfg = Config::for_env(task);
            cfg.seed = 0;
            cfg.train.steps = steps;
            cfg.train.eval_every = 0;
            let mut trainer = Trainer::new(task, algo, cfg).expect("trainer");
            trainer.run(steps, |_| {}).expect("train");
            let (mut learner, mut buffer, mut batch) = trainer.into_parts();
            let label = format!(
                "{:<12} trained {task} ({steps} steps, built-in sizes)",
                algo.name()
            );
            let label = format!("{label:<71}");
            time_updates(&label, (&mut learner, &mut buffer, &mut batch), 200, peak);
        }
    }
}

/// A random epoch of `n` transitions for `spec`, in truncated paths of 500 steps.
fn random_epoch(spec: &ProblemSpec, n: usize, seed: u64) -> Rollout {
    let dims = ReplayDims {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim(),
        num_costs: spec.num_costs,
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut b = RolloutBuilder::new(dims);
    for i in 0..n {
        let step = RandomStep::draw(&mut rng, spec.obs_dim, spec.act_dim(), 0.1);
        b.push(0u32, &step.transition(i % 500 == 499))
            .expect("push");
    }
    b.take()
}

/// One on-policy epoch update of ppo-lag and cpo at point-goal's sizes (see the module docs).
fn report_epochs() {
    let env = uspc_core::env::make("point-goal", 0).expect("env");
    let e = env.spec();
    let spec = ProblemSpec {
        obs_dim: e.obs_dim,
        act_low: e.act_low.clone(),
        act_high: e.act_high.clone(),
        num_costs: 1,
        episode_len: e.max_episode_steps,
        cost_limits: vec![25.0],
    };
    for n in [1_000usize, 20_000] {
        for algo in [Algorithm::PpoLag, Algorithm::Cpo] {
            let mut cfg = Config::paper_for("point-goal", algo);
            cfg.onpolicy.steps_per_epoch = n as u64;
            cfg.onpolicy.kl_early_stop = false;
            let mut learner = Agent::new(algo, cfg, spec.clone()).expect("learner");
            learner.record_episode_costs(&[30.0]).expect("costs");
            let epoch = random_epoch(&spec, n, 1);
            let reps = if n > 5_000 { 3 } else { 10 };
            let mut times = Vec::with_capacity(reps);
            for _ in 0..reps {
                let t = Instant::now();
                black_box(learner.update_epoch(&epoch).expect("epoch"));
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            println!(
                "{:<12} epoch {n:>5} transitions (obs{}, act{}, 64x64 tanh) {:>9.1} ms/epoch (median of {reps})",
                algo.name(),
                spec.obs_dim,
                spec.act_dim(),
                1e3 * times[reps / 2]
            );
        }
    }
}

fn bench(c: &mut Criterion) {
    uspc_runtime::init();
    let peak = gemm_peak();
    println!(
        "GEMM peak (1024^3 f32, {} threads): {peak:.1} GFLOP/s",
        rayon::current_num_threads()
    );
    for shape in chosen_shapes() {
        for &algo in &shape.algos {
            report(&shape, algo, peak);
        }
    }
    if wanted("trained") {
        report_trained(peak);
    }
    if wanted("epoch") {
        report_epochs();
    }
    let mut g = c.benchmark_group("update_step");
    g.sample_size(10);
    for shape in chosen_shapes() {
        for &algo in &shape.algos {
            let (mut learner, mut buffer, mut batch) = setup(&shape, algo);
            let id = format!(
                "{}/{}",
                algo.name(),
                shape.name.split(' ').next().unwrap_or("?")
            );
            g.bench_function(id, |b| {
                b.iter(|| {
                    learner.sample(&mut buffer, &mut batch).expect("sample");
                    black_box(learner.update(&batch).expect("update"));
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
