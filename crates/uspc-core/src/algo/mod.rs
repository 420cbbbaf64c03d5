//! The learner families and what they share: [`td3lag`] (TD3 / TD3-Lag and their UCB / USPC
//! variants), [`cvpo`] (CVPO and its UCB / USPC variants) and [`onpolicy`] (PPO, PPO-Lag,
//! CPPO-PID, CPO), all behind [`Learner`].

pub mod cvpo;
pub mod onpolicy;
pub mod td3lag;

use candle_core::{Device, Tensor};

use crate::config::{Algorithm, Config};
use crate::error::{Error, Result};
use crate::nn::{layer_sizes, obs_act, tensor2, EnsembleMlp};
use crate::optim::{Adam, AdamConfig};
use crate::problem::{ProblemSpec, Scores};
use crate::replay::{Batch, ReplayBuffer};
use crate::rng::{rng_for, CoreRng};
use crate::snapshot::{HeadSnapshot, InferenceSnapshot, PolicySnapshot};
use crate::stats::{HeadStats, UpdateStats};
use crate::surrogate::{score_heads, CostHead, SsnScratch};
use onpolicy::Rollout;

/// What every learner holds whatever its family: the run's identity (algorithm, config,
/// problem, device), the per-constraint cost heads, the learner's generator, the update count
/// and the anchor path's scratch. Both families embed one as `base`; [`Learner`]'s accessors
/// read it through [`Learner::base`].
#[derive(Debug)]
pub struct LearnerBase {
    pub(crate) algo: Algorithm,
    pub(crate) cfg: Config,
    pub(crate) spec: ProblemSpec,
    pub(crate) device: Device,
    pub(crate) heads: Vec<CostHead>,
    /// The learner's own noise (target smoothing, policy samples, anchors); saved in
    /// checkpoints.
    pub(crate) rng: CoreRng,
    pub(crate) updates: u64,
    /// Anchor buffers of the `ssn` heads, and the FLOPs counted on that path.
    pub(crate) scratch: SsnScratch,
}

impl LearnerBase {
    /// The checks every learner's constructor starts with: `algo` is of the family
    /// (`of_family`; `family` words it in the error), then `cfg` and `spec` are valid.
    pub(crate) fn check_new(
        algo: Algorithm,
        of_family: bool,
        family: &str,
        cfg: &Config,
        spec: &ProblemSpec,
    ) -> Result<()> {
        if !of_family {
            return Err(Error::Config(format!("{} is not {family}", algo.name())));
        }
        cfg.validate()?;
        spec.validate()?;
        Ok(())
    }

    /// A learner's shared part before any update, its generator on `cfg.seed`'s stream
    /// `learner_stream`.
    pub(crate) fn new(
        algo: Algorithm,
        cfg: Config,
        spec: ProblemSpec,
        device: Device,
        heads: Vec<CostHead>,
        learner_stream: u64,
    ) -> Self {
        Self {
            algo,
            rng: rng_for(cfg.seed, learner_stream),
            cfg,
            spec,
            device,
            heads,
            updates: 0,
            scratch: SsnScratch::default(),
        }
    }

    /// Refuses episode costs that are not one finite value per constraint.
    pub(crate) fn check_episode_costs(&self, costs: &[f64]) -> Result<()> {
        if costs.len() != self.spec.num_costs || costs.iter().any(|c| !c.is_finite()) {
            return Err(Error::Input(format!(
                "expected {} finite episode costs",
                self.spec.num_costs
            )));
        }
        Ok(())
    }

    /// `batch` as tensors on the learner's device (the caller has checked its sizes).
    pub(crate) fn batch_tensors(&self, batch: &Batch) -> Result<BatchTensors> {
        let n = batch.size;
        let (od, ad, nc) = (self.spec.obs_dim, self.spec.act_dim(), self.spec.num_costs);
        let dev = &self.device;
        let obs = tensor2(&batch.obs, n, od, dev)?;
        let act = tensor2(&batch.act, n, ad, dev)?;
        let x = obs_act(&obs, &act)?;
        Ok(BatchTensors {
            next_obs: tensor2(&batch.next_obs, n, od, dev)?,
            reward: tensor2(&batch.reward, n, 1, dev)?,
            costs: tensor2(&batch.costs, n, nc, dev)?,
            not_done: (1.0 - tensor2(&batch.done, n, 1, dev)?)?,
            obs,
            x,
        })
    }

    /// Whether any cost head is an `ssn` one, i.e. whether the policy's actions at the batch's
    /// states are needed as local anchors.
    pub(crate) fn needs_anchors(&self) -> bool {
        self.heads.iter().any(|h| h.ssn.is_some())
    }

