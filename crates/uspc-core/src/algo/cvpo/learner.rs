//! The CVPO learner (and its USPC / UCB variants): one [`CvpoLearner::update`] per batch.
//!
//! 1. Twin reward critics and each constraint's [`CostHead`] regress on n-step targets
//!    `R^(n) + gamma^n (1 - terminated) Q'(s_{t+n}, a')` with `a' ~ pi(s_{t+n})` (the batch's
//!    `discount` carries `gamma^n`, shortened at episode ends); USPC heads also run
//!    Algorithm 1, with local anchors from the policy's own Gaussian (paper, section 4.3).
//! 2. E-step: K actions per state from the old policy; `Q_r` (min of the twins) and the
//!    surrogate `C_i` at each; the dual over (eta, lambda) solved to tolerance, warm-started
//!    from the previous update ([`super::dual`]); weights `softmax_k((Q_r - lambda.C)/eta)`.
//!    The surrogate replaces `Q_c` here and only here.
//! 3. M-step: weighted maximum likelihood under the decoupled KL bounds ([`super::mstep`]);
//!    the old policy then catches up with the actor.
//! 4. Polyak updates of the critics' targets (tau 0.05).

use candle_core::{Device, Tensor};

use super::dual::{self, DualProblem, DualSettings};
use super::gaussian::GaussianActor;
use super::mstep::{MStep, MStepConfig};
use crate::algo::{BatchTensors, Learner, LearnerBase, RewardCritics};
use crate::config::{Algorithm, Config};
use crate::error::{Error, Result};
use crate::nn::{obs_act, tensor2, EnsembleMlp, HostMlp};
use crate::optim::{Adam, AdamConfig};
use crate::problem::ProblemSpec;
use crate::replay::{Batch, ReplayBuffer};
use crate::rng::rng_for;
use crate::snapshot::PolicySnapshot;
use crate::stats::{HeadStats, UpdateStats};
use crate::surrogate::build_heads;

/// Streams of [`rng_for`] (distinct from TD3's, which use 1 and 2).
pub(crate) const STREAM_WEIGHTS: u64 = 11;
pub(crate) const STREAM_LEARNER: u64 = 12;

/// A CVPO learner.
#[derive(Debug)]
pub struct CvpoLearner {
    /// Algorithm, config, problem, device, cost heads, generator, update count.
    pub(crate) base: LearnerBase,
    pub(crate) actor: GaussianActor,
    pub(crate) actor_old: GaussianActor,
    pub(crate) actor_opt: Adam,
    /// Twin reward critics, their targets and their Adam.
    pub(crate) reward: RewardCritics,
    pub(crate) mstep: MStep,
    /// Last dual solution, the next warm start.
    pub(crate) eta: f64,
    pub(crate) lambdas: Vec<f64>,
    dual_settings: DualSettings,
    /// Dual iterations of the last update (diagnostics).
    last_dual_iterations: usize,
}

