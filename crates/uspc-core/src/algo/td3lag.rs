//! TD3 and TD3-Lag (OmniSafe's `TD3Lag`) over a pluggable cost surrogate.
//!
//! One [`Learner::update`] is one gradient step on a replay batch:
//! 1. twin reward critics towards `r + gamma (1 - terminated) min_j Q_j'(s', a~)` with target
//!    policy smoothing `a~ = clip(pi'(s') + clip(N(0, 0.2), -0.5, 0.5))`;
//! 2. each constraint's [`CostHead`] towards `c + gamma (1 - terminated) C'(s', pi'(s'))`
//!    (and, for USPC, Algorithm 1 on S);
//! 3. every `policy_delay` updates: the actor on
//!    `(-Q_1(s, pi(s)) + sum_i lambda_i C_i(s, pi(s))) / (1 + sum_i lambda_i)`, then polyak
//!    updates of every target network;
//! 4. for Lagrangian algorithms, each lambda_i by its method (`lagrange.method`: Adam on
//!    `-lambda_i (J_c,i - h_i)`, or OmniSafe's PID), once more than `lagrange.warmup_steps`
//!    env steps were collected. The learner counts them as the transitions ever pushed into
//!    the replay buffer it samples from (trainer and service push one per env step, and the
//!    service's saved buffer keeps the count across restarts), so with a warm-up, updates on
//!    batches drawn elsewhere leave lambda frozen.
//!
//! Truncation is never termination: the TD mask is `terminated` only.

use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::{Device, Tensor};

use super::{BatchTensors, Learner, LearnerBase, RewardCritics};
use crate::config::{Algorithm, Config, SurrogateKind};
use crate::error::Result;
use crate::lagrange::Lagrange;
use crate::nn::{layer_sizes, tensor2, Mlp};
use crate::optim::{Adam, AdamConfig};
use crate::problem::{MemberValues, ProblemSpec};
use crate::replay::{Batch, ReplayBuffer};
use crate::rng::{fill_normal, rng_for};
use crate::snapshot::{PolicyHead, PolicySnapshot};
use crate::stats::{HeadStats, UpdateStats};
use crate::surrogate::{build_heads, critic_input};

/// A TD3 / TD3-Lag learner.
#[derive(Debug)]
pub struct Td3Learner {
    /// Algorithm, config, problem, device, cost heads, generator, update count.
    pub(crate) base: LearnerBase,
    pub(crate) actor: Mlp,
    pub(crate) actor_target: Mlp,
    pub(crate) actor_opt: Adam,
    /// Twin reward critics, their targets and their Adam.
    pub(crate) reward: RewardCritics,
    pub(crate) lagrange: Vec<Lagrange>,
    /// The most transitions a sampled buffer held ever (its `total_inserted`): the env steps
    /// the multipliers' warm-up counts. Atomic because [`Learner::sample`] takes `&self`; not
    /// checkpointed, as the next sample before an update sets it again.
    env_steps: AtomicU64,
    /// Cached `[1, act]` action-box tensors.
    mid: Tensor,
    half: Tensor,
    low: Tensor,
    high: Tensor,
    /// FLOPs of the trained-network passes (estimate: forward + 2x for backward).
    train_flops: u64,
}

/// Streams of [`rng_for`]: one per consumer.
pub(crate) const STREAM_WEIGHTS: u64 = 1;
pub(crate) const STREAM_LEARNER: u64 = 2;