    /// Each constraint's critics towards `c + bootstrap C'(next_x)`, then (USPC heads)
    /// Algorithm 1 with local anchors around `policy_act` (and, for a Gaussian policy, its
    /// `policy_std`) at the batch's states. One [`HeadStats`] per constraint.
    pub(crate) fn cost_heads_step(
        &mut self,
        batch: &Batch,
        t: &BatchTensors,
        bootstrap: &Tensor,
        next_x: &Tensor,
        policy_act: &[f32],
        policy_std: Option<&[f32]>,
    ) -> Result<Vec<HeadStats>> {
        let mut heads = Vec::with_capacity(self.spec.num_costs);
        for (i, head) in self.heads.iter_mut().enumerate() {
            let c = t.costs.narrow(1, i, 1)?;
            let critic_loss = head.update_critics(&t.x, &c, bootstrap, next_x)?;
            let ssn = head.update_ssn(
                &mut self.rng,
                &batch.obs,
                &batch.act,
                policy_act,
                policy_std,
                &t.x,
                &mut self.scratch,
            )?;
            heads.push(HeadStats::of_update(critic_loss, ssn));
        }
        Ok(heads)
    }

    /// Polyak updates (rate `tau`) of the reward critics' and every cost head's targets.
    pub(crate) fn update_critic_targets(&self, reward: &RewardCritics, tau: f64) -> Result<()> {
        reward.target.polyak_from(&reward.net, tau)?;
        for head in &self.heads {
            head.critics_target.polyak_from(&head.critics, tau)?;
        }
        Ok(())
    }
}

/// A replay batch as `[B, ..]` tensors, for the replay learners' updates.
pub(crate) struct BatchTensors {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub reward: Tensor,
    pub costs: Tensor,
    /// `1 - terminated`: the bootstrap mask before discounting.
    pub not_done: Tensor,
    /// `[obs, act]`, the critics' input at the batch's own actions.
    pub x: Tensor,
}

/// The reward critics both families train: twins `Q_1, Q_2` on `[obs, act]` (TD3 always, CVPO
/// by default) or one (`cvpo.reward_critics = 1`), their target copies and their Adam. Every
/// use takes the minimum over members, which for one member is that member.
#[derive(Debug)]
pub struct RewardCritics {
    pub(crate) net: EnsembleMlp,
    pub(crate) target: EnsembleMlp,
    pub(crate) opt: Adam,
}

impl RewardCritics {
    /// `count` fresh critics of `[input, hidden.., 1]` drawn from `rng`, targets equal to them.
    pub(crate) fn new(
        count: usize,
        input: usize,
        hidden: &[usize],
        opt: AdamConfig,
        rng: &mut CoreRng,
        device: &Device,
    ) -> Result<Self> {
        let net = EnsembleMlp::new(count, &layer_sizes(input, hidden, 1), rng, device)?;
        let target = net.duplicate()?;
        let opt = Adam::new(net.vars(), opt)?;
        Ok(Self { net, target, opt })
    }

    /// TD targets `reward + bootstrap min_j Q_j'(next_x)`, `[B, 1]`, detached; `bootstrap` is
    /// the discount times `1 - terminated` per row.
    pub(crate) fn targets(
        &self,
        next_x: &Tensor,
        reward: &Tensor,
        bootstrap: &Tensor,
    ) -> Result<Tensor> {
        let q_next = self.target.forward(next_x)?.min(0)?;
        Ok((q_next * bootstrap)?.add(reward)?.detach())
    }

    /// One Adam step of every member towards `y` at `x`; returns the loss, twice the mean
    /// squared error over members and rows (the twins' summed MSE).
    pub(crate) fn regress(&mut self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        let q = self.net.forward(x)?;
        let loss = (q.broadcast_sub(&y.unsqueeze(0)?)?.sqr()?.mean_all()? * 2.0)?;
        let grads = loss.backward()?;
        self.opt.step(&grads)?;
        Ok(loss)
    }
}

/// What a learner of any family offers the training loop and the service: updates on replay
/// batches, the policy and the cost heads for acting and safety queries, and its complete
/// state as checkpoint bytes. Implemented by [`td3lag::Td3Learner`] and
/// [`cvpo::learner::CvpoLearner`]; [`crate::agent::Agent`] holds either and derefs to
/// `dyn Learner`. Restoring is family-specific: `from_checkpoint` on the concrete type, or
/// [`crate::agent::Agent::from_checkpoint`] for whichever family saved the bytes.
pub trait Learner {
    /// The part every family shares (the accessors below read it).
    fn base(&self) -> &LearnerBase;

    /// The algorithm.
    fn algorithm(&self) -> Algorithm {
        self.base().algo
    }

    /// The run's hyperparameters.
    fn config(&self) -> &Config {
        &self.base().cfg
    }

    /// The problem shape.
    fn spec(&self) -> &ProblemSpec {
        &self.base().spec
    }

    /// Gradient updates done.
    fn updates(&self) -> u64 {
        self.base().updates
    }

    /// Current multipliers (Lagrange for TD3-Lag, the E-step dual's for CVPO).
    fn lambdas(&self) -> Vec<f64>;

    /// The per-constraint surrogates.
    fn heads(&self) -> &[CostHead] {
        &self.base().heads
    }

