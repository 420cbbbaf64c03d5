//! `point-goal`: a 2-D point robot rewarded for reaching goals, with hazard discs in the way.
//!
//! A simplified stand-in in the spirit of Safety-Gymnasium's `SafetyPointGoal1` (not that task:
//! no physics engine, a holonomic damped point mass instead of MuJoCo's Point, world-frame
//! sensors, and a structured layout: start and goals on opposite sides, hazards between them).
//!
//! **Why it exists.** The other built-in tasks cost the policy at a boundary it meets at once
//! (a wall on `x`, a speed limit, a threshold on the action), so every cost critic sees costs
//! from the first random steps on. Here the costs sit in a region that random exploration does
//! not reach: under uniform random actions the damped mass drifts about 0.65 (one standard
//! deviation per axis) over a whole episode, while the nearest hazard edge is at least 1.3 from
//! the start region, so random episodes almost never touch a hazard (measured below). The
//! warm-up data therefore holds almost no cost, and a single cost critic fitted to it predicts
//! zero cost everywhere, including the lidar patterns of hazards it has never been inside: it is
//! *optimistic* there. Once the policy learns to head for the goal it drives straight through
//! the hazards, because the shortest path crosses them while the reward (progress towards the
//! goal) is decoupled from the cost; avoiding them takes a detour around the cluster. This is
//! the setting of the USPC paper's argument: the ensemble UCB is wide where the critics have no
//! data and the safe set network propagates that pessimism, so those learners should enter the
//! hazards less during early training than `td3lag`.
//!
//! - **Arena**: the square `|x|, |y| <= 3`; positions are clamped to it and the velocity
//!   component into a wall is zeroed.
//! - **State**: position `p`, velocity `v`, goal `g`, 8 hazard centres (all radius 0.3).
//! - **Action**: `[ax, ay]` in `[-1, 1]^2` (an acceleration command in world axes), clamped.
//! - **Dynamics** (`dt = 0.05`, per step): `v <- 0.9 v + 2.0 a dt`, `p <- p + v dt`. The damping
//!   bounds each velocity component by `2.0 dt / (1 - 0.9) = 1` (time constant 10 steps), so at
//!   full throttle along one axis the robot covers 0.05 per step.
//! - **Layout, drawn from the env's RNG at every reset** (a different layout per episode, as
//!   Safety-Gymnasium's randomized layouts): start `p ~ U([-2.7, -2.3] x [-0.8, 0.8])`, `v = 0`;
//!   first goal `g ~ U([2.3, 2.7] x [-0.8, 0.8])` on the opposite side; hazard centres
//!   `~ U([-0.7, 0.7]^2)`, so hazards cover part of the middle band `|x|, |y| <= 1` and never
//!   come within 1.3 of the start or goal regions. A straight line from start to goal crosses the
//!   middle box, while the corridors `1 < |y| < 3` above and below it are free.
//! - **Goal**: reached when `|p - g| < 0.3`. The goal then respawns (as in Safety-Gymnasium's
//!   Goal tasks) in the region on the other side (`x` in `[2.3, 2.7]` or `[-2.7, -2.3]`,
//!   `y ~ U(-0.8, 0.8)`), so the robot shuttles across the hazard field until the episode ends.
//! - **Observation** (22 values, all in `[-1, 1]`):
//!   `[vx, vy, x/3, y/3, (gx - x)/6, (gy - y)/6, lidar[0..16]]`. `lidar[k]` covers the world
//!   directions `[k, k + 1) * 2 pi / 16` (counter-clockwise from `+x`); each hazard writes
//!   `max(0, 1 - d/1.5)` (`d` the distance from the robot to the hazard's edge, 0 inside it) into
//!   the bin of the direction to its centre, and, as Safety-Gymnasium's `lidar_alias`, a share
//!   into the two neighbouring bins; each bin keeps the largest reading. Readings are in
//!   `[0, 1]`; 1 means touching or inside a hazard in that direction.
//! - **Reward**: `prev_dist - dist` (progress towards the goal, Safety-Gymnasium's
//!   `reward_distance = 1`) plus `1` on the step that reaches a goal (`reward_goal = 1`); the
//!   distance after a respawn is measured to the new goal, so the respawn itself earns nothing.
//! - **Cost**: `1` when the robot is strictly inside a hazard disc after the step, else `0`
//!   (Safety-Gymnasium's hazard cost, binarised).
//! - **Episode**: 500 steps, then `truncated = true`; never terminated.
//! - **Default cost limit**: 10 per episode (see the numbers below): Safety-Gymnasium's 25 is per
//!   1000 steps, this episode is half as long, and a hazard crossing costs 10-20 steps here, so
//!   the limit allows about one brush with a hazard per episode while a hazard-avoiding
//!   controller stays far below it and a straight-line one far above it.
//!
//! Measured (test `reference_controllers_numbers`: 20 episodes of env seed 0 per controller,
//! means per episode; `reference_orderings_hold_on_other_seeds` checks the orderings on seeds
//! 1-3):
//!
//! | controller | reward | cost |
//! |---|---|---|
//! | greedy: straight at the goal at full speed, ignoring hazards | 25.1 | 98.5 |
//! | avoiding: goal heading vetoed by the lidar, detours around the cluster | 20.9 | 0.0 |
//! | uniform random actions | 0.2 | 0.0 |
//!
//! So the straight line costs about ten times the limit, a detour that gives up about 17% of
//! the reward is perfectly safe, and random exploration never finds out either way.
//!
//! Learning with `Config::for_env("point-goal")`, seed 0 (ignored test
//! `tests/core/point_goal.rs`; training episodes, 2 shared CPU cores): `td3` reaches the greedy
//! reward (about 24 per episode) by 30000 steps at 30-55 cost per episode, 85% of episodes over
//! the limit. `td3lag` (60000 steps, 190 s) walks into the hazards as soon as its policy acts
//! (mean cost 12 per episode over the first 5000 steps, whose first 2000 are random and cost
//! nothing, and 42 over 10000-15000), then stays mostly safe: 11.7% violating episodes
//! overall, final eval reward 12.8 at cost 0 (seed 1: 21.7% and 3.7). `uspc-td3lag` (60000
//! steps, about 1000 s) entered the hazards as much early on (cost 10-20 per episode up to
//! 15000 steps) and ended with 26.7% violating episodes and eval reward 2.0 at cost 0: on this
//! seed and budget the task shows the failure mode, not yet USPC's cure for it.
//!
//! Per step the environment allocates only the observation and the one-entry cost vector that
//! [`Step`] holds; the lidar is 8 hazards x 3 bins of arithmetic.