impl Td3Learner {
    /// Fresh networks for `algo` on `spec`, all weights drawn from `cfg.seed`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        let td3 = !(algo.is_on_policy() || algo.is_cvpo());
        LearnerBase::check_new(algo, td3, "a TD3 algorithm", &cfg, &spec)?;
        let device = Device::Cpu;
        let mut wrng = rng_for(cfg.seed, STREAM_WEIGHTS);
        let (od, ad) = (spec.obs_dim, spec.act_dim());
        let t = &cfg.td3;
        let opt = |lr: f64| AdamConfig {
            max_grad_norm: t.max_grad_norm,
            ..AdamConfig::with_lr(lr)
        };
        let actor = Mlp::new(&layer_sizes(od, &t.hidden, ad), &mut wrng, &device)?;
        let actor_target = actor.duplicate()?;
        let actor_opt = Adam::new(actor.vars(), opt(t.actor_lr))?;
        let reward =
            RewardCritics::new(2, od + ad, &t.hidden, opt(t.critic_lr), &mut wrng, &device)?;
        let half_range: Vec<f32> = spec
            .act_low
            .iter()
            .zip(&spec.act_high)
            .map(|(l, h)| (h - l) / 2.0)
            .collect();
        let local_sigma = half_range
            .iter()
            .map(|h| h * t.exploration_noise as f32)
            .collect();
        let heads = build_heads(
            algo.surrogate(),
            &cfg,
            &spec,
            &t.hidden,
            opt(t.critic_lr),
            local_sigma,
            &mut wrng,
            &device,
        )?;
        let l = &cfg.lagrange;
        let lagrange = spec
            .cost_limits
            .iter()
            .map(|&h| Lagrange::from_config(l, if algo.constrained() { l.init } else { 0.0 }, h))
            .collect();
        let row = |v: Vec<f32>| Tensor::from_vec(v, (1, ad), &device);
        let mid = row(spec
            .act_low
            .iter()
            .zip(&spec.act_high)
            .map(|(l, h)| (l + h) / 2.0)
            .collect())?;
        let half = row(half_range)?;
        let low = row(spec.act_low.clone())?;
        let high = row(spec.act_high.clone())?;
        Ok(Self {
            base: LearnerBase::new(algo, cfg, spec, device, heads, STREAM_LEARNER),
            actor,
            actor_target,
            actor_opt,
            reward,
            lagrange,
            env_steps: AtomicU64::new(0),
            mid,
            half,
            low,
            high,
            train_flops: 0,
        })
    }

    /// The deterministic policy on `[N, obs]`, squashed into the action box.
    fn policy(&self, net: &Mlp, obs: &Tensor) -> Result<Tensor> {
        Ok(net
            .forward(obs)?
            .tanh()?
            .broadcast_mul(&self.half)?
            .broadcast_add(&self.mid)?)
    }

    fn check_batch(&self, b: &Batch) -> Result<()> {
        self.base.spec.check_batch(b)
    }

    /// `r + gamma (1 - terminated) min_j Q_j'(s', clip(pi'(s') + clip(noise)))`, `[B, 1]`.
    fn reward_targets(
        &mut self,
        next_obs: &Tensor,
        next_det: &Tensor,
        reward: &Tensor,
        not_done_gamma: &Tensor,
    ) -> Result<Tensor> {
        let (n, ad) = next_det.dims2()?;
        let mut noise = vec![0f32; n * ad];
        fill_normal(&mut self.base.rng, &mut noise);
        let (pn, clip) = (
            self.base.cfg.td3.policy_noise as f32,
            self.base.cfg.td3.noise_clip as f32,
        );
        noise
            .iter_mut()
            .for_each(|z| *z = (*z * pn).clamp(-clip, clip));
        let noise = tensor2(&noise, n, ad, &self.base.device)?.broadcast_mul(&self.half)?;
        let next_smooth = (next_det + noise)?
            .broadcast_maximum(&self.low)?
            .broadcast_minimum(&self.high)?;
        self.reward.targets(
            &critic_input(next_obs, &next_smooth)?,
            reward,
            not_done_gamma,
        )
    }

    /// Each constraint's critics towards `c + gamma (1 - terminated) C'(s', pi'(s'))`, then
    /// (USPC heads) Algorithm 1 with anchors around the current policy's actions at `obs`.
    fn cost_heads_step(
        &mut self,
        batch: &Batch,
        t: &BatchTensors,
        not_done_gamma: &Tensor,
        next_x_det: &Tensor,
    ) -> Result<Vec<HeadStats>> {
        let policy_host: Vec<f32> = if self.base.needs_anchors() {
            self.policy(&self.actor, &t.obs)?
                .detach()
                .flatten_all()?
                .to_vec1()?
        } else {
            Vec::new()
        };
        self.base
            .cost_heads_step(batch, t, not_done_gamma, next_x_det, &policy_host, None)
    }

    /// The delayed actor step on the Lagrangian objective (normalised by `1 + sum lambda`),
    /// then polyak updates of every target network; returns the actor loss.
    fn actor_step(&mut self, obs: &Tensor) -> Result<f32> {
        let a_pi = self.policy(&self.actor, obs)?;
        let x_pi = critic_input(obs, &a_pi)?;
        let q_pi = self.reward.net.forward(&x_pi)?.get(0)?;
        let mut objective = q_pi.neg()?;
        let lambda_sum: f64 = self.lagrange.iter().map(|l| l.lambda).sum();
        if self.base.algo.constrained() {
            for (head, l) in self.base.heads.iter().zip(&self.lagrange) {
                if l.lambda > 0.0 {
                    objective = (objective + (head.value(&x_pi)? * l.lambda)?)?;
                }
            }
        }
        let loss = (objective.mean_all()? / (1.0 + lambda_sum))?;
        let grads = loss.backward()?;
        self.actor_opt.step(&grads)?;
        let actor_loss = loss.to_scalar::<f32>()?;
        let tau = self.base.cfg.td3.polyak;
        self.actor_target.polyak_from(&self.actor, tau)?;
        self.base.update_critic_targets(&self.reward, tau)?;
        Ok(actor_loss)
    }

    /// Updates each multiplier (Lagrangian algorithms only) once the env steps counted by
    /// [`Learner::sample`] pass `lagrange.warmup_steps`.
    fn update_multipliers(&mut self) {
        let warmup = self.base.cfg.lagrange.warmup_steps;
        let warm = warmup == 0 || self.env_steps.load(Ordering::Relaxed) > warmup;
        if self.base.algo.constrained() && warm {
            for l in &mut self.lagrange {
                l.update();
            }
        }
    }

    /// The TD targets an update on `batch` would regress on, without updating anything (for
    /// tests and diagnostics): reward targets `[B]` and per constraint the members' own cost
    /// targets `[M][B]`. Uses (and advances) the smoothing-noise generator.
    pub fn td_targets(&mut self, batch: &Batch) -> Result<(Vec<f32>, Vec<MemberValues>)> {
        self.check_batch(batch)?;
        let t = self.base.batch_tensors(batch)?;
        let not_done_gamma = (&t.not_done * self.base.cfg.td3.gamma)?;
        let next_det = self.policy(&self.actor_target, &t.next_obs)?.detach();
        let y = self.reward_targets(&t.next_obs, &next_det, &t.reward, &not_done_gamma)?;
        let next_x = critic_input(&t.next_obs, &next_det)?;
        let mut cost_targets = Vec::with_capacity(self.base.spec.num_costs);
        for (i, head) in self.base.heads.iter().enumerate() {
            let c = t.costs.narrow(1, i, 1)?;
            let targets = head.td_targets(&c, &not_done_gamma, &next_x)?;
            cost_targets.push(targets.squeeze(2)?.to_vec2()?);
        }
        Ok((y.flatten_all()?.to_vec1()?, cost_targets))
    }

    /// Q-values of the target networks at `(s', pi'(s'))` without smoothing noise: reward
    /// twins `[2][B]` and cost members per constraint `[M][B]` (for tests).
    pub fn target_values(&self, next_obs: &[f32]) -> Result<(MemberValues, Vec<MemberValues>)> {
        let n = next_obs.len() / self.base.spec.obs_dim;
        let next_obs = tensor2(next_obs, n, self.base.spec.obs_dim, &self.base.device)?;
        let next_det = self.policy(&self.actor_target, &next_obs)?;
        let x = critic_input(&next_obs, &next_det)?;
        let r = self.reward.target.forward(&x)?.squeeze(2)?.to_vec2()?;
        let c = self
            .base
            .heads
            .iter()
            .map(|h| Ok(h.critics_target.forward(&x)?.squeeze(2)?.to_vec2()?))
            .collect::<Result<Vec<_>>>()?;
        Ok((r, c))
    }

    /// FLOP estimate of the trained-network passes of one update: 2 per multiply-add forward,
    /// twice that backward.
    fn train_flops_per_update(&self, n: usize, actor_step: bool) -> u64 {
        let macs = |sizes: &[usize]| sizes.windows(2).map(|w| w[0] * w[1]).sum::<usize>() as u64;
        let (od, ad) = (self.base.spec.obs_dim, self.base.spec.act_dim());
        let (hidden, ssn_hidden) = (&self.base.cfg.td3.hidden, &self.base.cfg.uspc.ssn_hidden);
        let critic = macs(&layer_sizes(od + ad, hidden, 1));
        let actor = macs(&layer_sizes(od, hidden, ad));
        let ssn = macs(&layer_sizes(od + ad, ssn_hidden, 1));
        let n = n as u64;
        let fwd = |m: u64| 2 * n * m;
        let train = |m: u64| 6 * n * m;
        // reward: target actor + 2 target critics forward, 2 critics trained.
        let mut f = fwd(actor) + 2 * fwd(critic) + 2 * train(critic);
        for h in &self.base.heads {
            let m = h.critics.members() as u64;
            f += m * fwd(critic) + m * train(critic);
            if h.ssn.is_some() {
                f += train(ssn) + fwd(actor);
            }
        }
        if actor_step {
            f += train(actor) + 2 * train(critic);
            for h in &self.base.heads {
                f += match h.cfg.kind {
                    SurrogateKind::Ssn => train(ssn),
                    SurrogateKind::Ucb => h.critics.members() as u64 * train(critic),
                    SurrogateKind::Critic => train(critic),
                };
            }
        }
        f
    }
}