impl CvpoLearner {
    /// Fresh networks for a CVPO variant on `spec`, weights drawn from `cfg.seed`.
    pub fn new(algo: Algorithm, cfg: Config, spec: ProblemSpec) -> Result<Self> {
        LearnerBase::check_new(algo, algo.is_cvpo(), "a CVPO algorithm", &cfg, &spec)?;
        let device = Device::Cpu;
        let mut wrng = rng_for(cfg.seed, STREAM_WEIGHTS);
        let (od, ad) = (spec.obs_dim, spec.act_dim());
        let c = &cfg.cvpo;
        let clip = cfg.td3.max_grad_norm;
        let opt = |lr: f64| AdamConfig {
            max_grad_norm: clip,
            ..AdamConfig::with_lr(lr)
        };
        let actor = GaussianActor::new(
            od,
            &c.hidden,
            spec.act_low.clone(),
            spec.act_high.clone(),
            &mut wrng,
        )?;
        let actor_old = actor.duplicate()?;
        let actor_opt = Adam::new(actor.vars(), opt(c.actor_lr))?;
        let reward = RewardCritics::new(
            c.reward_critics,
            od + ad,
            &c.hidden,
            opt(c.critic_lr),
            &mut wrng,
            &device,
        )?;
        // Local anchors come from the policy's own std, so no fixed sigma.
        let heads = build_heads(
            algo.surrogate(),
            &cfg,
            &spec,
            &c.hidden,
            opt(c.critic_lr),
            vec![0.0; ad],
            &mut wrng,
            &device,
        )?;
        let mstep = MStep::new(MStepConfig {
            eps_mean: c.mstep_kl_mean,
            eps_std: c.mstep_kl_std,
            alpha_lr: c.mstep_alpha_lr,
            alpha_max: c.mstep_alpha_max,
            iterations: c.mstep_iterations,
            ..MStepConfig::default()
        })?;
        Ok(Self {
            lambdas: vec![0.0; spec.num_costs],
            eta: 1.0,
            base: LearnerBase::new(algo, cfg, spec, device, heads, STREAM_LEARNER),
            actor,
            actor_old,
            actor_opt,
            reward,
            mstep,
            // FSRL clamps both duals to [1e-6, 20]; an infeasible batch then saturates lambda
            // at 20 rather than 1e6, keeping some reward signal in the weights.
            dual_settings: DualSettings {
                eta_max: 20.0,
                lambda_max: 20.0,
                ..DualSettings::default()
            },
            last_dual_iterations: 0,
        })
    }

    /// The E-step's temperature of the last update.
    pub fn eta(&self) -> f64 {
        self.eta
    }

    /// Dual-solver iterations of the last update.
    pub fn last_dual_iterations(&self) -> usize {
        self.last_dual_iterations
    }

    fn check_batch(&self, b: &Batch) -> Result<()> {
        self.base.spec.check_batch(b)?;
        if b.discount.len() != b.size
            || b.discount
                .iter()
                .any(|d| !(d.is_finite() && (0.0..=1.0).contains(d)))
        {
            return Err(Error::Input(
                "batch lacks valid n-step discounts (use sample_nstep_into)".into(),
            ));
        }
        Ok(())
    }

    /// Regresses the reward critics on their n-step targets, next actions sampled from the
    /// policy (one draw per state). Returns the loss and the `(s', a')` critic inputs, which
    /// the cost heads bootstrap from too.
    fn reward_critic_step(
        &mut self,
        batch: &Batch,
        t: &BatchTensors,
        bootstrap: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (n, ad) = (batch.size, self.base.spec.act_dim());
        let mut next_act = Vec::new();
        self.actor
            .sample(&batch.next_obs, 1, &mut self.base.rng, &mut next_act)?;
        let next_x = obs_act(&t.next_obs, &tensor2(&next_act, n, ad, &self.base.device)?)?;
        let y = self.reward.targets(&next_x, &t.reward, bootstrap)?;
        Ok((self.reward.regress(&t.x, &y)?, next_x))
    }

    /// Each constraint's critics on their n-step targets, then (USPC heads) Algorithm 1 with
    /// local anchors from the policy's own Gaussian at `obs`.
    fn cost_heads_step(
        &mut self,
        batch: &Batch,
        t: &BatchTensors,
        bootstrap: &Tensor,
        next_x: &Tensor,
    ) -> Result<Vec<HeadStats>> {
        let (mean_host, std_host) = if self.base.needs_anchors() {
            let (m, s) = self.actor.dist(&t.obs)?;
            (
                m.detach().flatten_all()?.to_vec1()?,
                s.detach().flatten_all()?.to_vec1()?,
            )
        } else {
            (Vec::new(), Vec::new())
        };
        self.base
            .cost_heads_step(batch, t, bootstrap, next_x, &mean_host, Some(&std_host))
    }

