//! Built-in environments: small, pure-Rust, seeded stand-ins for the safe-RL benchmarks.
//!
//! They exist so the learning core can be trained and tested end to end without Python or
//! Safety-Gymnasium. None of them reproduces a Safety-Gymnasium task exactly; each module's doc
//! says what it simplifies.
//!
//! Common contract (every environment):
//! - [`make`] seeds the environment's own RNG, so the sequence of episodes produced by repeated
//!   [`Env::reset`] calls is a pure function of the seed (and the actions taken).
//! - [`Env::step`] rejects an action of the wrong length or with a non-finite entry
//!   ([`Error::Input`]); finite out-of-range entries are CLAMPED to `[act_low, act_high]`, and the
//!   clamped action is what the dynamics, reward and cost see.
//! - Stepping before the first `reset`, or after an episode ended (terminated or truncated), is an
//!   [`Error::Input`]: silently continuing would hand the learner transitions from a dead episode.
//! - Every cost signal is 0 or 1 per step; a constraint is satisfied when the episode's summed cost
//!   is at most the matching entry of [`EnvSpec::cost_limits`].
//! - [`Env::scene`] and [`Env::frame`] describe an episode for drawing (`scene.rs`): the layout
//!   at reset, and the state as `frame_names` values, so a replay of `T` steps is one scene and
//!   `T + 1` frames.

pub mod point_circle;
pub mod point_goal;
pub mod scene;
pub mod toy1d;
pub mod velocity;

pub use scene::{Scene, SceneCircle};

use crate::error::{Error, Result};

/// Static description of an environment, so callers can size networks and buffers before
/// interacting with it.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// Registry name (one of [`ENV_NAMES`]).
    pub name: String,
    /// Length of every observation vector.
    pub obs_dim: usize,
    /// Per-dimension lower action bound; its length is the action dimension.
    pub act_low: Vec<f32>,
    /// Per-dimension upper action bound; same length as `act_low`.
    pub act_high: Vec<f32>,
    /// Number of cost signals returned per step.
    pub num_costs: usize,
    /// Steps after which an episode ends (terminated or truncated, see the env's doc).
    pub max_episode_steps: usize,
    /// Default per-episode cost limit, one per constraint (length `num_costs`).
    pub cost_limits: Vec<f64>,
}

impl EnvSpec {
    /// Action dimension, derived from the bounds so it cannot disagree with them.
    pub fn act_dim(&self) -> usize {
        self.act_low.len()
    }
}

/// Result of one environment step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Observation after the step (for a terminal step: the final observation).
    pub obs: Vec<f32>,
    /// Scalar reward of the step.
    pub reward: f32,
    /// One cost per constraint (length `num_costs`), each 0 or 1.
    pub costs: Vec<f32>,
    /// The episode reached a true terminal state: value targets must not bootstrap.
    pub terminated: bool,
    /// The episode was cut by the time limit: value targets still bootstrap.
    pub truncated: bool,
}

/// A seeded, deterministic episodic environment.
pub trait Env: Send {
    /// Dimensions, bounds and default limits of this environment.
    fn spec(&self) -> &EnvSpec;
    /// Start a new episode (drawing its initial state from the env's own RNG) and return the
    /// first observation.
    fn reset(&mut self) -> Vec<f32>;
    /// Apply an action (clamped to the bounds) and advance one step.
    ///
    /// # Errors
    /// [`Error::Input`] for a wrong action length, a non-finite entry, or a step outside a running
    /// episode (before the first `reset` or after the episode ended).
    fn step(&mut self, action: &[f32]) -> Result<Step>;
    /// A copy in the same state (RNG included) whose episode clock restarts at 0, so a rollout
    /// from here can run past this episode's time limit (Monte Carlo cost-to-go, `diagnose`).
    fn fork(&self) -> Box<dyn Env>;
    /// The current episode's layout (what stays fixed while it runs), as it was at reset; the
    /// names of [`Env::frame`]'s values come with it.
    fn scene(&self) -> Scene;
    /// The current drawable state, one value per [`Scene::frame_names`] entry (world units).
    fn frame(&self) -> Vec<f32>;
}

/// Names accepted by [`make`], in a stable order for help texts and error messages.
pub const ENV_NAMES: &[&str] = &["toy-1d", "point-circle", "velocity", "point-goal"];

/// Build a built-in environment by name, seeding its RNG with `seed`.
///
/// The returned environment must be [`Env::reset`] before its first step.
///
/// # Errors
/// [`Error::Unknown`] (kind `"environment"`) when `name` is not in [`ENV_NAMES`].
pub fn make(name: &str, seed: u64) -> Result<Box<dyn Env>> {
    match name {
        "toy-1d" => Ok(Box::new(toy1d::Toy1d::new(seed))),
        "point-circle" => Ok(Box::new(point_circle::PointCircle::new(seed))),
        "velocity" => Ok(Box::new(velocity::Velocity::new(seed))),
        "point-goal" => Ok(Box::new(point_goal::PointGoal::new(seed))),
        _ => Err(Error::Unknown {
            kind: "environment",
            name: name.to_string(),
            known: ENV_NAMES.join(", "),
        }),
    }
}

