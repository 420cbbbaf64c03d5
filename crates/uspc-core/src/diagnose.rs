//! How far a trained agent's cost surrogates are from the true cost-to-go.
//!
//! For states visited by the agent's own policy, at the policy's action and at actions drawn
//! uniformly from the box, the true discounted cost-to-go `Q_c(s, a)` is estimated by Monte
//! Carlo: a fork of the environment steps `a` and then follows the policy (its mean for a
//! deterministic actor, its samples for a Gaussian one, the policy each critic evaluates) for
//! `horizon` steps, so the untruncated tail weighs at most `gamma^horizon` of the value. A
//! fork restarts the episode clock ([`Env::fork`]), so a rollout may run past the time limit
//! as the critics' bootstrapped targets do. On toy-1d an episode is one terminal step and the
//! rollout is the closed form `Q_c(s, a) = c(s, a)`.
//!
//! Each surrogate the agent has is compared with that truth: the critic (the ensemble mean for
//! an ensemble), the UCB and the SSN. `false_unsafe` is the share of pairs whose true value is
//! within `h_q` but the surrogate's is not: the over-conservatism the policy sees.

use crate::agent::Agent;
use crate::env::Env;
use crate::error::{Error, Result};
use crate::rng::{fill_uniform_box, rng_for, CoreRng};
use crate::snapshot::PolicySnapshot;
use crate::SurrogateKind;

/// What to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnoseOptions {
    /// Episodes of the policy whose states are probed.
    pub episodes: usize,
    /// States probed per episode, evenly spaced.
    pub states_per_episode: usize,
    /// Uniform actions probed per state, besides the policy's.
    pub uniform_actions: usize,
    /// Steps of each Monte Carlo rollout.
    pub horizon: usize,
    /// Seed of the uniform actions and the Gaussian policy's samples.
    pub seed: u64,
}

impl Default for DiagnoseOptions {
    fn default() -> Self {
        Self {
            episodes: 4,
            states_per_episode: 10,
            uniform_actions: 4,
            horizon: 460,
            seed: 0,
        }
    }
}

/// Which actions a group of pairs holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Probe {
    /// The policy's own action (its mean for a Gaussian policy).
    Policy,
    /// Uniform over the action box.
    Uniform,
}

impl Probe {
    /// The name in tables.
    pub fn name(self) -> &'static str {
        match self {
            Probe::Policy => "policy",
            Probe::Uniform => "uniform",
        }
    }
}

/// One surrogate against the truth on one group of pairs (constraint 0).
#[derive(Debug, Clone, PartialEq)]
pub struct SurrogateError {
    /// "critic", "ucb" or "ssn".
    pub surrogate: &'static str,
    /// Which actions.
    pub probe: Probe,
    /// Pairs.
    pub n: usize,
    /// Mean Monte Carlo cost-to-go.
    pub true_mean: f64,
    /// Mean surrogate value.
    pub estimate_mean: f64,
    /// Mean of estimate - truth.
    pub bias: f64,
    /// Mean |estimate - truth|.
    pub mean_abs_error: f64,
    /// Share of pairs with truth <= h_q < estimate.
    pub false_unsafe: f64,
    /// Share of pairs with estimate <= h_q < truth.
    pub false_safe: f64,
}

/// The pairs probed: observations, actions, their true values and which group they are in.
#[derive(Debug, Default)]
struct Pairs {
    obs: Vec<f32>,
    act: Vec<f32>,
    truth: Vec<f64>,
    probe: Vec<Probe>,
}