    /// The E-step: `K` actions per state from the old policy, the dual over (eta, lambda)
    /// solved from the last solution (kept as the next warm start), and the sample weights.
    /// Returns the samples (`[B * K, act]`) and their weights (`[B * K]`).
    fn e_step(&mut self, batch: &Batch) -> Result<(Vec<f32>, Vec<f32>)> {
        let n = batch.size;
        let k = self.base.cfg.cvpo.samples;
        let mut samples = Vec::new();
        self.actor_old
            .sample(&batch.obs, k, &mut self.base.rng, &mut samples)?;
        let q_r = min_twin_host(&self.reward.net, &batch.obs, n, &samples, k)?;
        let c_vals = self
            .base
            .heads
            .iter()
            .map(|h| h.value_host(&batch.obs, n, &samples, k))
            .collect::<Result<Vec<_>>>()?;
        let thresholds: Vec<f64> = self
            .base
            .heads
            .iter()
            .map(|h| h.cfg.target.h_q as f64)
            .collect();
        let problem = DualProblem {
            q: &q_r,
            c: c_vals.iter().map(|v| v.as_slice()).collect(),
            states: n,
            samples: k,
            eps: self.base.cfg.cvpo.estep_kl,
            thresholds,
        };
        let sol = dual::solve(
            &problem,
            Some((self.eta, &self.lambdas)),
            &self.dual_settings,
        )?;
        let mut w = vec![0f32; n * k];
        dual::weights(&problem, sol.eta, &sol.lambdas, &mut w)?;
        self.eta = sol.eta;
        self.lambdas = sol.lambdas;
        self.last_dual_iterations = sol.iterations;
        Ok((samples, w))
    }
}

impl Learner for CvpoLearner {
    fn base(&self) -> &LearnerBase {
        &self.base
    }

    /// The E-step's multipliers of the last update.
    fn lambdas(&self) -> Vec<f64> {
        self.lambdas.clone()
    }

    /// FLOPs of the anchor path so far (the E-step and training passes are not counted).
    fn flops(&self) -> u64 {
        self.base.scratch.flops
    }

    /// CVPO's multipliers come from each batch's dual, not from episode costs; the costs are
    /// only validated.
    fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()> {
        self.base.check_episode_costs(costs)
    }

    /// n-step batches (`ReplayBuffer::sample_nstep_into`), whose `discount` is the bootstrap
    /// multiplier.
    fn sample(&self, buffer: &mut ReplayBuffer, batch: &mut Batch) -> Result<()> {
        let c = &self.base.cfg;
        buffer.sample_nstep_into(batch, c.cvpo.n_step, c.td3.gamma as f32)
    }

    /// The Gaussian actor for acting (mean for evaluation, samples for exploration).
    fn policy_snapshot(&self) -> Result<PolicySnapshot> {
        Ok(PolicySnapshot {
            net: self.actor.net.to_host()?,
            head: GaussianActor::HEAD,
            low: self.base.spec.act_low.clone(),
            high: self.base.spec.act_high.clone(),
            obs_norm: None,
        })
    }

    /// One update (see the module docs). The batch must come from
    /// `ReplayBuffer::sample_nstep_into` (its `discount` is the bootstrap multiplier).
    fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        self.check_batch(batch)?;
        let t = self.base.batch_tensors(batch)?;
        let discount = tensor2(&batch.discount, batch.size, 1, &self.base.device)?;
        let bootstrap = (&t.not_done * discount)?;

        // 1. Critics on n-step targets, next actions sampled from the policy.
        let (reward_loss, next_x) = self.reward_critic_step(batch, &t, &bootstrap)?;
        let heads = self.cost_heads_step(batch, &t, &bootstrap, &next_x)?;

        // 2. E-step on the old policy's samples.
        let (samples, w) = self.e_step(batch)?;

        // 3. M-step, then the old policy catches up.
        let m = self.mstep.run(
            &self.actor,
            &self.actor_old,
            &mut self.actor_opt,
            &t.obs,
            &samples,
            &w,
            self.base.cfg.cvpo.samples,
        )?;
        self.actor_old.sync_from(&self.actor)?;