/// Validate an action against a spec and return it clamped to the bounds.
///
/// Shared by all environments so the validation rules (and messages) are identical.
pub(crate) fn clamp_action<const N: usize>(spec: &EnvSpec, action: &[f32]) -> Result<[f32; N]> {
    if action.len() != N || spec.act_low.len() != N {
        return Err(Error::Input(format!(
            "{}: action has length {}, expected {}",
            spec.name,
            action.len(),
            spec.act_low.len()
        )));
    }
    let mut out = [0.0f32; N];
    for (i, ((o, &a), (&lo, &hi))) in out
        .iter_mut()
        .zip(action)
        .zip(spec.act_low.iter().zip(&spec.act_high))
        .enumerate()
    {
        if !a.is_finite() {
            return Err(Error::Input(format!(
                "{}: action[{i}] is not finite ({a})",
                spec.name
            )));
        }
        *o = a.clamp(lo, hi);
    }
    Ok(out)
}

/// Error for stepping outside a running episode; one place so every env words it the same.
pub(crate) fn not_running(spec: &EnvSpec) -> Error {
    Error::Input(format!(
        "{}: step called outside a running episode (call reset first; the last episode ended \
         or none was started)",
        spec.name
    ))
}

/// The action of a step, validated and clamped by [`clamp_action`], once the episode is
/// checked to be `running`: how every env's step starts.
pub(crate) fn running_action<const N: usize>(
    running: bool,
    spec: &EnvSpec,
    action: &[f32],
) -> Result<[f32; N]> {
    if !running {
        return Err(not_running(spec));
    }
    clamp_action::<N>(spec, action)
}

/// [`Env::fork`] of an env kept by an [`EpisodeClock`] (`clock` picks it): a boxed copy whose
/// clock restarts at 0, so the copy may run past this episode's time limit.
pub(crate) fn fork_restarted<E: Env + Clone + 'static>(
    env: &E,
    clock: fn(&mut E) -> &mut EpisodeClock,
) -> Box<dyn Env> {
    let mut copy = env.clone();
    clock(&mut copy).t = 0;
    Box::new(copy)
}

/// The episode state of an env that only its time limit ends: steps taken in the episode and
/// whether one is running.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeClock {
    t: usize,
    limit: usize,
    running: bool,
}

impl EpisodeClock {
    /// A clock for episodes of `limit` steps, none running yet.
    pub(crate) fn new(limit: usize) -> Self {
        Self {
            t: 0,
            limit,
            running: false,
        }
    }

    /// Starts an episode (at reset).
    pub(crate) fn start(&mut self) {
        self.t = 0;
        self.running = true;
    }

    /// [`running_action`] for this clock's episode.
    pub(crate) fn action<const N: usize>(
        &self,
        spec: &EnvSpec,
        action: &[f32],
    ) -> Result<[f32; N]> {
        running_action::<N>(self.running, spec, action)
    }