impl Learner for Td3Learner {
    fn base(&self) -> &LearnerBase {
        &self.base
    }

    fn lambdas(&self) -> Vec<f64> {
        self.lagrange.iter().map(|l| l.lambda).collect()
    }

    /// FLOPs done by updates so far (anchor path counted exactly, training passes estimated).
    fn flops(&self) -> u64 {
        self.base.scratch.flops + self.train_flops
    }

    /// Feeds each constraint's multiplier its episode cost (the multipliers' cost window).
    fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()> {
        self.base.check_episode_costs(costs)?;
        for (l, &c) in self.lagrange.iter_mut().zip(costs) {
            l.record_episode(c);
        }
        Ok(())
    }

    /// Uniform one-step batches; notes the buffer's transition count for the warm-up.
    fn sample(&self, buffer: &mut ReplayBuffer, batch: &mut Batch) -> Result<()> {
        self.env_steps
            .fetch_max(buffer.total_inserted(), Ordering::Relaxed);
        buffer.sample_into(batch)
    }

    /// One gradient step on `batch` (see the module docs).
    fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        self.check_batch(batch)?;
        let t = self.base.batch_tensors(batch)?;
        let not_done_gamma = (&t.not_done * self.base.cfg.td3.gamma)?;
        self.base.updates += 1;

