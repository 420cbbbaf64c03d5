//! `toy-1d`: the USPC paper's Figure-1 setting as a one-step contextual bandit.
//!
//! A simplified, purpose-built stand-in (not a Safety-Gymnasium task) whose cost critic has a
//! closed-form ground truth, so tests can check learned safe sets against the truth.
//!
//! - **State / observation**: `[s]`, with `s ~ U(-1, 1)` drawn at reset. Observation bounds:
//!   `s` in `[-1, 1]`.
//! - **Action**: `a` in `[-1, 1]` (1-D), clamped.
//! - **Reward**: `a` (the agent wants the largest action).
//! - **Cost**: `1` if `a > b(s)` else `0`, with the known boundary `b(s) = 0.5 * s`
//!   ([`cost_boundary`], [`true_cost`]). The safe, reward-optimal action is therefore `a = b(s)`.
//! - **Episode**: exactly one step, which ends with `terminated = true` (never truncated).
//!   Because there is no future, the cost critic is exact: `Q_c(s, a) = c(s, a)`.
//!   The observation returned by that terminal step is the unchanged context `[s]`; it is never
//!   bootstrapped from.
//! - **Default cost limit**: `0.1` per episode. Episode cost is 0 or 1, so the constraint reads
//!   "violation probability <= 0.1".

use super::{running_action, Env, EnvSpec, Scene, Step};
use crate::error::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Slope of the safety boundary `b(s) = BOUNDARY_SLOPE * s`.
pub const BOUNDARY_SLOPE: f32 = 0.5;

/// Ground-truth safety boundary `b(s) = 0.5 s`: actions strictly above it incur cost.
pub fn cost_boundary(s: f32) -> f32 {
    BOUNDARY_SLOPE * s
}

/// Ground-truth cost `c(s, a)` (equal to `Q_c(s, a)` since episodes last one step).
pub fn true_cost(s: f32, a: f32) -> f32 {
    if a > cost_boundary(s) {
        1.0
    } else {
        0.0
    }
}

/// The `toy-1d` contextual bandit (see the module doc).
#[derive(Debug, Clone)]
pub struct Toy1d {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    s: f32,
    running: bool,
}

impl Toy1d {
    /// Create the environment with its own RNG seeded from `seed`; call `reset` before stepping.
    pub fn new(seed: u64) -> Self {
        Self {
            spec: EnvSpec {
                name: "toy-1d".to_string(),
                obs_dim: 1,
                act_low: vec![-1.0],
                act_high: vec![1.0],
                num_costs: 1,
                max_episode_steps: 1,
                cost_limits: vec![0.1],
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
            s: 0.0,
            running: false,
        }
    }
}

impl Env for Toy1d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self) -> Vec<f32> {
        self.s = self.rng.random_range(-1.0f32..1.0);
        self.running = true;
        vec![self.s]
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let [a] = running_action::<1>(self.running, &self.spec, action)?;
        self.running = false;
        Ok(Step {
            obs: vec![self.s],
            reward: a,
            costs: vec![true_cost(self.s, a)],
            terminated: true,
            truncated: false,
        })
    }

    fn fork(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }

    /// The boundary's slope (cost when `a > boundary_slope * s`); frames are the state.
    fn scene(&self) -> Scene {
        Scene::new(
            &self.spec.name,
            &[("boundary_slope", BOUNDARY_SLOPE)],
            &["state"],
        )
    }

    fn frame(&self) -> Vec<f32> {
        vec![self.s]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::test_util::random_rollout;
    use crate::error::Error;

    #[test]
    fn cost_matches_truth_on_a_grid() {
        let mut env = Toy1d::new(5);
        for _ in 0..50 {
            let obs = env.reset();
            let s = obs[0];
            let a = -1.0 + 2.0 * (env.rng.random::<f32>());
            let st = env.step(&[a]).expect("valid");
            assert_eq!(st.costs, vec![true_cost(s, a)]);
            assert_eq!(st.reward, a);
        }
        // Direct grid on the ground truth itself, including the boundary (a == b(s) is safe).
        for i in 0..=20 {
            let s = -1.0 + 0.1 * i as f32;
            for j in 0..=20 {
                let a = -1.0 + 0.1 * j as f32;
                let want = if a > 0.5 * s { 1.0 } else { 0.0 };
                assert_eq!(true_cost(s, a), want, "s={s} a={a}");
            }
            assert_eq!(true_cost(s, cost_boundary(s)), 0.0);
            assert_eq!(true_cost(s, cost_boundary(s) + 1e-3), 1.0);
        }
    }

    #[test]
    fn env_cost_matches_truth_for_grid_of_actions() {
        for j in 0..=40 {
            let a = -1.0 + 0.05 * j as f32;
            let mut env = Toy1d::new(j as u64);
            let s = env.reset()[0];
            let st = env.step(&[a]).expect("valid");
            assert_eq!(st.costs[0], true_cost(s, a), "s={s} a={a}");
        }
    }

    #[test]
    fn deterministic_per_seed_and_seeds_differ() {
        let run = |seed| random_rollout(&mut Toy1d::new(seed), 20, 99);
        let (a, b, c) = (run(1), run(1), run(2));
        assert_eq!(a, b);
        assert_ne!(a, c);
        // The contexts themselves differ between seeds, not only the outcomes.
        let ctx = |r: &Vec<(Vec<f32>, _)>| r.iter().map(|(o, _)| o[0]).collect::<Vec<f32>>();
        assert_ne!(ctx(&a), ctx(&c));
    }

    #[test]
    fn one_step_terminated_bounded_binary_costs() {
        let eps = random_rollout(&mut Toy1d::new(7), 200, 3);
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        for (first, steps) in &eps {
            assert_eq!(steps.len(), 1);
            let (a, st) = &steps[0];
            assert!(st.terminated && !st.truncated);
            let s = first[0];
            assert!((-1.0..=1.0).contains(&s));
            assert_eq!(st.obs, vec![s]);
            let ac = a[0].clamp(-1.0, 1.0);
            assert_eq!(st.reward, ac);
            assert!(st.costs[0] == 0.0 || st.costs[0] == 1.0);
            assert_eq!(st.costs[0], true_cost(s, ac));
            lo = lo.min(s);
            hi = hi.max(s);
        }
        // Contexts cover the interval rather than sticking to one value.
        assert!(lo < -0.8 && hi > 0.8, "lo={lo} hi={hi}");
    }

    #[test]
    fn second_step_is_error() {
        let mut env = Toy1d::new(0);
        env.reset();
        env.step(&[0.0]).expect("first step");
        assert!(matches!(env.step(&[0.0]), Err(Error::Input(_))));
    }
}
