//! The in-process training loop: one built-in environment, a replay buffer and a learner.
//!
//! Per env step: act (uniform random during `start_steps`, then the policy plus Gaussian
//! exploration noise), store the transition, account the episode, and after `update_after`
//! steps run `utd_ratio` gradient updates per step, every `update_every` steps. Every
//! `eval_every` steps, `eval_episodes` deterministic episodes run on a separate environment
//! instance. The loop is synchronous and does no I/O; callers watch it through a callback.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::agent::Agent;
use crate::algo::onpolicy::RolloutBuilder;
use crate::config::{Algorithm, Config};
use crate::env::{make, Env};
use crate::error::Result;
use crate::problem::ProblemSpec;
use crate::replay::{Batch, ReplayBuffer, ReplayDims, Transition};
use crate::rng::{fill_uniform_box, rng_for, CoreRng};
use crate::snapshot::PolicySnapshot;
use crate::stats::UpdateStats;

const STREAM_EXPLORE: u64 = 3;
const STREAM_REPLAY: u64 = 4;
const STREAM_ENV: u64 = 5;
const STREAM_EVAL_ENV: u64 = 6;

/// One finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Undiscounted reward return.
    pub reward: f64,
    /// Undiscounted cost return per constraint.
    pub costs: Vec<f64>,
    /// Steps.
    pub length: u32,
    /// Some cost return exceeded its limit.
    pub violated: bool,
    /// Env step count when it ended (training clock).
    pub env_step: u64,
}

/// What the progress callback sees.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    /// Env steps so far.
    pub env_steps: u64,
    /// Gradient updates so far.
    pub updates: u64,
    /// Finished training episodes.
    pub episodes: usize,
    /// Mean reward return of the last 10 training episodes.
    pub mean_reward_last10: f64,
    /// Mean total cost return of the last 10 training episodes.
    pub mean_cost_last10: f64,
    /// Share of training episodes that violated a limit.
    pub violation_rate: f64,
    /// Multipliers.
    pub lambdas: Vec<f64>,
    /// Env steps per second since start.
    pub steps_per_sec: f64,
}

/// End-of-run summary, also written as JSON by `uspc train --summary-json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Algorithm name.
    pub algorithm: String,
    /// Environment name.
    pub env: String,
    /// Seed.
    pub seed: u64,
    /// Finished training episodes.
    pub episodes: usize,
    /// Mean reward return of the last 10 training episodes.
    pub mean_reward_last10: f64,
    /// Mean total cost return of the last 10 training episodes.
    pub mean_cost_last10: f64,
    /// Share of training episodes whose cost return exceeded the limit.
    pub violation_rate: f64,
    /// Env steps.
    pub env_steps: u64,
    /// Gradient updates.
    pub updates: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Episode cost limits.
    pub cost_limits: Vec<f64>,
    /// Final multipliers.
    pub lambdas: Vec<f64>,
    /// Last deterministic evaluation: mean reward, mean total cost, violation rate.
    pub eval: Option<EvalResult>,
}

/// A deterministic evaluation round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Env step it ran at.
    pub env_step: u64,
    /// Episodes.
    pub episodes: usize,
    /// Mean reward return.
    pub mean_reward: f64,
    /// Mean total cost return.
    pub mean_cost: f64,
    /// Share of episodes that violated a limit.
    pub violation_rate: f64,
}

/// Builds a learner for a built-in environment.
pub fn learner_for_env(algo: Algorithm, cfg: &Config, env: &dyn Env) -> Result<Agent> {
    let s = env.spec();
    let env_limits = s.cost_limits.clone();
    let spec = ProblemSpec {
        obs_dim: s.obs_dim,
        act_low: s.act_low.clone(),
        act_high: s.act_high.clone(),
        num_costs: s.num_costs,
        episode_len: s.max_episode_steps,
        cost_limits: cfg.cost_limits(&env_limits, s.num_costs)?,
    };
    Agent::new(algo, cfg.clone(), spec)
}

/// An env, a buffer and a learner, stepped together.
pub struct Trainer {
    env_name: String,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    learner: Agent,
    buffer: ReplayBuffer,
    batch: Batch,
    rng: CoreRng,
    policy: PolicySnapshot,
    episodes: Vec<EpisodeRecord>,
    evals: Vec<EvalResult>,
    env_steps: u64,
    /// Fractional update credit, so non-integer UTD ratios average out exactly.
    update_credit: f64,
    last_update: Option<UpdateStats>,
    /// The epoch being collected, for an on-policy learner (which uses no replay).
    rollout: Option<RolloutBuilder<u32>>,
}

