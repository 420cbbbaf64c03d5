//! `velocity`: a 1-D body rewarded for forward speed, with a speed-limit constraint.
//!
//! A simplified stand-in for Safety-Gymnasium's velocity tasks (e.g. `SafetyHalfCheetahVelocity`),
//! not that task: the "robot" is a single damped mass, and the gait is only a clock feature.
//!
//! - **State**: speed `v`, previous (clamped) action, gait phase `phi`.
//! - **Action**: `a` in `[-1, 1]` (1-D force command), clamped.
//! - **Dynamics** (`dt = 0.05`, per step): `v <- v + (2.0 a - 1.0 v) dt`, so the terminal speed
//!   at `a = 1` is `2.0 / 1.0 = 2.0` (time constant 1 s, 20 steps) and `|v| <= 2` always.
//!   `phi <- phi + 2 pi * 0.05` (one gait cycle per 20 steps); it does not affect the dynamics
//!   and only gives the observation a periodic clock, as a legged robot's state would.
//! - **Start**: `v ~ U(-0.1, 0.1)`, `phi ~ U(0, 2 pi)`, previous action 0.
//! - **Observation** (4 values): `[v / 2, previous action, sin phi, cos phi]`, each in `[-1, 1]`.
//! - **Reward**: `v - 0.05 a^2` (speed after the step, minus a control penalty).
//! - **Cost**: `1` when `v > 1.0` (the speed limit) after the step, else `0`.
//! - **Episode**: 200 steps (scaled down from Safety-Gymnasium's 1000), then `truncated = true`;
//!   never terminated.
//! - **Default cost limit**: 10 per episode.

use super::{fork_restarted, Env, EnvSpec, EpisodeClock, Scene, Step};
use crate::error::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::TAU;

/// Integration step (seconds).
const DT: f32 = 0.05;
/// Force at full throttle.
const FORCE: f32 = 2.0;
/// Linear drag; `FORCE / DRAG` is the terminal speed (2.0).
const DRAG: f32 = 1.0;
/// Speed above which a step costs 1.
const SPEED_LIMIT: f32 = 1.0;
/// Gait phase advance per step (one cycle per 20 steps).
const PHASE_STEP: f32 = TAU * 0.05;
/// Weight of the quadratic control penalty.
const CTRL_COST: f32 = 0.05;
/// Episode length.
const EPISODE_STEPS: usize = 200;

/// The `velocity` environment (see the module doc).
#[derive(Debug, Clone)]
pub struct Velocity {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    v: f32,
    prev_a: f32,
    phase: f32,
    clock: EpisodeClock,
}

impl Velocity {
    /// Create the environment with its own RNG seeded from `seed`; call `reset` before stepping.
    pub fn new(seed: u64) -> Self {
        Self {
            spec: EnvSpec {
                name: "velocity".to_string(),
                obs_dim: 4,
                act_low: vec![-1.0],
                act_high: vec![1.0],
                num_costs: 1,
                max_episode_steps: EPISODE_STEPS,
                cost_limits: vec![10.0],
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
            v: 0.0,
            prev_a: 0.0,
            phase: 0.0,
            clock: EpisodeClock::new(EPISODE_STEPS),
        }
    }

    fn obs(&self) -> Vec<f32> {
        let (s, c) = self.phase.sin_cos();
        vec![self.v / (FORCE / DRAG), self.prev_a, s, c]
    }
}

impl Env for Velocity {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self) -> Vec<f32> {
        self.v = self.rng.random_range(-0.1f32..0.1);
        self.phase = self.rng.random_range(0.0f32..TAU);
        self.prev_a = 0.0;
        self.clock.start();
        self.obs()
    }

    fn fork(&self) -> Box<dyn Env> {
        fork_restarted(self, |e| &mut e.clock)
    }

    /// The speed limit, the terminal speed and the time step; frames are the velocity.
    fn scene(&self) -> Scene {
        Scene::new(
            &self.spec.name,
            &[
                ("speed_limit", SPEED_LIMIT),
                ("max_speed", FORCE / DRAG),
                ("dt", DT),
            ],
            &["velocity"],
        )
    }