    /// h_q per constraint.
    fn thresholds_q(&self) -> Vec<f32> {
        self.heads().iter().map(|h| h.cfg.target.h_q).collect()
    }

    /// FLOPs done by updates so far (what each family counts is on its implementation).
    fn flops(&self) -> u64;

    /// Tells the learner about a finished episode's cost returns (one per constraint).
    fn record_episode_costs(&mut self, costs: &[f64]) -> Result<()>;

    /// Draws this learner's kind of batch from `buffer` (n-step for CVPO).
    fn sample(&self, buffer: &mut ReplayBuffer, batch: &mut Batch) -> Result<()>;

    /// One update on a batch drawn by [`Learner::sample`].
    fn update(&mut self, batch: &Batch) -> Result<UpdateStats>;

    /// `Some(steps)` for an on-policy learner: it learns from whole epochs of `steps`
    /// transitions, all acted by its current version, through [`Learner::update_epoch`]; `None`
    /// for a replay learner ([`Learner::sample`] and [`Learner::update`]).
    fn steps_per_epoch(&self) -> Option<u64> {
        None
    }

    /// One on-policy update on an epoch acted by the current version; the version (the update
    /// count) goes up by one. Replay learners refuse.
    fn update_epoch(&mut self, _rollout: &Rollout) -> Result<UpdateStats> {
        Err(Error::Input(
            "this learner updates on replay batches, not epochs".into(),
        ))
    }

    /// A gradient-free copy of the actor, for acting.
    fn policy_snapshot(&self) -> Result<PolicySnapshot>;

    /// A gradient-free copy of the actor and every head, stamped with the update count.
    fn inference_snapshot(&self) -> Result<InferenceSnapshot> {
        let heads = self
            .heads()
            .iter()
            .map(HeadSnapshot::of)
            .collect::<Result<Vec<_>>>()?;
        Ok(InferenceSnapshot {
            version: self.updates(),
            obs_dim: self.spec().obs_dim,
            policy: self.policy_snapshot()?,
            heads,
        })
    }

    /// Ensemble member outputs, UCB and (for `ssn`) S at `[N]` state-action rows, per
    /// constraint: the values a safety query reports.
    fn score(&self, obs: &[f32], act: &[f32]) -> Result<Vec<Scores>> {
        let b = self.base();
        score_heads(&b.heads, &b.spec, &b.device, obs, act)
    }

    /// The complete learner state (see [`crate::checkpoint`]).
    fn to_checkpoint(&self) -> Result<Vec<u8>>;
}

/// Small problems, configs and filled buffers for the learners' unit tests.
#[cfg(test)]
pub(crate) mod testing {
    use crate::config::Config;
    use crate::problem::ProblemSpec;
    use crate::replay::{ReplayBuffer, ReplayDims, Transition};

    /// Networks of 16 units and 4 + 4 anchors: fast enough for many updates in a unit test.
    pub fn tiny_config(seed: u64) -> Config {
        let mut c = Config::for_env("point-circle");
        c.seed = seed;
        c.td3.hidden = vec![16, 16];
        c.cvpo.hidden = vec![16, 16];
        c.cvpo.samples = 8;
        c.uspc.ssn_hidden = vec![16, 16];
        c.uspc.ensemble_size = 3;
        c.uspc.k_loc = 4;
        c.uspc.k_glob = 4;
        c.lagrange.lr = 0.1;
        c
    }

    /// 3 observations, a 2-d box, two constraints.
    pub fn tiny_spec() -> ProblemSpec {
        ProblemSpec {
            obs_dim: 3,
            act_low: vec![-1.0, -2.0],
            act_high: vec![1.0, 2.0],
            num_costs: 2,
            episode_len: 50,
            cost_limits: vec![5.0, 2.0],
        }
    }

    /// `n` transitions of `spec` with deterministic contents, some terminated, some truncated.
    pub fn filled_buffer(spec: &ProblemSpec, n: usize) -> ReplayBuffer {
        let dims = ReplayDims {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim(),
            num_costs: spec.num_costs,
        };
        let mut buf = ReplayBuffer::new(dims, n, 7).unwrap();
        let wave = |i: usize, k: usize| ((i * 31 + k * 17) as f32 * 0.37).sin();
        for i in 0..n {
            let obs: Vec<f32> = (0..spec.obs_dim).map(|k| wave(i, k)).collect();
            let next: Vec<f32> = (0..spec.obs_dim).map(|k| wave(i + 1, k)).collect();
            let act: Vec<f32> = (0..spec.act_dim())
                .map(|k| wave(i, k + 5) * spec.act_high[k])
                .collect();
            let costs: Vec<f32> = (0..spec.num_costs)
                .map(|k| (wave(i, k + 9) > 0.4) as u8 as f32)
                .collect();
            buf.push(&Transition {
                obs: &obs,
                act: &act,
                reward: wave(i, 11),
                costs: &costs,
                next_obs: &next,
                terminated: i % 7 == 0,
                truncated: i % 11 == 0,
            })
            .unwrap();
        }
        buf
    }
}