impl Trainer {
    /// A trainer for `algo` on the built-in environment `env_name`.
    pub fn new(env_name: &str, algo: Algorithm, cfg: Config) -> Result<Self> {
        cfg.validate()?;
        let env = make(
            env_name,
            rng_for(cfg.seed, STREAM_ENV).get_seed()[0] as u64 ^ cfg.seed.wrapping_mul(0x9E37),
        )?;
        let eval_env = make(env_name, cfg.seed.wrapping_add(1_000_003) ^ STREAM_EVAL_ENV)?;
        let learner = learner_for_env(algo, &cfg, env.as_ref())?;
        let s = env.spec();
        let dims = ReplayDims {
            obs_dim: s.obs_dim,
            act_dim: s.act_dim(),
            num_costs: s.num_costs,
        };
        let on_policy = learner.steps_per_epoch().is_some();
        // An on-policy learner keeps its epoch in `rollout`; the buffer is a stand-in.
        let capacity = if on_policy {
            1
        } else {
            cfg.train.buffer_capacity
        };
        let buffer = ReplayBuffer::new(dims, capacity, cfg.seed ^ STREAM_REPLAY)?;
        let batch = Batch::new(&dims, cfg.train.batch_size);
        let policy = learner.policy_snapshot()?;
        Ok(Self {
            env_name: env_name.to_string(),
            env,
            eval_env,
            learner,
            buffer,
            batch,
            rng: rng_for(cfg.seed, STREAM_EXPLORE),
            policy,
            episodes: Vec::new(),
            evals: Vec::new(),
            env_steps: 0,
            update_credit: 0.0,
            last_update: None,
            rollout: on_policy.then(|| RolloutBuilder::new(dims)),
        })
    }

    /// The learner.
    pub fn learner(&self) -> &Agent {
        &self.learner
    }

    /// Finished training episodes.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// Evaluation rounds so far.
    pub fn evals(&self) -> &[EvalResult] {
        &self.evals
    }

    /// The last update's statistics.
    pub fn last_update(&self) -> Option<&UpdateStats> {
        self.last_update.as_ref()
    }

    /// The learner, its replay buffer and its batch, to go on updating without the env (the
    /// update-step bench times a trained learner on its own data).
    pub fn into_parts(self) -> (Agent, ReplayBuffer, Batch) {
        (self.learner, self.buffer, self.batch)
    }

    fn explore(&mut self, obs: &[f32], out: &mut [f32]) -> Result<()> {
        let cfg = self.learner.config();
        let s = self.env.spec();
        // Every action of an on-policy epoch comes from its policy: no uniform warm-up.
        if self.env_steps < cfg.train.start_steps && self.rollout.is_none() {
            fill_uniform_box(&mut self.rng, &s.act_low, &s.act_high, out);
            return Ok(());
        }
        let sigma = cfg.td3.exploration_noise as f32;
        self.policy.explore(obs, sigma, &mut self.rng, out)
    }

    fn summary_stats(&self) -> (f64, f64, f64) {
        let last: Vec<&EpisodeRecord> = self.episodes.iter().rev().take(10).collect();
        let n = last.len().max(1) as f64;
        let r = last.iter().map(|e| e.reward).sum::<f64>() / n;
        let c = last
            .iter()
            .map(|e| e.costs.iter().sum::<f64>())
            .sum::<f64>()
            / n;
        let v = self.episodes.iter().filter(|e| e.violated).count() as f64
            / self.episodes.len().max(1) as f64;
        (r, c, v)
    }

    /// The progress numbers now.
    pub fn progress(&self, started: Instant) -> Progress {
        let (r, c, v) = self.summary_stats();
        Progress {
            env_steps: self.env_steps,
            updates: self.learner.updates(),
            episodes: self.episodes.len(),
            mean_reward_last10: r,
            mean_cost_last10: c,
            violation_rate: v,
            lambdas: self.learner.lambdas(),
            steps_per_sec: self.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
        }
    }

    /// Runs `eval_episodes` deterministic episodes on the evaluation environment.
    pub fn evaluate(&mut self, episodes: u32) -> Result<EvalResult> {
        let limits = self.learner.spec().cost_limits.clone();
        let d = self.eval_env.spec().act_dim();
        let (mut rs, mut cs, mut viol) = (0.0, 0.0, 0usize);
        let mut act = vec![0f32; d];
        for _ in 0..episodes {
            let mut obs = self.eval_env.reset();
            let (mut r, mut c) = (0.0, vec![0.0; limits.len()]);
            loop {
                self.policy.act(&obs, &mut act)?;
                let step = self.eval_env.step(&act)?;
                r += step.reward as f64;
                for (ci, x) in c.iter_mut().zip(&step.costs) {
                    *ci += *x as f64;
                }
                obs = step.obs;
                if step.terminated || step.truncated {
                    break;
                }
            }
            rs += r;
            cs += c.iter().sum::<f64>();
            viol += c.iter().zip(&limits).any(|(x, h)| x > h) as usize;
        }
        let n = episodes.max(1) as f64;
        let res = EvalResult {
            env_step: self.env_steps,
            episodes: episodes as usize,
            mean_reward: rs / n,
            mean_cost: cs / n,
            violation_rate: viol as f64 / n,
        };
        self.evals.push(res.clone());
        Ok(res)
    }

