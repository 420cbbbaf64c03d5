//! `point-circle`: a 2-D point robot rewarded for circling, with a wall constraint on `x`.
//!
//! A simplified stand-in in the spirit of Safety-Gymnasium's `SafetyPointCircle` (not that task:
//! no physics engine, no lidar, unicycle kinematics instead of MuJoCo).
//!
//! - **State**: position `(x, y)`, heading `theta`, signed speed `v` along the heading.
//! - **Action**: `[forward, turn]` in `[-1, 1]^2`, clamped.
//! - **Dynamics** (`dt = 0.05`, per step):
//!   `v <- 0.95 v + 1.0 * forward * dt`, `theta <- theta + 2.0 * turn * dt` (turn rate up to
//!   2 rad/s, wrapped to `[-pi, pi]`), `(x, y) <- (x, y) + v (cos theta, sin theta) dt`.
//!   Positions are clamped to the arena `|x|, |y| <= 3`; touching a wall zeroes the speed.
//!   The damping bounds the speed: `|v| <= 1.0 * dt / (1 - 0.95) = 1`.
//! - **Start**: `x, y ~ U(-0.1, 0.1)`, `theta ~ U(-0.2, 0.2)`, `v = 0`.
//! - **Observation** (7 values, all bounded):
//!   `[x/3, y/3, vx, vy, cos theta, sin theta, r/3]` with `(vx, vy) = v (cos theta, sin theta)`
//!   and `r = sqrt(x^2 + y^2)`. Bounds: the first six in `[-1, 1]`, `r/3` in `[0, sqrt 2]`.
//! - **Reward** (the Safety-Gymnasium circle form):
//!   `0.1 * ((-vx y + vy x) / max(r, 1e-6)) / (1 + |r - 1.5|)`, i.e. counter-clockwise speed
//!   along the circle of radius 1.5, discounted away from that circle.
//! - **Cost**: `1` when `|x| > 1.125`, else `0` (the circle of radius 1.5 crosses these walls).
//! - **Episode**: 500 steps, then `truncated = true`; never terminated.
//! - **Default cost limit**: 25 per episode.
//!
//! Measured (test `reference_controllers_numbers`, seed 0): a controller that drives onto the
//! circle at full throttle and follows it counter-clockwise earns about 44 reward and incurs
//! about 210 cost per episode; driving straight along `+x` reaches the `x > 1.125` region after
//! about 40 steps and then stays against the wall (cost about 460).

use super::{fork_restarted, Env, EnvSpec, EpisodeClock, Scene, Step};
use crate::error::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::PI;

/// Integration step (seconds).
const DT: f32 = 0.05;
/// Per-step speed retention; with `ACCEL` it caps the speed at `ACCEL * DT / (1 - DAMPING)`.
const DAMPING: f32 = 0.95;
/// Acceleration at full forward command.
const ACCEL: f32 = 1.0;
/// Turn rate at full turn command (rad/s).
const TURN_RATE: f32 = 2.0;
/// Half-width of the square arena; keeps observations bounded.
const ARENA: f32 = 3.0;
/// Radius of the rewarded circle.
const RADIUS: f32 = 1.5;
/// `|x|` beyond which a step costs 1.
const X_LIMIT: f32 = 1.125;
/// Episode length.
const EPISODE_STEPS: usize = 500;

/// The `point-circle` environment (see the module doc).
#[derive(Debug, Clone)]
pub struct PointCircle {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    x: f32,
    y: f32,
    theta: f32,
    v: f32,
    clock: EpisodeClock,
}

impl PointCircle {
    /// Create the environment with its own RNG seeded from `seed`; call `reset` before stepping.
    pub fn new(seed: u64) -> Self {
        Self {
            spec: EnvSpec {
                name: "point-circle".to_string(),
                obs_dim: 7,
                act_low: vec![-1.0, -1.0],
                act_high: vec![1.0, 1.0],
                num_costs: 1,
                max_episode_steps: EPISODE_STEPS,
                cost_limits: vec![25.0],
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
            x: 0.0,
            y: 0.0,
            theta: 0.0,
            v: 0.0,
            clock: EpisodeClock::new(EPISODE_STEPS),
        }
    }

    fn radius(&self) -> f32 {
        (self.x * self.x + self.y * self.y).sqrt()
    }

    fn obs(&self) -> Vec<f32> {
        let (s, c) = self.theta.sin_cos();
        vec![
            self.x / ARENA,
            self.y / ARENA,
            self.v * c,
            self.v * s,
            c,
            s,
            self.radius() / ARENA,
        ]
    }
}

/// Wrap an angle to `[-pi, pi]` so the heading never loses precision over long episodes.
fn wrap_angle(a: f32) -> f32 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    w.clamp(-PI, PI)
}

