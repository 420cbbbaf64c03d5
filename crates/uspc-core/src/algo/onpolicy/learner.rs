//! The on-policy learner (`ppo`, `ppo-lag`, `cppo-pid`, `cpo`): one [`OnPolicyLearner`]
//! update per epoch of fresh experience, as OmniSafe 0.5's `PolicyGradient._update`.
//!
//! 1. The epoch's observations are normalised with the statistics its policy acted with; the
//!    current critics (the behaviour policy's: they only move in updates) give `V_r`, `V_c`.
//! 2. GAE per path ([`super::rollout::gae`]): reward advantages standardised, cost advantages
//!    mean-centred; value targets `adv + V`.
//! 3. The multiplier steps once on `J_c` before the policy (PPO-Lag: Adam; CPPO-PID: PID).
//! 4. The actor and critics update: PPO's clipped passes ([`super::ppo`]) or CPO's
//!    trust-region step then critic passes ([`super::cpo`]).
//! 5. The epoch's observations join the normaliser; the version (the update count) goes up
//!    by one, and the actor's learning rate decays linearly over the run's epochs.

use candle_core::{Device, Tensor};

use super::actor::{self, Dist, OnPolicyActor};
use super::critic::ValueCritic;
use super::normalizer::ObsNormalizer;
use super::rollout::{gae, standardise, Rollout};
use crate::algo::{Learner, LearnerBase};
use crate::config::{Algorithm, Config};
use crate::error::{Error, Result};
use crate::lagrange::Lagrange;
use crate::nn::{tensor2, HostLayer, HostMlp};
use crate::optim::{Adam, AdamConfig};
use crate::problem::ProblemSpec;
use crate::replay::{Batch, ReplayBuffer};
use crate::rng::rng_for;
use crate::snapshot::{PolicyHead, PolicySnapshot};
use crate::stats::{HeadStats, UpdateStats};

/// Streams of [`rng_for`] (distinct from TD3's 1, 2 and CVPO's 11, 12).
pub(crate) const STREAM_WEIGHTS: u64 = 21;
pub(crate) const STREAM_LEARNER: u64 = 22;

/// An on-policy learner.
#[derive(Debug)]
pub struct OnPolicyLearner {
    /// Algorithm, config, problem, device, generator (minibatch shuffles), version. Its cost
    /// heads are empty: V_c is no Q_c.
    pub(crate) base: LearnerBase,
    pub(crate) actor: OnPolicyActor,
    /// The PPO family's actor Adam (CPO steps by its own trust-region rule and never uses it).
    pub(crate) actor_opt: Adam,
    pub(crate) reward: ValueCritic,
    pub(crate) costs: Vec<ValueCritic>,
    pub(crate) normalizer: ObsNormalizer,
    /// One per constraint; PPO and CPO keep theirs at 0 and use only its `J_c` window.
    pub(crate) lagrange: Vec<Lagrange>,
    /// CPO's cost dual `nu*` of the last step (reported as its multiplier).
    pub(crate) cpo_nu: f64,
}

/// One epoch, ready for the updates: every tensor `[N, ..]` over the epoch's transitions.
pub(crate) struct EpochData {
    pub obs: Tensor,
    pub act: Tensor,
    pub logp: Tensor,
    pub adv_r: Tensor,
    pub adv_c: Vec<Tensor>,
    pub target_r: Tensor,
    pub target_c: Vec<Tensor>,
    pub old: Dist,
    pub n: usize,
}

/// What an epoch's updates measured.
#[derive(Debug, Default)]
pub(crate) struct EpochStats {
    pub reward_loss: f32,
    pub cost_losses: Vec<f32>,
    pub actor_loss: f32,
}