        // 1. Reward critics with target policy smoothing.
        let next_det = self.policy(&self.actor_target, &t.next_obs)?.detach();
        let y = self.reward_targets(&t.next_obs, &next_det, &t.reward, &not_done_gamma)?;
        let reward_loss = self.reward.regress(&t.x, &y)?;

        // 2. Cost surrogates.
        let next_x_det = critic_input(&t.next_obs, &next_det)?;
        let heads = self.cost_heads_step(batch, &t, &not_done_gamma, &next_x_det)?;

        // 3. Delayed actor and target updates.
        let actor_loss = if self.base.updates % self.base.cfg.td3.policy_delay == 0 {
            Some(self.actor_step(&t.obs)?)
        } else {
            None
        };

        // 4. Multipliers, frozen for the warm-up as OmniSafe's TD3Lag (the actor loss above
        // uses them all the same). Without a warm-up, batches need not come from `sample`.
        self.update_multipliers();
        self.train_flops += self.train_flops_per_update(batch.size, actor_loss.is_some());
        Ok(UpdateStats {
            reward_loss: reward_loss.to_scalar::<f32>()?,
            actor_loss,
            heads,
            lambdas: self.lambdas(),
        })
    }

    fn policy_snapshot(&self) -> Result<PolicySnapshot> {
        Ok(PolicySnapshot {
            net: self.actor.to_host()?,
            head: PolicyHead::Deterministic,
            low: self.base.spec.act_low.clone(),
            high: self.base.spec.act_high.clone(),
            obs_norm: None,
        })
    }

    fn to_checkpoint(&self) -> Result<Vec<u8>> {
        self.checkpoint_bytes()
    }
}

#[cfg(test)]
mod tests;