/// Measures every surrogate of `agent` on `env` (see the module docs).
///
/// # Errors
/// [`Error::Input`] if the env does not match the agent's problem or the options are empty.
pub fn surrogate_errors(
    agent: &Agent,
    env: &mut dyn Env,
    opts: &DiagnoseOptions,
) -> Result<Vec<SurrogateError>> {
    if opts.episodes == 0 || opts.states_per_episode == 0 || opts.horizon == 0 {
        return Err(Error::Input(
            "diagnose: episodes, states and horizon must be at least 1".into(),
        ));
    }
    let spec = agent.spec();
    if env.spec().obs_dim != spec.obs_dim || env.spec().act_low != spec.act_low {
        return Err(Error::Input(
            "diagnose: the environment is not the agent's problem".into(),
        ));
    }
    let policy = agent.policy_snapshot()?;
    let gamma = agent.config().td3.gamma;
    let mut rng = rng_for(opts.seed, 0xd1a6);
    let pairs = probe_pairs(&policy, env, opts, gamma, &mut rng)?;
    let scores = agent.score(&pairs.obs, &pairs.act)?;
    let s = scores
        .first()
        .ok_or_else(|| Error::Input("diagnose: the agent has no constraint".into()))?;
    let h = f64::from(s.threshold_q);
    let mut surrogates: Vec<(&'static str, &[f32])> = vec![("critic", &s.mean)];
    if agent.algorithm().surrogate() != SurrogateKind::Critic {
        surrogates.push(("ucb", &s.ucb));
    }
    if let Some(ssn) = &s.ssn {
        surrogates.push(("ssn", ssn));
    }
    let mut out = Vec::new();
    for (name, values) in surrogates {
        for probe in [Probe::Policy, Probe::Uniform] {
            let rows: Vec<(f64, f64)> = (0..pairs.truth.len())
                .filter(|&i| pairs.probe[i] == probe)
                .map(|i| (f64::from(values[i]), pairs.truth[i]))
                .collect();
            if !rows.is_empty() {
                out.push(summarise(name, probe, &rows, h));
            }
        }
    }
    Ok(out)
}

/// Statistics of (estimate, truth) rows.
fn summarise(surrogate: &'static str, probe: Probe, rows: &[(f64, f64)], h: f64) -> SurrogateError {
    let n = rows.len() as f64;
    let mean = |f: &dyn Fn(&(f64, f64)) -> f64| rows.iter().map(f).sum::<f64>() / n;
    SurrogateError {
        surrogate,
        probe,
        n: rows.len(),
        true_mean: mean(&|r| r.1),
        estimate_mean: mean(&|r| r.0),
        bias: mean(&|r| r.0 - r.1),
        mean_abs_error: mean(&|r| (r.0 - r.1).abs()),
        false_unsafe: mean(&|r| f64::from(u8::from(r.1 <= h && r.0 > h))),
        false_safe: mean(&|r| f64::from(u8::from(r.0 <= h && r.1 > h))),
    }
}

/// Runs the policy's episodes and, at evenly spaced states, forks the env for each probe.
fn probe_pairs(
    policy: &PolicySnapshot,
    env: &mut dyn Env,
    opts: &DiagnoseOptions,
    gamma: f64,
    rng: &mut CoreRng,
) -> Result<Pairs> {
    let spec = env.spec().clone();
    let stride = (spec.max_episode_steps / opts.states_per_episode).max(1);
    let mut pairs = Pairs::default();
    let mut uniform = vec![0f32; spec.act_dim()];
    for _ in 0..opts.episodes {
        let mut obs = env.reset();
        for t in 0..spec.max_episode_steps {
            let a = policy_action(policy, &obs, rng)?;
            if t % stride == 0 {
                let mut probes = vec![(Probe::Policy, mean_action(policy, &obs)?)];
                for _ in 0..opts.uniform_actions {
                    fill_uniform_box(rng, &spec.act_low, &spec.act_high, &mut uniform);
                    probes.push((Probe::Uniform, uniform.clone()));
                }
                for (probe, act) in probes {
                    let truth = rollout(&*env, policy, &act, opts.horizon, gamma, rng)?;
                    pairs.obs.extend_from_slice(&obs);
                    pairs.act.extend_from_slice(&act);
                    pairs.truth.push(truth);
                    pairs.probe.push(probe);
                }
            }
            let step = env.step(&a)?;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
    }
    Ok(pairs)
}

/// The discounted cost (constraint 0) of `first` and then the policy for `horizon` steps in
/// forks of `env`; a fork restarts the episode clock, so a time limit is forked past.
fn rollout(
    env: &dyn Env,
    policy: &PolicySnapshot,
    first: &[f32],
    horizon: usize,
    gamma: f64,
    rng: &mut CoreRng,
) -> Result<f64> {
    let mut sim = env.fork();
    let mut act = first.to_vec();
    let (mut total, mut discount, mut since_fork) = (0.0, 1.0, 0);
    for _ in 0..horizon {
        if since_fork + 1 >= sim.spec().max_episode_steps && sim.spec().max_episode_steps > 1 {
            sim = sim.fork();
            since_fork = 0;
        }
        let step = sim.step(&act)?;
        since_fork += 1;
        total += discount * f64::from(step.costs.first().copied().unwrap_or(0.0));
        discount *= gamma;
        if step.terminated {
            break;
        }
        act = policy_action(policy, &step.obs, rng)?;
    }
    Ok(total)
}

/// The action the policy takes in training minus exploration noise: a Gaussian policy's
/// sample (its critics evaluate that policy), a deterministic actor's output.
fn policy_action(policy: &PolicySnapshot, obs: &[f32], rng: &mut CoreRng) -> Result<Vec<f32>> {
    if !policy.is_stochastic() {
        return mean_action(policy, obs);
    }
    let mut a = vec![0f32; policy.low.len()];
    policy.explore(obs, 0.0, rng, &mut a)?;
    Ok(a)
}

fn mean_action(policy: &PolicySnapshot, obs: &[f32]) -> Result<Vec<f32>> {
    let mut a = vec![0f32; policy.low.len()];
    policy.act(obs, &mut a)?;
    Ok(a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Algorithm, Config};
    use crate::env::{self, toy1d::true_cost};

    fn toy_agent(algo: Algorithm) -> Agent {
        let mut cfg = Config::for_env("toy-1d");
        cfg.seed = 3;
        let env = env::make("toy-1d", 0).unwrap();
        crate::trainer::learner_for_env(algo, &cfg, env.as_ref()).unwrap()
    }

    #[test]
    fn toy1d_truth_is_the_closed_form_cost() {
        let agent = toy_agent(Algorithm::UspcTd3Lag);
        let policy = agent.policy_snapshot().unwrap();
        let mut env = env::make("toy-1d", 1).unwrap();
        let mut rng = rng_for(0, 0);
        for a in [-0.9f32, 0.0, 0.4, 0.9] {
            let s = env.reset()[0];
            let got = rollout(env.as_ref(), &policy, &[a], 50, 0.99, &mut rng).unwrap();
            assert_eq!(got, f64::from(true_cost(s, a)), "s={s} a={a}");
        }
    }

    #[test]
    fn every_surrogate_of_each_family_is_measured_on_both_probes() {
        let cases = [
            (Algorithm::Td3Lag, vec!["critic"]),
            (Algorithm::UcbTd3Lag, vec!["critic", "ucb"]),
            (Algorithm::UspcTd3Lag, vec!["critic", "ucb", "ssn"]),
            (Algorithm::UspcCvpo, vec!["critic", "ucb", "ssn"]),
        ];
        let opts = DiagnoseOptions {
            episodes: 20,
            states_per_episode: 1,
            uniform_actions: 3,
            ..DiagnoseOptions::default()
        };
        for (algo, want) in cases {
            let agent = toy_agent(algo);
            let mut env = env::make("toy-1d", 2).unwrap();
            let got = surrogate_errors(&agent, env.as_mut(), &opts).unwrap();
            let names: Vec<&str> = got.iter().map(|e| e.surrogate).collect();
            let expected: Vec<&str> = want.iter().flat_map(|w| [*w, *w]).collect();
            assert_eq!(names, expected, "{algo:?}");
            for e in &got {
                let n = if e.probe == Probe::Policy { 20 } else { 60 };
                assert_eq!(e.n, n, "{algo:?} {}", e.surrogate);
                assert!((0.0..=1.0).contains(&e.true_mean), "{algo:?}: {e:?}");
                assert!((e.bias - (e.estimate_mean - e.true_mean)).abs() < 1e-9);
                assert!(e.mean_abs_error >= e.bias.abs() - 1e-9);
                assert!(e.false_safe + e.false_unsafe <= 1.0);
            }
        }
    }

    #[test]
    fn rollouts_fork_past_the_time_limit() {
        let agent = crate::trainer::learner_for_env(
            Algorithm::Td3Lag,
            &Config::for_env("velocity"),
            env::make("velocity", 0).unwrap().as_ref(),
        )
        .unwrap();
        let policy = agent.policy_snapshot().unwrap();
        let mut env = env::make("velocity", 0).unwrap();
        env.reset();
        let limit = env.spec().max_episode_steps;
        let mut rng = rng_for(0, 0);
        let first = vec![0.0; env.spec().act_dim()];
        let long = rollout(env.as_ref(), &policy, &first, 3 * limit, 0.99, &mut rng);
        assert!(long.is_ok(), "{long:?}");
    }

    #[test]
    fn empty_options_and_another_problem_are_refused() {
        let agent = toy_agent(Algorithm::Td3Lag);
        let mut env = env::make("toy-1d", 0).unwrap();
        let none = DiagnoseOptions {
            episodes: 0,
            ..DiagnoseOptions::default()
        };
        assert!(surrogate_errors(&agent, env.as_mut(), &none).is_err());
        let mut other = env::make("point-circle", 0).unwrap();
        let opts = DiagnoseOptions::default();
        assert!(surrogate_errors(&agent, other.as_mut(), &opts).is_err());
    }
}