        // 4. Critic targets.
        self.base
            .update_critic_targets(&self.reward, self.base.cfg.cvpo.tau)?;
        self.base.updates += 1;
        Ok(UpdateStats {
            reward_loss: reward_loss.to_scalar::<f32>()?,
            actor_loss: Some(m.loss as f32),
            heads,
            lambdas: self.lambdas.clone(),
        })
    }

    /// Networks, old policy, targets, Adam moments, dual warm start, M-step multipliers,
    /// generator position and counters.
    fn to_checkpoint(&self) -> Result<Vec<u8>> {
        self.checkpoint_bytes()
    }
}

/// `min(Q_1, Q_2)` of the reward twins at `k` actions per state, on the host path.
/// `min_j Q_j(s, a)` over the reward critics (one or twins) for `k` actions per state.
fn min_twin_host(
    reward: &EnsembleMlp,
    obs: &[f32],
    b: usize,
    acts: &[f32],
    k: usize,
) -> Result<Vec<f32>> {
    let idx: Vec<u32> = (0..b * k).map(|r| (r / k) as u32).collect();
    let members: Vec<HostMlp> = reward.to_host()?;
    let mut out = vec![f32::INFINITY; b * k];
    let mut tmp = vec![0f32; b * k];
    for net in &members {
        net.forward_split(&net.state_part(obs, b)?, &idx, acts, &mut tmp)?;
        for (o, t) in out.iter_mut().zip(&tmp) {
            *o = o.min(*t);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::testing::{filled_buffer, tiny_config, tiny_spec};
    use crate::snapshot::{PolicyHead, LOG_STD_MAX, LOG_STD_MIN};

    #[test]
    fn only_cvpo_algorithms_build_a_cvpo_learner() {
        for (name, algo) in Algorithm::ALL {
            let built = CvpoLearner::new(algo, tiny_config(1), tiny_spec());
            assert_eq!(built.is_ok(), algo.is_cvpo(), "{name}");
        }
    }

    #[test]
    fn the_policy_snapshot_is_gaussian_with_the_actors_clamp() {
        let l = CvpoLearner::new(Algorithm::Cvpo, tiny_config(2), tiny_spec()).unwrap();
        let p = l.policy_snapshot().unwrap();
        assert_eq!(
            p.head,
            PolicyHead::Gaussian {
                log_std_min: LOG_STD_MIN,
                log_std_max: LOG_STD_MAX
            }
        );
        assert!(p.is_stochastic());
        assert_eq!(p.net.dout(), 2 * l.base.spec.act_dim());
    }

    #[test]
    fn update_needs_n_step_discounts_and_sample_provides_them() {
        let mut l = CvpoLearner::new(Algorithm::UspcCvpo, tiny_config(3), tiny_spec()).unwrap();
        let mut buf = filled_buffer(&l.base.spec, 64);
        let mut b = Batch::new(buf.dims(), 16);
        buf.sample_into(&mut b).unwrap();
        b.discount.iter_mut().for_each(|d| *d = f32::NAN);
        assert!(l.update(&b).is_err(), "a one-step batch without discounts");
        assert_eq!(l.updates(), 0);
        l.sample(&mut buf, &mut b).unwrap();
        assert!(b.discount.iter().all(|d| (0.0..=1.0).contains(d)));
        l.update(&b).unwrap();
        assert_eq!(l.updates(), 1);
    }

    #[test]
    fn one_reward_critic_as_fsrls_training_config_updates_and_round_trips() {
        let mut cfg = tiny_config(4);
        cfg.cvpo.reward_critics = 1;
        let mut l = CvpoLearner::new(Algorithm::UspcCvpo, cfg, tiny_spec()).unwrap();
        assert_eq!(l.reward.net.members(), 1);
        let mut buf = filled_buffer(&l.base.spec, 64);
        let mut b = Batch::new(buf.dims(), 16);
        l.sample(&mut buf, &mut b).unwrap();
        let stats = l.update(&b).unwrap();
        assert!(stats.reward_loss.is_finite(), "{stats:?}");
        let bytes = l.to_checkpoint().unwrap();
        let back = crate::agent::Agent::from_checkpoint(&bytes).unwrap();
        assert_eq!(back.config().cvpo.reward_critics, 1);
        assert_eq!(back.to_checkpoint().unwrap().len(), bytes.len());
    }
}