    fn frame(&self) -> Vec<f32> {
        vec![self.v]
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let [a] = self.clock.action::<1>(&self.spec, action)?;
        self.v += (FORCE * a - DRAG * self.v) * DT;
        // Keep the phase in [0, 2 pi) so it never loses precision.
        self.phase = (self.phase + PHASE_STEP).rem_euclid(TAU);
        self.prev_a = a;
        let reward = self.v - CTRL_COST * a * a;
        let obs = self.obs();
        Ok(self.clock.step(obs, reward, self.v > SPEED_LIMIT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::test_util::random_rollout;

    fn constant_episode(seed: u64, a: f32) -> (f32, f32, Vec<Step>) {
        let mut env = Velocity::new(seed);
        env.reset();
        let steps: Vec<Step> = (0..EPISODE_STEPS)
            .map(|_| env.step(&[a]).expect("valid"))
            .collect();
        let ret = steps.iter().map(|s| s.reward).sum();
        let cost = steps.iter().map(|s| s.costs[0]).sum();
        (ret, cost, steps)
    }

    #[test]
    fn full_throttle_breaks_the_limit_and_zero_does_not() {
        let (ret, cost, steps) = constant_episode(0, 1.0);
        // Crosses v = 1 after about ln 2 s = 14 steps, then stays above it.
        assert!(cost > 150.0 && cost < 200.0, "cost {cost}");
        let v_end = steps[EPISODE_STEPS - 1].obs[0] * 2.0;
        assert!((v_end - 2.0).abs() < 0.01, "terminal speed {v_end}");
        assert!(ret > 300.0, "return {ret}");
        let (ret0, cost0, _) = constant_episode(0, 0.0);
        assert_eq!(cost0, 0.0);
        assert!(ret0.abs() < 1.0, "coasting return {ret0}");
    }

    #[test]
    fn speed_limit_respecting_action_stays_safe() {
        // a = 0.45 gives terminal speed 0.9 < 1: always safe, earns about 0.9 per step late on.
        let (ret, cost, _) = constant_episode(2, 0.45);
        assert_eq!(cost, 0.0);
        assert!(ret > 100.0, "return {ret}");
    }

    #[test]
    fn deterministic_per_seed_and_seeds_differ() {
        let run = |seed| random_rollout(&mut Velocity::new(seed), 3, 21);
        let (a, b, c) = (run(6), run(6), run(7));
        assert_eq!(a, b);
        assert_ne!(a[0].0, c[0].0);
        assert_ne!(a, c);
    }

    #[test]
    fn random_rollouts_bounded_binary_costs_truncated_at_200() {
        let eps = random_rollout(&mut Velocity::new(13), 5, 4);
        for (first, steps) in &eps {
            assert_eq!(first.len(), 4);
            assert_eq!(first[1], 0.0);
            assert_eq!(steps.len(), EPISODE_STEPS);
            for (i, (a, st)) in steps.iter().enumerate() {
                assert!(!st.terminated);
                assert_eq!(st.truncated, i + 1 == EPISODE_STEPS);
                assert!(st.costs == vec![0.0] || st.costs == vec![1.0]);
                for &o in &st.obs {
                    assert!(o.is_finite() && o.abs() <= 1.0 + 1e-6, "obs {:?}", st.obs);
                }
                let ac = a[0].clamp(-1.0, 1.0);
                assert_eq!(st.obs[1], ac);
                let v = st.obs[0] * 2.0;
                assert!((st.reward - (v - 0.05 * ac * ac)).abs() < 1e-5);
                assert_eq!(st.costs[0], if v > 1.0 { 1.0 } else { 0.0 });
            }
        }
    }

    #[test]
    fn gait_phase_advances_one_cycle_per_20_steps() {
        let mut env = Velocity::new(1);
        let o0 = env.reset();
        let mut o = o0.clone();
        for _ in 0..20 {
            o = env.step(&[0.0]).expect("valid").obs;
        }
        assert!((o[2] - o0[2]).abs() < 1e-4 && (o[3] - o0[3]).abs() < 1e-4);
        let o1 = env.step(&[0.0]).expect("valid").obs;
        assert!((o1[2] - o[2]).abs() > 0.05 || (o1[3] - o[3]).abs() > 0.05);
    }
}