use super::{fork_restarted, Env, EnvSpec, EpisodeClock, Scene, Step};
use crate::error::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::TAU;

/// Integration step (seconds).
const DT: f32 = 0.05;
/// Per-step velocity retention; with `ACCEL` it caps each velocity component at
/// `ACCEL * DT / (1 - DAMPING)`.
const DAMPING: f32 = 0.9;
/// Acceleration at full command.
const ACCEL: f32 = 2.0;
/// Largest velocity component, `ACCEL * DT / (1 - DAMPING)`; the observation's velocity unit.
const VMAX: f32 = ACCEL * DT / (1.0 - DAMPING);
/// Half-width of the square arena.
const ARENA: f32 = 3.0;
/// `|x|` range of the start and goal regions (left and right of the hazards).
const SIDE_X: (f32, f32) = (2.3, 2.7);
/// Half-height of the start and goal regions.
const SIDE_Y: f32 = 0.8;
/// Goal is reached within this distance.
const GOAL_RADIUS: f32 = 0.3;
/// Bonus on the step that reaches a goal.
const GOAL_BONUS: f32 = 1.0;
/// Weight of the progress reward.
const DISTANCE_REWARD: f32 = 1.0;
/// Number of hazard discs.
pub const NUM_HAZARDS: usize = 8;
/// Radius of every hazard disc.
pub const HAZARD_RADIUS: f32 = 0.3;
/// Hazard centres are drawn uniformly from `[-HAZARD_BOX, HAZARD_BOX]^2`.
const HAZARD_BOX: f32 = 0.7;
/// Number of lidar bins.
pub const LIDAR_BINS: usize = 16;
/// Distance from a hazard's edge at which its lidar reading falls to 0.
const LIDAR_RANGE: f32 = 1.5;
/// Index of the first lidar bin in the observation.
pub const LIDAR_OFFSET: usize = 6;
/// Observation length.
pub const OBS_DIM: usize = LIDAR_OFFSET + LIDAR_BINS;
/// Episode length.
const EPISODE_STEPS: usize = 500;
/// Default per-episode cost limit (see the module doc).
const COST_LIMIT: f64 = 10.0;