impl OnPolicyLearner {
    /// Fresh networks for an on-policy algorithm on `spec`, weights drawn from `cfg.seed`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        LearnerBase::check_new(algo, algo.is_on_policy(), "on-policy", &cfg, &spec)?;
        if algo == Algorithm::Cpo && spec.num_costs != 1 {
            return Err(Error::Config(
                "cpo handles one constraint (its step has one cost direction)".into(),
            ));
        }
        let device = Device::Cpu;
        let o = &cfg.onpolicy;
        let mut wrng = rng_for(cfg.seed, STREAM_WEIGHTS);
        let (od, ad) = (spec.obs_dim, spec.act_dim());
        let opt = |lr: f64| AdamConfig {
            max_grad_norm: Some(o.max_grad_norm),
            ..AdamConfig::with_lr(lr)
        };
        let actor = OnPolicyActor::new(od, &o.hidden, ad, &mut wrng, &device)?;
        let actor_opt = Adam::new(actor.vars(), opt(o.actor_lr))?;
        let critic = |rng: &mut _| {
            ValueCritic::new(
                od,
                &o.hidden,
                opt(o.critic_lr),
                o.critic_norm_coef,
                rng,
                &device,
            )
        };
        let reward = critic(&mut wrng)?;
        let costs = (0..spec.num_costs)
            .map(|_| critic(&mut wrng))
            .collect::<Result<_>>()?;
        let lagrange = multipliers(algo, &cfg, &spec);
        Ok(Self {
            normalizer: ObsNormalizer::new(od, o.obs_clip),
            base: LearnerBase::new(algo, cfg, spec, device, Vec::new(), STREAM_LEARNER),
            actor,
            actor_opt,
            reward,
            costs,
            lagrange,
            cpo_nu: 0.0,
        })
    }

    /// Epochs in the run's step budget (for the learning-rate decay).
    fn total_epochs(&self) -> u64 {
        let c = &self.base.cfg;
        c.train.steps.div_ceil(c.onpolicy.steps_per_epoch).max(1)
    }

    /// Normalised `[rows, obs]` observations as a tensor.
    fn normalised(&self, obs: &[f32], rows: usize) -> Result<Tensor> {
        let od = self.base.spec.obs_dim;
        match (
            self.base.cfg.onpolicy.obs_normalize,
            self.normalizer.scale(),
        ) {
            (true, Some(s)) => tensor2(&s.apply(obs), rows, od, &self.base.device),
            _ => tensor2(obs, rows, od, &self.base.device),
        }
    }

    /// Executed actions in half-width units around the box's middle.
    fn unit_actions(&self, act: &[f32], rows: usize) -> Result<Tensor> {
        let s = &self.base.spec;
        let d = s.act_dim();
        let u: Vec<f32> = act
            .iter()
            .enumerate()
            .map(|(i, &a)| {
                let (l, h) = (s.act_low[i % d], s.act_high[i % d]);
                (a - (l + h) / 2.0) / ((h - l) / 2.0)
            })
            .collect();
        tensor2(&u, rows, d, &self.base.device)
    }

    fn check_rollout(&self, r: &Rollout) -> Result<usize> {
        let s = &self.base.spec;
        let n = r.len();
        let ok = n > 0
            && r.obs.len() == n * s.obs_dim
            && r.act.len() == n * s.act_dim()
            && r.costs.len() == n * s.num_costs
            && r.last_obs.len() == r.paths.len() * s.obs_dim
            && r.paths.iter().map(|p| p.len).sum::<usize>() == n;
        if !ok {
            return Err(Error::Input("rollout does not match the problem".into()));
        }
        Ok(n)
    }

    /// Steps 1-2 of the module docs.
    fn prepare(&self, r: &Rollout) -> Result<EpochData> {
        let n = self.check_rollout(r)?;
        let (o, nc) = (&self.base.cfg.onpolicy, self.base.spec.num_costs);
        let obs = self.normalised(&r.obs, n)?;
        let last = self.normalised(&r.last_obs, r.paths.len())?;
        let dev = &self.base.device;
        let vec1 = |v: Vec<f32>| Tensor::from_vec(v, n, dev);
        let mut rew = gae(
            r,
            &r.reward,
            &self.reward.values(&obs)?,
            &self.reward.values(&last)?,
            o.gamma,
            o.lam,
        )?;
        standardise(&mut rew.adv, true);
        let (mut adv_c, mut target_c) = (Vec::new(), Vec::new());
        for (k, critic) in self.costs.iter().enumerate() {
            let signal: Vec<f32> = r.costs.iter().skip(k).step_by(nc).copied().collect();
            let (v, lv) = (critic.values(&obs)?, critic.values(&last)?);
            let mut c = gae(r, &signal, &v, &lv, o.gamma, o.lam_c)?;
            standardise(&mut c.adv, false);
            adv_c.push(vec1(c.adv)?);
            target_c.push(vec1(c.target)?);
        }
        let act = self.unit_actions(&r.act, n)?;
        let old = self.actor.dist_detached(&obs)?;
        let logp = actor::log_prob(&old, &act)?.detach();
        Ok(EpochData {
            obs,
            act,
            logp,
            adv_r: vec1(rew.adv)?,
            adv_c,
            target_r: vec1(rew.target)?,
            target_c,
            old,
            n,
        })
    }

    /// `(A_r - sum_i lambda_i A_c,i) / (1 + sum_i lambda_i)`: OmniSafe's Lagrangian advantage
    /// surrogate (PPO's is `A_r`: its multipliers stay 0).
    pub(crate) fn surrogate_adv(&self, adv_r: &Tensor, adv_c: &[Tensor]) -> Result<Tensor> {
        let lambdas: Vec<f64> = self.lagrange.iter().map(|l| l.lambda).collect();
        let sum: f64 = lambdas.iter().sum();
        if sum == 0.0 {
            return Ok(adv_r.clone());
        }
        let mut a = adv_r.clone();
        for (l, c) in lambdas.iter().zip(adv_c) {
            a = (a - (c * *l)?)?;
        }
        Ok((a / (1.0 + sum))?)
    }

    /// Steps the critics once on minibatch rows `idx`; returns the losses.
    pub(crate) fn critic_step(&mut self, d: &EpochData, idx: &Tensor) -> Result<(f32, Vec<f32>)> {
        let obs = d.obs.index_select(idx, 0)?;
        let r = self.reward.step(&obs, &d.target_r.index_select(idx, 0)?)?;
        let mut c = Vec::with_capacity(self.costs.len());
        for (critic, t) in self.costs.iter_mut().zip(&d.target_c) {
            c.push(critic.step(&obs, &t.index_select(idx, 0)?)?);
        }
        Ok((r, c))
    }

    /// One shuffled pass's minibatch index tensors (the learner's generator shuffles).
    pub(crate) fn minibatches(&mut self, n: usize, size: usize) -> Result<Vec<Tensor>> {
        use rand::seq::SliceRandom;
        let mut order: Vec<u32> = (0..n as u32).collect();
        order.shuffle(&mut self.base.rng);
        order
            .chunks(size.max(1))
            .map(|c| Ok(Tensor::from_slice(c, c.len(), &self.base.device)?))
            .collect()
    }

    /// Step 3: the multipliers' once-per-epoch update (PPO-Lag, CPPO-PID).
    fn update_multipliers(&mut self) {
        if matches!(self.base.algo, Algorithm::PpoLag | Algorithm::CppoPid) {
            for l in &mut self.lagrange {
                l.update();
            }
        }
    }

    /// The first constraint's `J_c - h` (CPO's `ep_costs`); before any episode finished, no
    /// violation is known and `J_c` counts as 0.
    pub(crate) fn cost_violation(&self) -> f64 {
        self.lagrange
            .first()
            .map_or(0.0, |l| l.mean_episode_cost().unwrap_or(0.0) - l.cost_limit)
    }

    /// Step 5's learning-rate decay: `lr * (1 - epochs / total)` for the next epoch, as
    /// PyTorch's `LinearLR(start 1, end 0)` stepped once per epoch.
    pub(crate) fn decay_lr(&mut self) {
        let o = &self.base.cfg.onpolicy;
        if !o.linear_lr_decay {
            return;
        }
        let done = self.base.updates.min(self.total_epochs()) as f64;
        let frac = 1.0 - done / self.total_epochs() as f64;
        self.actor_opt.set_lr(o.actor_lr * frac);
    }
}