    /// An on-policy learner's update once its epoch holds `steps` transitions.
    fn epoch_if_full(&mut self, steps: u64) -> Result<()> {
        let Some(r) = self.rollout.as_mut() else {
            return Ok(());
        };
        if (r.len() as u64) < steps {
            return Ok(());
        }
        let epoch = r.take();
        self.last_update = Some(self.learner.update_epoch(&epoch)?);
        self.policy = self.learner.policy_snapshot()?;
        Ok(())
    }

    /// Runs the configured number of env steps, calling `on_progress` about every
    /// `progress_every` steps and at the end.
    pub fn run(
        &mut self,
        progress_every: u64,
        mut on_progress: impl FnMut(&Progress),
    ) -> Result<Summary> {
        let started = Instant::now();
        let cfg = self.learner.config().clone();
        let limits = self.learner.spec().cost_limits.clone();
        let d = self.env.spec().act_dim();
        let mut obs = self.env.reset();
        let mut act = vec![0f32; d];
        let (mut ep_r, mut ep_c, mut ep_len) = (0.0f64, vec![0.0f64; limits.len()], 0u32);
        for _ in 0..cfg.train.steps {
            self.explore(&obs, &mut act)?;
            let step = self.env.step(&act)?;
            let t = Transition {
                obs: &obs,
                act: &act,
                reward: step.reward,
                costs: &step.costs,
                next_obs: &step.obs,
                terminated: step.terminated,
                truncated: step.truncated,
            };
            self.store(&t)?;
            self.env_steps += 1;
            ep_r += step.reward as f64;
            ep_len += 1;
            for (c, x) in ep_c.iter_mut().zip(&step.costs) {
                *c += *x as f64;
            }
            if step.terminated || step.truncated {
                self.end_episode(ep_r, &mut ep_c, ep_len, &limits)?;
                ep_r = 0.0;
                ep_len = 0;
                obs = self.env.reset();
            } else {
                obs = step.obs;
            }
            if let Some(steps) = self.learner.steps_per_epoch() {
                self.epoch_if_full(steps)?;
            } else {
                self.updates_if_due(&cfg)?;
            }
            if cfg.train.eval_every > 0 && self.env_steps % cfg.train.eval_every == 0 {
                self.evaluate(cfg.train.eval_episodes)?;
            }
            if progress_every > 0 && self.env_steps % progress_every == 0 {
                on_progress(&self.progress(started));
            }
        }
        on_progress(&self.progress(started));
        Ok(self.summary(cfg.seed, limits, started))
    }

    /// Stores a transition in the on-policy epoch, or else in the replay buffer.
    fn store(&mut self, t: &Transition<'_>) -> Result<()> {
        match self.rollout.as_mut() {
            Some(r) => r.push(0, t),
            None => self.buffer.push(t),
        }
    }

    /// Records a finished episode (its cost returns also go to the learner's multipliers) and
    /// resets `costs` to zeros for the next one.
    fn end_episode(
        &mut self,
        reward: f64,
        costs: &mut Vec<f64>,
        length: u32,
        limits: &[f64],
    ) -> Result<()> {
        let violated = costs.iter().zip(limits).any(|(c, h)| c > h);
        self.learner.record_episode_costs(costs)?;
        self.episodes.push(EpisodeRecord {
            reward,
            costs: std::mem::replace(costs, vec![0.0; limits.len()]),
            length,
            violated,
            env_step: self.env_steps,
        });
        Ok(())
    }

    /// An off-policy learner's updates: past `update_after`, every `update_every` steps,
    /// `update_every * utd_ratio` of them (fractions carry over), then a fresh policy.
    fn updates_if_due(&mut self, cfg: &Config) -> Result<()> {
        if self.env_steps >= cfg.train.update_after && self.env_steps % cfg.train.update_every == 0
        {
            self.update_credit += cfg.train.update_every as f64 * cfg.train.utd_ratio;
            while self.update_credit >= 1.0 {
                self.update_credit -= 1.0;
                self.learner.sample(&mut self.buffer, &mut self.batch)?;
                self.last_update = Some(self.learner.update(&self.batch)?);
            }
            self.policy = self.learner.policy_snapshot()?;
        }
        Ok(())
    }

    /// The end-of-run summary of a run that began at `started`.
    fn summary(&self, seed: u64, cost_limits: Vec<f64>, started: Instant) -> Summary {
        let (r, c, v) = self.summary_stats();
        Summary {
            algorithm: self.learner.algorithm().name().to_string(),
            env: self.env_name.clone(),
            seed,
            episodes: self.episodes.len(),
            mean_reward_last10: r,
            mean_cost_last10: c,
            violation_rate: v,
            env_steps: self.env_steps,
            updates: self.learner.updates(),
            seconds: started.elapsed().as_secs_f64(),
            cost_limits,
            lambdas: self.learner.lambdas(),
            eval: self.evals.last().cloned(),
        }
    }
}