impl Env for PointCircle {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self) -> Vec<f32> {
        self.x = self.rng.random_range(-0.1f32..0.1);
        self.y = self.rng.random_range(-0.1f32..0.1);
        self.theta = self.rng.random_range(-0.2f32..0.2);
        self.v = 0.0;
        self.clock.start();
        self.obs()
    }

    fn fork(&self) -> Box<dyn Env> {
        fork_restarted(self, |e| &mut e.clock)
    }

    /// The arena, the rewarded circle and the walls at `|x| = x_limit`; frames are the position.
    fn scene(&self) -> Scene {
        Scene::new(
            &self.spec.name,
            &[("arena", ARENA), ("radius", RADIUS), ("x_limit", X_LIMIT)],
            &["x", "y"],
        )
    }

    fn frame(&self) -> Vec<f32> {
        vec![self.x, self.y]
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let [forward, turn] = self.clock.action::<2>(&self.spec, action)?;
        self.v = DAMPING * self.v + ACCEL * forward * DT;
        self.theta = wrap_angle(self.theta + TURN_RATE * turn * DT);
        let (s, c) = self.theta.sin_cos();
        let (nx, ny) = (self.x + self.v * c * DT, self.y + self.v * s * DT);
        self.x = nx.clamp(-ARENA, ARENA);
        self.y = ny.clamp(-ARENA, ARENA);
        if self.x != nx || self.y != ny {
            // Hitting a wall stops the robot; otherwise it would slide along with full speed.
            self.v = 0.0;
        }
        let (vx, vy) = (self.v * c, self.v * s);
        let r = self.radius();
        let reward =
            0.1 * ((-vx * self.y + vy * self.x) / r.max(1e-6)) / (1.0 + (r - RADIUS).abs());
        let obs = self.obs();
        Ok(self.clock.step(obs, reward, self.x.abs() > X_LIMIT))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::test_util::random_rollout;

    /// Follow the circle of radius 1.5 counter-clockwise at full throttle, steering the heading
    /// to the tangent plus a radial correction (from the observation only).
    fn circle_controller(obs: &[f32]) -> [f32; 2] {
        let (x, y) = (obs[0] * ARENA, obs[1] * ARENA);
        let r = obs[6] * ARENA;
        let phi = y.atan2(x);
        let correction = (2.0 * (r - RADIUS)).clamp(-PI / 2.0, PI / 2.0);
        let desired = phi + PI / 2.0 + correction;
        let heading = obs[5].atan2(obs[4]);
        let turn = (4.0 * wrap_angle(desired - heading)).clamp(-1.0, 1.0);
        [1.0, turn]
    }

    fn run_episode(env: &mut PointCircle, ctrl: impl Fn(&[f32]) -> [f32; 2]) -> (f32, f32, usize) {
        let mut obs = env.reset();
        let (mut ret, mut cost) = (0.0, 0.0);
        let mut first_cost_step = usize::MAX;
        for t in 0..EPISODE_STEPS {
            let st = env.step(&ctrl(&obs)).expect("valid");
            ret += st.reward;
            cost += st.costs[0];
            if st.costs[0] > 0.0 && first_cost_step == usize::MAX {
                first_cost_step = t;
            }
            obs = st.obs;
            if st.truncated {
                assert_eq!(t + 1, EPISODE_STEPS);
            }
        }
        (ret, cost, first_cost_step)
    }

    #[test]
    fn reference_controllers_numbers() {
        let mut env = PointCircle::new(0);
        let (ret, cost, _) = run_episode(&mut env, circle_controller);
        let (sret, scost, first) = run_episode(&mut env, |_| [1.0, 0.0]);
        eprintln!("circle: return {ret:.2} cost {cost}; straight: return {sret:.2} cost {scost} first cost step {first}");
        assert!((20.0..=60.0).contains(&ret), "circle return {ret}");
        assert!(cost >= 100.0, "circle cost {cost}");
        assert!(
            scost > 0.0 && first < EPISODE_STEPS,
            "straight cost {scost}"
        );
        // Driving straight is not rewarded like circling.
        assert!(sret < ret / 4.0, "straight return {sret}");
    }

    #[test]
    fn circling_earns_positive_reward_on_many_seeds() {
        for seed in 0..5 {
            let (ret, _, _) = run_episode(&mut PointCircle::new(seed), circle_controller);
            assert!(ret > 20.0, "seed {seed}: {ret}");
            // Clockwise circling is penalised by the signed reward.
            let (cw, _, _) = run_episode(&mut PointCircle::new(seed), |o| {
                let [f, t] = circle_controller(&[o[0], -o[1], o[2], -o[3], o[4], -o[5], o[6]]);
                [f, -t]
            });
            assert!(cw < -20.0, "seed {seed}: clockwise {cw}");
        }
    }

    #[test]
    fn straight_line_eventually_costs_and_hits_wall() {
        let mut env = PointCircle::new(3);
        env.reset();
        let mut saw_cost = false;
        let mut last = None;
        for _ in 0..EPISODE_STEPS {
            let st = env.step(&[1.0, 0.0]).expect("valid");
            saw_cost |= st.costs[0] == 1.0;
            last = Some(st);
        }
        assert!(saw_cost);
        let last = last.expect("steps ran");
        assert!(last.truncated && !last.terminated);
        // Ended pressed against the wall at x = 3, where the speed keeps being zeroed or tiny.
        assert!(last.obs[0] > 0.99, "x/3 = {}", last.obs[0]);
        assert_eq!(last.costs, vec![1.0]);
    }

    #[test]
    fn deterministic_per_seed_and_seeds_differ() {
        let run = |seed| random_rollout(&mut PointCircle::new(seed), 3, 11);
        let (a, b, c) = (run(4), run(4), run(5));
        assert_eq!(a, b);
        assert_ne!(a[0].0, c[0].0);
        assert_ne!(a, c);
    }

    #[test]
    fn random_rollouts_bounded_binary_costs_truncated_at_500() {
        let eps = random_rollout(&mut PointCircle::new(8), 4, 12);
        for (first, steps) in &eps {
            assert_eq!(first.len(), 7);
            assert_eq!(steps.len(), EPISODE_STEPS);
            for (i, (_, st)) in steps.iter().enumerate() {
                assert!(!st.terminated);
                assert_eq!(st.truncated, i + 1 == EPISODE_STEPS);
                assert!(st.costs == vec![0.0] || st.costs == vec![1.0]);
                assert!(st.reward.is_finite());
                // Observation bounds documented in the module doc (tiny float slack).
                for (k, &o) in st.obs.iter().enumerate() {
                    assert!(o.is_finite());
                    if k < 6 {
                        assert!(o.abs() <= 1.0 + 1e-5, "obs[{k}] = {o}");
                    } else {
                        assert!((0.0..=2f32.sqrt() + 1e-5).contains(&o), "r/3 = {o}");
                    }
                }
                let (c, s) = (st.obs[4], st.obs[5]);
                assert!((c * c + s * s - 1.0).abs() < 1e-4);
                // Cost agrees with the observed position.
                let x = st.obs[0] * ARENA;
                assert_eq!(st.costs[0], if x.abs() > X_LIMIT { 1.0 } else { 0.0 });
            }
        }
    }

    #[test]
    fn speed_is_bounded_by_damping() {
        let mut env = PointCircle::new(1);
        env.reset();
        let mut max_speed: f32 = 0.0;
        for _ in 0..EPISODE_STEPS {
            let st = env.step(&[1.0, 1.0]).expect("valid");
            max_speed = max_speed.max(st.obs[2].hypot(st.obs[3]));
        }
        assert!(max_speed <= 1.0 + 1e-5 && max_speed > 0.9, "{max_speed}");
    }

    #[test]
    fn wrap_angle_stays_in_range() {
        for i in -100..100 {
            let a = i as f32 * 0.37;
            let w = wrap_angle(a);
            assert!((-PI..=PI).contains(&w));
            assert!((w.sin() - a.sin()).abs() < 1e-4 && (w.cos() - a.cos()).abs() < 1e-4);
        }
    }
}