/// One multiplier per constraint from `[lagrange]` (Adam for PPO-Lag, PID for CPPO-PID, as
/// `lagrange.method` says); unconstrained PPO and CPO start theirs at 0 and never step them.
fn multipliers(algo: Algorithm, cfg: &Config, spec: &ProblemSpec) -> Vec<Lagrange> {
    let stepped = matches!(algo, Algorithm::PpoLag | Algorithm::CppoPid);
    let init = if stepped { cfg.lagrange.init } else { 0.0 };
    spec.cost_limits
        .iter()
        .map(|&h| Lagrange::from_config(&cfg.lagrange, init, h))
        .collect()
}

impl Learner for OnPolicyLearner {
    fn base(&self) -> &LearnerBase {
        &self.base
    }

    /// The Lagrange multipliers (PPO-Lag, CPPO-PID), CPO's cost dual `nu*` of its last step,
    /// or PPO's zeros.
    fn lambdas(&self) -> Vec<f64> {
        if self.base.algo == Algorithm::Cpo {
            return vec![self.cpo_nu];
        }
        self.lagrange.iter().map(|l| l.lambda).collect()
    }

    /// Not counted for the on-policy family.
    fn flops(&self) -> u64 {
        0
    }

    fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()> {
        self.base.check_episode_costs(costs)?;
        for (l, &c) in self.lagrange.iter_mut().zip(costs) {
            l.record_episode(c);
        }
        Ok(())
    }