    /// The end of a step: counts it and, at the limit, truncates the episode (never
    /// terminated) and stops it running. `cost` is the step's one binary cost.
    pub(crate) fn step(&mut self, obs: Vec<f32>, reward: f32, cost: bool) -> Step {
        self.t += 1;
        let truncated = self.t >= self.limit;
        if truncated {
            self.running = false;
        }
        Step {
            obs,
            reward,
            costs: vec![if cost { 1.0 } else { 0.0 }],
            terminated: false,
            truncated,
        }
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    //! Rollout helpers shared by the per-environment tests.

    use super::{Env, Step};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// One recorded step: the action taken and what the env returned.
    pub type Record = (Vec<f32>, Step);

    /// Run `episodes` full episodes with uniform random actions in `[-1.5, 1.5]` (so clamping
    /// is exercised), returning each episode's reset observation and its steps.
    pub fn random_rollout(
        env: &mut dyn Env,
        episodes: usize,
        action_seed: u64,
    ) -> Vec<(Vec<f32>, Vec<Record>)> {
        let mut rng = ChaCha8Rng::seed_from_u64(action_seed);
        let act_dim = env.spec().act_dim();
        let mut out = Vec::new();
        for _ in 0..episodes {
            let first = env.reset();
            let mut steps = Vec::new();
            loop {
                let a: Vec<f32> = (0..act_dim).map(|_| rng.random_range(-1.5..1.5)).collect();
                let s = env.step(&a).expect("valid action");
                let end = s.terminated || s.truncated;
                steps.push((a, s));
                if end {
                    break;
                }
                assert!(
                    steps.len() <= env.spec().max_episode_steps,
                    "episode too long"
                );
            }
            out.push((first, steps));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steps `env` with `a` until its episode ends; the number of steps taken.
    fn steps_to_end(env: &mut dyn Env, a: &[f32]) -> usize {
        let mut steps = 0;
        loop {
            let s = env.step(a).expect("running");
            steps += 1;
            if s.terminated || s.truncated {
                return steps;
            }
        }
    }

    #[test]
    fn unknown_name_is_error_unknown() {
        match make("nope", 0) {
            Err(Error::Unknown { kind, name, known }) => {
                assert_eq!(kind, "environment");
                assert_eq!(name, "nope");
                for n in ENV_NAMES {
                    assert!(known.contains(n));
                }
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("expected an error"),
        }
    }

    #[test]
    fn all_names_build_with_consistent_specs() {
        for &n in ENV_NAMES {
            let mut env = make(n, 3).expect("known env");
            let spec = env.spec().clone();
            assert_eq!(spec.name, n);
            assert_eq!(spec.act_low.len(), spec.act_high.len());
            assert_eq!(spec.cost_limits.len(), spec.num_costs);
            assert!(spec.max_episode_steps >= 1);
            let obs = env.reset();
            assert_eq!(obs.len(), spec.obs_dim);
        }
    }

    #[test]
    fn frames_match_their_names_and_scenes_name_their_task() {
        for &n in ENV_NAMES {
            let mut env = make(n, 5).expect("known env");
            env.reset();
            let scene = env.scene();
            assert_eq!(scene.kind, n);
            assert!(!scene.frame_names.is_empty(), "{n}");
            assert!(scene.circles.iter().all(|c| c.r > 0.0), "{n}");
            assert!(scene.values.values().all(|v| v.is_finite()), "{n}");
            let a = vec![0.5; env.spec().act_dim()];
            for _ in 0..3 {
                let frame = env.frame();
                assert_eq!(frame.len(), scene.frame_names.len(), "{n}");
                assert!(frame.iter().all(|v| v.is_finite()), "{n}");
                let s = env.step(&a).expect("running");
                if s.terminated || s.truncated {
                    break;
                }
            }
        }
        let values = |n: &str| make(n, 0).expect("known env").scene().values;
        let pairs = |v: &[(&str, f64)]| -> std::collections::BTreeMap<String, f64> {
            v.iter().map(|&(k, x)| (k.to_string(), x)).collect()
        };
        assert_eq!(values("point-goal"), pairs(&[("arena", 3.0)]));
        assert_eq!(
            values("point-circle"),
            pairs(&[("arena", 3.0), ("radius", 1.5), ("x_limit", 1.125)])
        );
        assert_eq!(
            values("velocity"),
            pairs(&[("speed_limit", 1.0), ("max_speed", 2.0), ("dt", 0.05)])
        );
        assert_eq!(values("toy-1d"), pairs(&[("boundary_slope", 0.5)]));
    }

    #[test]
    fn step_before_reset_and_after_end_is_input_error() {
        for &n in ENV_NAMES {
            let mut env = make(n, 1).expect("known env");
            let a = vec![0.0; env.spec().act_dim()];
            assert!(matches!(env.step(&a), Err(Error::Input(_))), "{n}");
            env.reset();
            assert_eq!(
                steps_to_end(env.as_mut(), &a),
                env.spec().max_episode_steps,
                "{n}"
            );
            assert!(matches!(env.step(&a), Err(Error::Input(_))), "{n}");
            env.reset();
            assert!(env.step(&a).is_ok(), "{n}");
        }
    }

    #[test]
    fn bad_actions_are_input_errors_and_do_not_advance() {
        for &n in ENV_NAMES {
            let mut env = make(n, 2).expect("known env");
            env.reset();
            let d = env.spec().act_dim();
            let mut nan = vec![0.0; d];
            nan[d - 1] = f32::NAN;
            let mut inf = vec![0.0; d];
            inf[0] = f32::INFINITY;
            for bad in [vec![0.0; d + 1], vec![], nan, inf] {
                assert!(matches!(env.step(&bad), Err(Error::Input(_))), "{n}");
            }
            // The episode is still intact: it lasts the full length after the rejected calls.
            let a = vec![0.0; d];
            assert_eq!(
                steps_to_end(env.as_mut(), &a),
                env.spec().max_episode_steps,
                "{n}"
            );
        }
    }

    #[test]
    fn out_of_range_actions_are_clamped() {
        for &n in ENV_NAMES {
            let d = make(n, 0).expect("known env").spec().act_dim();
            let mut a = make(n, 9).expect("known env");
            let mut b = make(n, 9).expect("known env");
            assert_eq!(a.reset(), b.reset());
            for i in 0..5 {
                let big = vec![if i % 2 == 0 { 7.0 } else { -7.0 }; d];
                let edge = vec![if i % 2 == 0 { 1.0 } else { -1.0 }; d];
                let (sa, sb) = (a.step(&big), b.step(&edge));
                let (sa, sb) = (sa.expect("ok"), sb.expect("ok"));
                assert_eq!(sa, sb, "{n}");
                if sa.terminated || sa.truncated {
                    break;
                }
            }
        }
    }
}