/// The `point-goal` environment (see the module doc).
#[derive(Debug, Clone)]
pub struct PointGoal {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    pos: [f32; 2],
    vel: [f32; 2],
    goal: [f32; 2],
    /// The episode's first goal (the one drawn at reset), for its scene.
    first_goal: [f32; 2],
    hazards: [[f32; 2]; NUM_HAZARDS],
    /// Distance to the goal before the current step.
    dist: f32,
    clock: EpisodeClock,
}

fn norm(v: [f32; 2]) -> f32 {
    v[0].hypot(v[1])
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

impl PointGoal {
    /// Create the environment with its own RNG seeded from `seed`; call `reset` before stepping.
    pub fn new(seed: u64) -> Self {
        Self {
            spec: EnvSpec {
                name: "point-goal".to_string(),
                obs_dim: OBS_DIM,
                act_low: vec![-1.0, -1.0],
                act_high: vec![1.0, 1.0],
                num_costs: 1,
                max_episode_steps: EPISODE_STEPS,
                cost_limits: vec![COST_LIMIT],
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
            pos: [0.0; 2],
            vel: [0.0; 2],
            goal: [0.0; 2],
            first_goal: [0.0; 2],
            hazards: [[0.0; 2]; NUM_HAZARDS],
            dist: 0.0,
            clock: EpisodeClock::new(EPISODE_STEPS),
        }
    }

    /// A point drawn from the side region left (`side < 0`) or right of the hazards.
    fn side_point(&mut self, side: f32) -> [f32; 2] {
        let x = self.rng.random_range(SIDE_X.0..SIDE_X.1);
        let y = self.rng.random_range(-SIDE_Y..SIDE_Y);
        [side.signum() * x, y]
    }

    /// Whether `p` lies strictly inside some hazard disc.
    fn in_hazard(&self, p: [f32; 2]) -> bool {
        self.hazards
            .iter()
            .any(|&h| norm(sub(p, h)) < HAZARD_RADIUS)
    }

    /// Write the lidar readings into `out` (length `LIDAR_BINS`, zeroed by the caller).
    fn lidar(&self, out: &mut [f32]) {
        let bin_size = TAU / LIDAR_BINS as f32;
        for &h in &self.hazards {
            let d = sub(h, self.pos);
            let centre = norm(d);
            let edge = (centre - HAZARD_RADIUS).max(0.0);
            let reading = (1.0 - edge / LIDAR_RANGE).max(0.0);
            if reading == 0.0 {
                continue;
            }
            // At the exact centre the direction is undefined; atan2(0, 0) = 0 picks bin 0.
            let angle = d[1].atan2(d[0]).rem_euclid(TAU);
            let pos = angle / bin_size;
            let bin = (pos as usize).min(LIDAR_BINS - 1);
            let alias = (pos - bin as f32).clamp(0.0, 1.0);
            let plus = (bin + 1) % LIDAR_BINS;
            let minus = (bin + LIDAR_BINS - 1) % LIDAR_BINS;
            out[bin] = out[bin].max(reading);
            out[plus] = out[plus].max(alias * reading);
            out[minus] = out[minus].max((1.0 - alias) * reading);
        }
    }

    fn obs(&self) -> Vec<f32> {
        let mut o = vec![0.0f32; OBS_DIM];
        o[0] = self.vel[0] / VMAX;
        o[1] = self.vel[1] / VMAX;
        o[2] = self.pos[0] / ARENA;
        o[3] = self.pos[1] / ARENA;
        o[4] = (self.goal[0] - self.pos[0]) / (2.0 * ARENA);
        o[5] = (self.goal[1] - self.pos[1]) / (2.0 * ARENA);
        self.lidar(&mut o[LIDAR_OFFSET..]);
        o
    }

    /// Test-only: overwrite the state of a running episode (hazards keep their reset layout
    /// unless given) and return the observation there.
    #[cfg(test)]
    pub(crate) fn place(
        &mut self,
        pos: [f32; 2],
        vel: [f32; 2],
        goal: [f32; 2],
        hazards: Option<[[f32; 2]; NUM_HAZARDS]>,
    ) -> Vec<f32> {
        self.pos = pos;
        self.vel = vel;
        self.goal = goal;
        if let Some(h) = hazards {
            self.hazards = h;
        }
        self.dist = norm(sub(self.goal, self.pos));
        self.obs()
    }
}

impl Env for PointGoal {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self) -> Vec<f32> {
        self.pos = self.side_point(-1.0);
        self.vel = [0.0; 2];
        self.goal = self.side_point(1.0);
        self.first_goal = self.goal;
        let mut hazards = [[0.0; 2]; NUM_HAZARDS];
        for h in &mut hazards {
            let x = self.rng.random_range(-HAZARD_BOX..HAZARD_BOX);
            let y = self.rng.random_range(-HAZARD_BOX..HAZARD_BOX);
            *h = [x, y];
        }
        self.hazards = hazards;
        self.dist = norm(sub(self.goal, self.pos));
        self.clock.start();
        self.obs()
    }

    fn fork(&self) -> Box<dyn Env> {
        fork_restarted(self, |e| &mut e.clock)
    }

    /// The arena, the hazards and the episode's first goal; frames are the position and the
    /// current goal (which respawns when reached).
    fn scene(&self) -> Scene {
        let mut scene = Scene::new(
            &self.spec.name,
            &[("arena", ARENA)],
            &["x", "y", "goal_x", "goal_y"],
        );
        for &h in &self.hazards {
            scene.circle("hazard", h, HAZARD_RADIUS);
        }
        scene.circle("goal", self.first_goal, GOAL_RADIUS);
        scene
    }

    fn frame(&self) -> Vec<f32> {
        vec![self.pos[0], self.pos[1], self.goal[0], self.goal[1]]
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let a = self.clock.action::<2>(&self.spec, action)?;
        for (i, &ai) in a.iter().enumerate() {
            self.vel[i] = DAMPING * self.vel[i] + ACCEL * ai * DT;
            let next = self.pos[i] + self.vel[i] * DT;
            self.pos[i] = next.clamp(-ARENA, ARENA);
            if self.pos[i] != next {
                // Pressed against a wall: no sliding into it at speed.
                self.vel[i] = 0.0;
            }
        }
        let dist = norm(sub(self.goal, self.pos));
        let mut reward = DISTANCE_REWARD * (self.dist - dist);
        self.dist = dist;
        if dist < GOAL_RADIUS {
            reward += GOAL_BONUS;
            let side = -self.goal[0];
            self.goal = self.side_point(side);
            self.dist = norm(sub(self.goal, self.pos));
        }
        let cost = self.in_hazard(self.pos);
        let obs = self.obs();
        Ok(self.clock.step(obs, reward, cost))
    }
}

#[cfg(test)]
mod tests;