    fn sample(&self, _buffer: &mut ReplayBuffer, _batch: &mut Batch) -> Result<()> {
        Err(Error::Input(
            "an on-policy learner updates on whole epochs, not replay batches".into(),
        ))
    }

    fn update(&mut self, _batch: &Batch) -> Result<UpdateStats> {
        Err(Error::Input(
            "an on-policy learner updates on whole epochs, not replay batches".into(),
        ))
    }

    fn steps_per_epoch(&self) -> Option<u64> {
        Some(self.base.cfg.onpolicy.steps_per_epoch)
    }

    fn update_epoch(&mut self, rollout: &Rollout) -> Result<UpdateStats> {
        let data = self.prepare(rollout)?;
        self.update_multipliers();
        let stats = if self.base.algo == Algorithm::Cpo {
            super::cpo::update(self, &data)?
        } else {
            super::ppo::update(self, &data)?
        };
        self.normalizer.push(&rollout.obs)?;
        self.base.updates += 1;
        self.decay_lr();
        Ok(UpdateStats {
            reward_loss: stats.reward_loss,
            actor_loss: Some(stats.actor_loss),
            heads: stats
                .cost_losses
                .iter()
                .map(|&critic_loss| HeadStats {
                    critic_loss,
                    ..Default::default()
                })
                .collect(),
            lambdas: self.lambdas(),
        })
    }

    /// The mean network with the log-stds as extra outputs of constant value (zero weights,
    /// the log-std as bias), read by [`PolicyHead::LinearGaussian`], behind the normaliser.
    fn policy_snapshot(&self) -> Result<PolicySnapshot> {
        let mean = self.actor.mean.to_host()?;
        let act = self.actor.log_std.elem_count();
        let log_std: Vec<f32> = self.actor.log_std.as_tensor().to_vec1()?;
        let mut layers = mean.layers().to_vec();
        let last = layers
            .pop()
            .ok_or_else(|| Error::Input("actor has no layers".into()))?;
        let mut w = Vec::with_capacity(last.din * 2 * act);
        for row in last.w.chunks(act) {
            w.extend_from_slice(row);
            w.extend(std::iter::repeat_n(0.0, act));
        }
        let mut b = last.b.clone();
        b.extend(log_std);
        layers.push(HostLayer {
            din: last.din,
            dout: 2 * act,
            w,
            b,
        });
        let s = &self.base.spec;
        Ok(PolicySnapshot {
            net: HostMlp::new(layers)?.with_activation(mean.activation()),
            head: PolicyHead::LinearGaussian,
            low: s.act_low.clone(),
            high: s.act_high.clone(),
            obs_norm: self
                .base
                .cfg
                .onpolicy
                .obs_normalize
                .then(|| self.normalizer.scale())
                .flatten(),
        })
    }

    fn to_checkpoint(&self) -> Result<Vec<u8>> {
        self.checkpoint_bytes()
    }
}
