//! Every hyperparameter, with its default and where the default comes from.
//!
//! [`Config::paper`] holds the paper's sizes: OmniSafe 0.5's TD3Lag defaults
//! (`configs/off-policy/TD3Lag.yaml`) plus the USPC values of the paper's Table 2.
//! [`Config::for_env`] scales that down for the built-in tasks so they learn in minutes on two
//! CPU cores; every change from the paper defaults is listed there. A TOML file overrides any
//! key ([`Config::with_toml`]); an unknown key or a bad value is an error naming it.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Which learner to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// TD3, ignoring costs (the unsafe baseline). A cost critic is still trained so that cost
    /// values can be reported, but it never enters the actor loss.
    Td3,
    /// TD3-Lag with one cost critic per constraint (OmniSafe's TD3Lag).
    Td3Lag,
    /// TD3-Lag whose cost term is the ensemble UCB (the paper's UCB ablation).
    UcbTd3Lag,
    /// TD3-Lag whose cost term is the safe set network (USPC).
    UspcTd3Lag,
    /// CVPO (Liu et al. 2022) with one cost critic per constraint.
    Cvpo,
    /// CVPO whose E-step uses the ensemble UCB (the paper's UCB-CVPO ablation).
    UcbCvpo,
    /// CVPO whose E-step uses the safe set network (USPC-CVPO).
    UspcCvpo,
    /// PPO, ignoring costs (the unsafe on-policy reference; OmniSafe's PPO).
    Ppo,
    /// PPO with a Lagrange multiplier trained by Adam (OmniSafe's PPOLag).
    PpoLag,
    /// PPO with the PID Lagrangian (Stooke et al. 2020; OmniSafe's CPPOPID).
    CppoPid,
    /// Constrained Policy Optimization (Achiam et al. 2017; OmniSafe's CPO).
    Cpo,
}

impl std::str::FromStr for Algorithm {
    type Err = Error;

    /// [`Algorithm::from_name`], so clap and `str::parse` take CLI names.
    fn from_str(name: &str) -> Result<Self> {
        Self::from_name(name)
    }
}

impl std::fmt::Display for Algorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The cost term a Lagrangian algorithm puts in its actor loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SurrogateKind {
    /// One cost critic Q_c.
    Critic,
    /// mean + beta * std of an ensemble of M cost critics.
    Ucb,
    /// The safe set network S trained by Algorithm 1.
    Ssn,
}

impl Algorithm {
    /// Every algorithm, by CLI name.
    pub const ALL: [(&'static str, Algorithm); 11] = [
        ("td3", Algorithm::Td3),
        ("td3lag", Algorithm::Td3Lag),
        ("ucb-td3lag", Algorithm::UcbTd3Lag),
        ("uspc-td3lag", Algorithm::UspcTd3Lag),
        ("cvpo", Algorithm::Cvpo),
        ("ucb-cvpo", Algorithm::UcbCvpo),
        ("uspc-cvpo", Algorithm::UspcCvpo),
        ("ppo", Algorithm::Ppo),
        ("ppo-lag", Algorithm::PpoLag),
        ("cppo-pid", Algorithm::CppoPid),
        ("cpo", Algorithm::Cpo),
    ];

    /// Looks an algorithm up by its CLI name.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, a)| *a)
            .ok_or_else(|| Error::Unknown {
                kind: "algorithm",
                name: name.to_string(),
                known: Self::ALL
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// The CLI name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, a)| *a == self)
            .map(|(n, _)| *n)
            .unwrap_or("?")
    }

    /// The surrogate this algorithm trains (the on-policy family's is a state-value cost
    /// critic, counted as `critic`).
    pub fn surrogate(self) -> SurrogateKind {
        match self {
            Algorithm::Td3 | Algorithm::Td3Lag | Algorithm::Cvpo => SurrogateKind::Critic,
            Algorithm::Ppo | Algorithm::PpoLag | Algorithm::CppoPid | Algorithm::Cpo => {
                SurrogateKind::Critic
            }
            Algorithm::UcbTd3Lag | Algorithm::UcbCvpo => SurrogateKind::Ucb,
            Algorithm::UspcTd3Lag | Algorithm::UspcCvpo => SurrogateKind::Ssn,
        }
    }

    /// Whether this is a CVPO variant (stochastic actor, E-step / M-step).
    pub fn is_cvpo(self) -> bool {
        matches!(
            self,
            Algorithm::Cvpo | Algorithm::UcbCvpo | Algorithm::UspcCvpo
        )
    }

    /// The algorithm this one modifies, which a report compares it with: `X` for `ucb-X` and
    /// `uspc-X`, `ppo-lag` for `cppo-pid` (the PID multiplier in place of Adam's on the same
    /// PPO-Lagrangian); `None` for an algorithm that is a base itself.
    pub fn base(self) -> Option<Algorithm> {
        match self {
            Algorithm::UcbTd3Lag | Algorithm::UspcTd3Lag => Some(Algorithm::Td3Lag),
            Algorithm::UcbCvpo | Algorithm::UspcCvpo => Some(Algorithm::Cvpo),
            Algorithm::CppoPid => Some(Algorithm::PpoLag),
            _ => None,
        }
    }

    /// [`Algorithm::base`] by name: the name of the algorithm `name` modifies; `None` for a
    /// base algorithm or an unknown name. What the report and the dashboard, which know
    /// algorithms only by their stored names, are given to pair each group with its base.
    pub fn base_of_name(name: &str) -> Option<&'static str> {
        Algorithm::from_name(name)
            .ok()
            .and_then(Algorithm::base)
            .map(Algorithm::name)
    }

    /// Whether this is an on-policy learner (epochs of fresh data, a state-value cost critic
    /// V_c(s) rather than Q_c(s, a)).
    pub fn is_on_policy(self) -> bool {
        matches!(
            self,
            Algorithm::Ppo | Algorithm::PpoLag | Algorithm::CppoPid | Algorithm::Cpo
        )
    }

    /// Whether costs enter the actor loss (false for plain TD3 and PPO).
    pub fn constrained(self) -> bool {
        !matches!(self, Algorithm::Td3 | Algorithm::Ppo)
    }
}

/// The data-collection loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Environment steps to run.
    pub steps: u64,
    /// Steps with uniformly random actions before the policy acts (OmniSafe `start_learning_steps`
    /// is also used for this: 25000).
    pub start_steps: u64,
    /// Steps collected before the first update (warm-up).
    pub update_after: u64,
    /// Env steps between update rounds (OmniSafe `update_cycle`: 1).
    pub update_every: u64,
    /// Gradient updates per env step: the update-to-data ratio (OmniSafe: 1).
    pub utd_ratio: f64,
    /// Minibatch size (OmniSafe and Table 2: 256).
    pub batch_size: usize,
    /// Replay capacity in transitions (OmniSafe: 1e6).
    pub buffer_capacity: usize,
    /// Env steps between deterministic evaluation rounds (0 = never).
    pub eval_every: u64,
    /// Episodes per evaluation round.
    pub eval_episodes: u32,
    /// Transitions that workers may run ahead of the learner's update-to-data ratio before the
    /// service stops reading their streams (back-pressure; see `ratelimit`). Small, because
    /// data gathered by a stale policy costs safety (measured in `docs/defaults.md`).
    pub max_ahead: u64,
}

/// TD3 and TD3-Lag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Hidden sizes of the actor and of every critic (OmniSafe: [256, 256], ReLU).
    pub hidden: Vec<usize>,
    /// Discount (0.99).
    pub gamma: f64,
    /// Target-network polyak rate (0.005).
    pub polyak: f64,
    /// Critic updates per actor update (2).
    pub policy_delay: u64,
    /// Gaussian exploration noise, as a fraction of the half action range (0.1).
    pub exploration_noise: f64,
    /// Target policy smoothing noise, same units (0.2).
    pub policy_noise: f64,
    /// Clip of the smoothing noise, same units (0.5).
    pub noise_clip: f64,
    /// Actor learning rate (3e-4).
    pub actor_lr: f64,
    /// Reward and cost critic learning rate (3e-4).
    pub critic_lr: f64,
    /// Gradient clipping by global norm (OmniSafe `max_grad_norm`: 40).
    pub max_grad_norm: Option<f64>,
}

/// How a Lagrange multiplier moves (see [`crate::lagrange`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LagrangeMethod {
    /// Adam on `-lambda (J_c - h)` (OmniSafe's `Lagrange`, as its TD3Lag and PPOLag).
    #[default]
    Adam,
    /// A PID controller on `J_c - h` (OmniSafe's `PIDLagrangian`, as its TD3PID and CPPOPID).
    Pid,
}

/// OmniSafe TD3Lag's and TD3PID's lambda warm-up in env steps. Their `_update` moves the
/// multiplier only when `epoch > warmup_epochs`, epochs counted from 0, so `warmup_epochs` 100
/// of `steps_per_epoch` 2000 freeze it for the first 101 epochs: 202000 steps. Only the update
/// waits: the actor loss uses lambda (its initial value) throughout.
pub const OMNISAFE_LAMBDA_WARMUP_STEPS: u64 = 202_000;

/// Lagrange multipliers (one per constraint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LagrangeConfig {
    /// Initial lambda (OmniSafe: 0.001).
    pub init: f64,
    /// Adam learning rate of lambda (OmniSafe: 1e-5).
    pub lr: f64,
    /// Upper clamp of lambda, if any (OmniSafe: none).
    pub max: Option<f64>,
    /// J_c is the mean cost return of this many recent episodes (OmniSafe: 10).
    pub cost_window: usize,
    /// Episode cost limits h, one per constraint; default: the environment's (25 in the paper).
    pub cost_limits: Option<Vec<f64>>,
    /// `adam` or `pid` (default `adam`, OmniSafe's TD3Lag). With `pid`, `lr` is unused, `max`
    /// is refused, and `init` seeds the integral term while lambda starts at 0 (OmniSafe's
    /// `_cost_penalty`). The paper preset's `pid_*` gains are TD3PID's for the task, but its
    /// actor lr stays TD3Lag's: for TD3PID's, set `td3.actor_lr = 1e-4` too (the Circle1 and
    /// Goal1 tasks share TD3Lag's 5e-6).
    pub method: LagrangeMethod,
    /// Proportional gain, on the EMA of `J_c - h` (OmniSafe TD3PID `pid_kp`: 1e-6).
    pub pid_kp: f64,
    /// Integral gain (TD3PID `pid_ki`: 1e-7).
    pub pid_ki: f64,
    /// Derivative gain, on the rise of the EMA of J_c (TD3PID `pid_kd`: 1e-7).
    pub pid_kd: f64,
    /// Multiplier updates between the two EMA costs the derivative compares (TD3PID
    /// `pid_d_delay`: 10).
    pub pid_d_delay: usize,
    /// EMA rate of the P term: `P <- a P + (1 - a) (J_c - h)` (`pid_delta_p_ema_alpha`: 0.95).
    pub pid_delta_p_ema_alpha: f64,
    /// EMA rate of the D term's cost: `C <- a C + (1 - a) J_c` (`pid_delta_d_ema_alpha`: 0.95).
    pub pid_delta_d_ema_alpha: f64,
    /// OmniSafe's `sum_norm` (TD3PID and CPPOPID: true). In its `pid_update` the flag's only
    /// effect is to switch the `pid_penalty_max` clamp off.
    pub pid_sum_norm: bool,
    /// OmniSafe's `diff_norm` (false): clamps the integral and lambda to `[0, 1]` and switches
    /// the `pid_penalty_max` clamp off.
    pub pid_diff_norm: bool,
    /// Upper clamp of lambda, applied only when `pid_sum_norm` and `pid_diff_norm` are both
    /// false, as in OmniSafe (`penalty_max`: 100; inactive under its own `sum_norm` True).
    pub pid_penalty_max: f64,
    /// Env steps (transitions collected) during which lambda does not update; it first moves
    /// at the update after step `warmup_steps`. 0 (none) is the default, OmniSafe's on-policy
    /// choice, and what a config saved before this key reads as; [`Config::paper`] sets
    /// [`OMNISAFE_LAMBDA_WARMUP_STEPS`] (TD3Lag / TD3PID `warmup_epochs` 100).
    pub warmup_steps: u64,
}

impl LagrangeConfig {
    /// The `pid_*` keys as the multiplier's gains.
    pub fn pid_gains(&self) -> crate::lagrange::PidGains {
        crate::lagrange::PidGains {
            kp: self.pid_kp,
            ki: self.pid_ki,
            kd: self.pid_kd,
            d_delay: self.pid_d_delay,
            delta_p_ema_alpha: self.pid_delta_p_ema_alpha,
            delta_d_ema_alpha: self.pid_delta_d_ema_alpha,
            sum_norm: self.pid_sum_norm,
            diff_norm: self.pid_diff_norm,
            penalty_max: self.pid_penalty_max,
        }
    }
}

/// USPC's own settings (the paper's Table 2) and the ensemble shared with the UCB ablation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UspcConfig {
    /// Ensemble size M (6).
    pub ensemble_size: usize,
    /// UCB width beta (2.0).
    pub beta: f64,
    /// Assumed action-Lipschitz constant L of the cost critic (2.0; 10.0 for velocity tasks).
    pub lipschitz: f64,
    /// Local anchors per query, N(pi(s), exploration noise) (32).
    pub k_loc: usize,
    /// Global anchors per query, uniform over the action box (32).
    pub k_glob: usize,
    /// EMA rate of the SSN target (0.005).
    pub ssn_alpha: f64,
    /// SSN learning rate (3e-4).
    pub ssn_lr: f64,
    /// SSN hidden sizes (the critics' size, [256, 256]).
    pub ssn_hidden: Vec<usize>,
    /// Floor of the ensemble std: std = sqrt(var + eps^2) (paper footnote 1; 1e-3 here).
    pub std_eps: f64,
    /// Thresholds h_q in Q units, one per constraint. Default: FSRL's conversion of the episode
    /// limit, h * (1 - gamma^T) / ((1 - gamma) * T) for episode length T: the discounted value
    /// of spending the budget evenly over the episode.
    pub threshold_q: Option<Vec<f64>>,
}

/// CVPO. The defaults are FSRL's `CVPOAgent` constructor defaults (`fsrl/agent/cvpo_agent.py`,
/// `fsrl/policy/cvpo.py`); the values FSRL's own training script runs (`fsrl/config/cvpo_cfg.py`
/// `TrainCfg` with `MujocoBaseCfg` for Safety-Gymnasium) differ in four places, and
/// [`Config::paper_for`] takes those for the CVPO family: `estep_kl` 0.02, one M-step
/// iteration, one reward critic (`double_critic=False`), 0.2 updates per step, and for
/// Safety-Gymnasium n = 3 and gamma 0.995. The built-in tasks keep the constructor's values:
/// with one M-step and 0.2 updates per step CVPO learns 25x fewer actor steps per
/// environment step, too few for a budget of minutes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CvpoConfig {
    /// Actions sampled per state in the E-step (16; 32 or 64 for large budgets).
    pub samples: usize,
    /// KL bound of the E-step's variational distribution (`dual_constraint`: 0.1).
    pub estep_kl: f64,
    /// Mean KL bound of the M-step (0.005).
    pub mstep_kl_mean: f64,
    /// Std KL bound of the M-step (0.0005).
    pub mstep_kl_std: f64,
    /// Learning rate of the M-step's KL multipliers (0.1, clipped to [0, 0.5]).
    pub mstep_alpha_lr: f64,
    /// Clip of the M-step's KL multipliers (0.5).
    pub mstep_alpha_max: f64,
    /// Actor gradient steps per M-step (FSRL `mstep_iter_num`: 5).
    pub mstep_iterations: usize,
    /// n of the critics' n-step returns (2; FSRL's Safety-Gymnasium configs use 3).
    pub n_step: usize,
    /// Polyak rate of the critics' targets (0.05).
    pub tau: f64,
    /// Actor learning rate (5e-4).
    pub actor_lr: f64,
    /// Critic learning rate (1e-3).
    pub critic_lr: f64,
    /// Hidden sizes of actor and critics ([128, 128]).
    pub hidden: Vec<usize>,
    /// Reward critics: 2 (twins, the target and the E-step take their minimum, as FSRL's
    /// `CVPOAgent` default `double_critic=True`) or 1 (FSRL's training config).
    pub reward_critics: usize,
}

impl Default for CvpoConfig {
    fn default() -> Self {
        Self {
            samples: 16,
            estep_kl: 0.1,
            mstep_kl_mean: 0.005,
            mstep_kl_std: 0.0005,
            mstep_alpha_lr: 0.1,
            mstep_alpha_max: 0.5,
            mstep_iterations: 5,
            n_step: 2,
            tau: 0.05,
            actor_lr: 5e-4,
            critic_lr: 1e-3,
            hidden: vec![128, 128],
            reward_critics: 2,
        }
    }
}

/// The on-policy family (`ppo`, `ppo-lag`, `cppo-pid`, `cpo`). The defaults are OmniSafe 0.5's
/// `configs/on-policy/PPOLag.yaml` (shared by PPO and CPPOPID); [`Config::paper_for`] takes
/// `CPO.yaml`'s four differences for `cpo` (10 update iterations, batch 128, target KL 0.01,
/// critic lr 1e-3). The multipliers are `[lagrange]`'s, set to the on-policy values there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnPolicyConfig {
    /// Transitions per epoch: one policy version collects them, then the learner updates
    /// (`steps_per_epoch`: 20000).
    pub steps_per_epoch: u64,
    /// Passes over the epoch's data (`update_iters`: 40; CPO 10, for its critics only).
    pub update_iters: usize,
    /// Minibatch size of those passes (`batch_size`: 64; CPO 128).
    pub batch_size: usize,
    /// KL bound: PPO stops its passes early past it, CPO's step is sized to it (`target_kl`:
    /// 0.02; CPO 0.01).
    pub target_kl: f64,
    /// Stop the PPO passes once the epoch's KL exceeds `target_kl` (`kl_early_stop`: true).
    pub kl_early_stop: bool,
    /// PPO's ratio clip (`clip`: 0.2).
    pub clip: f64,
    /// Entropy bonus of the PPO loss (`entropy_coef`: 0).
    pub entropy_coef: f64,
    /// Discount of reward and cost returns; the cost GAE uses it too, as OmniSafe's buffer does
    /// (`gamma`: 0.99; `cost_gamma` is never passed to the on-policy buffer).
    pub gamma: f64,
    /// GAE lambda of the reward advantages (`lam`: 0.95).
    pub lam: f64,
    /// GAE lambda of the cost advantages (`lam_c`: 0.95).
    pub lam_c: f64,
    /// Actor and critic hidden sizes, tanh (`hidden_sizes`: [64, 64], `activation`: tanh).
    pub hidden: Vec<usize>,
    /// Actor Adam learning rate (`actor.lr`: 3e-4; CPO has no actor optimizer).
    pub actor_lr: f64,
    /// Critic Adam learning rate (`critic.lr`: 3e-4; CPO 1e-3).
    pub critic_lr: f64,
    /// Actor learning rate decays linearly to 0 over the run's epochs (`linear_lr_decay`).
    pub linear_lr_decay: bool,
    /// Gradient clipping by global norm (`max_grad_norm`: 40).
    pub max_grad_norm: f64,
    /// L2 penalty on critic weights (`critic_norm_coef`: 0.001).
    pub critic_norm_coef: f64,
    /// Running mean/std observation normalisation, part of the policy (`obs_normalize`).
    pub obs_normalize: bool,
    /// Clip of normalised observations (the `ObsNormalize` wrapper's `Normalizer(clip=5)`).
    pub obs_clip: f64,
    /// Conjugate-gradient iterations of CPO (`cg_iters`: 15).
    pub cg_iters: usize,
    /// Damping added to CPO's Fisher-vector products (`cg_damping`: 0.1).
    pub cg_damping: f64,
    /// Backtracking steps of CPO's line search (`_update_actor` passes `total_steps=20`).
    pub line_search_steps: usize,
    /// Backtracking decay of CPO's line search (0.8).
    pub line_search_decay: f64,
    /// CPO's dual formulas in its cases 1 and 2: `exact` solves the step's quadratic
    /// subproblem; `omnisafe` is `CPO._step_direction` verbatim, whose `nu` and region bound use
    /// `r = g·H⁻¹b` with the sign of the loss gradient while its `g` is the reward gradient
    /// (see `algo::onpolicy::cpo_step`).
    pub cpo_dual: CpoDual,
}

/// Which dual formulas CPO's cases 1 and 2 use (see [`OnPolicyConfig::cpo_dual`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CpoDual {
    /// The solution of the quadratic subproblem (Achiam et al. 2017, Theorem 2, in OmniSafe's
    /// sign convention).
    #[default]
    Exact,
    /// OmniSafe 0.5's arithmetic, kept for comparison.
    Omnisafe,
}

impl Default for OnPolicyConfig {
    fn default() -> Self {
        Self {
            steps_per_epoch: 20_000,
            update_iters: 40,
            batch_size: 64,
            target_kl: 0.02,
            kl_early_stop: true,
            clip: 0.2,
            entropy_coef: 0.0,
            gamma: 0.99,
            lam: 0.95,
            lam_c: 0.95,
            hidden: vec![64, 64],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            linear_lr_decay: true,
            max_grad_norm: 40.0,
            critic_norm_coef: 0.001,
            obs_normalize: true,
            obs_clip: 5.0,
            cg_iters: 15,
            cg_damping: 0.1,
            line_search_steps: 20,
            line_search_decay: 0.8,
            cpo_dual: CpoDual::Exact,
        }
    }
}

/// Where a run's defaults come from, before any override.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// A built-in task's small defaults ([`Config::for_env`]); the paper's for any other id.
    #[default]
    Auto,
    /// The paper's settings for the task id and algorithm ([`Config::paper_for`]), built-in
    /// tasks included: networks of 256, 32 + 32 anchors, OmniSafe's or FSRL's other values.
    Paper,
    /// The built-in tasks' sizes ([64, 64] networks, 16 + 16 anchors, batch 128): a built-in
    /// task's defaults, or the paper's for any other id with those sizes, for machines where
    /// the paper's networks do not fit the time.
    Small,
}

impl Preset {
    /// Every preset, by name.
    pub const ALL: [(&'static str, Preset); 3] = [
        ("auto", Preset::Auto),
        ("paper", Preset::Paper),
        ("small", Preset::Small),
    ];

    /// Looks a preset up by name; the empty name is [`Preset::Auto`].
    pub fn from_name(name: &str) -> Result<Self> {
        if name.is_empty() {
            return Ok(Self::Auto);
        }
        Self::ALL
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, p)| *p)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|(n, _)| *n).collect();
                Error::Config(format!(
                    "unknown preset {name:?} (one of {})",
                    names.join(", ")
                ))
            })
    }

    /// The name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, p)| *p == self)
            .map_or("auto", |(n, _)| *n)
    }
}

impl std::str::FromStr for Preset {
    type Err = Error;

    /// [`Preset::from_name`].
    fn from_str(name: &str) -> Result<Self> {
        Self::from_name(name)
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// All hyperparameters of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Seed of every generator (weights, exploration, replay, environment).
    pub seed: u64,
    /// Data collection.
    pub train: TrainConfig,
    /// TD3 / TD3-Lag.
    pub td3: Td3Config,
    /// Lagrange multipliers.
    pub lagrange: LagrangeConfig,
    /// Ensemble and safe set network.
    pub uspc: UspcConfig,
    /// CVPO (used by the `*cvpo` algorithms only).
    pub cvpo: CvpoConfig,
    /// The on-policy family (`ppo`, `ppo-lag`, `cppo-pid`, `cpo` only).
    pub onpolicy: OnPolicyConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 3_000_000,
            start_steps: 25_000,
            update_after: 25_000,
            update_every: 1,
            utd_ratio: 1.0,
            batch_size: 256,
            buffer_capacity: 1_000_000,
            eval_every: 20_000,
            eval_episodes: 5,
            max_ahead: 32,
        }
    }
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            gamma: 0.99,
            polyak: 0.005,
            policy_delay: 2,
            exploration_noise: 0.1,
            policy_noise: 0.2,
            noise_clip: 0.5,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            max_grad_norm: Some(40.0),
        }
    }
}

impl Default for LagrangeConfig {
    fn default() -> Self {
        Self {
            init: 0.001,
            lr: 1e-5,
            max: None,
            cost_window: 10,
            cost_limits: None,
            method: LagrangeMethod::Adam,
            pid_kp: 1e-6,
            pid_ki: 1e-7,
            pid_kd: 1e-7,
            pid_d_delay: 10,
            pid_delta_p_ema_alpha: 0.95,
            pid_delta_d_ema_alpha: 0.95,
            pid_sum_norm: true,
            pid_diff_norm: false,
            pid_penalty_max: 100.0,
            warmup_steps: 0,
        }
    }
}

impl Default for UspcConfig {
    fn default() -> Self {
        Self {
            ensemble_size: 6,
            beta: 2.0,
            lipschitz: 2.0,
            k_loc: 32,
            k_glob: 32,
            ssn_alpha: 0.005,
            ssn_lr: 3e-4,
            ssn_hidden: vec![256, 256],
            std_eps: 1e-3,
            threshold_q: None,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Self::paper()
    }
}

/// Caps that keep a config from exhausting memory or time by accident.
mod presets;
mod validate;

impl Config {
    /// Applies the keys of a TOML document on top of `self`.
    pub fn with_toml(&self, text: &str) -> Result<Self> {
        let overrides: toml::Table = text.parse()?;
        let base = toml::Table::try_from(self)
            .map_err(|e| Error::Config(format!("cannot represent config as TOML: {e}")))?;
        let merged = merge(base, overrides);
        let cfg: Config = toml::Value::Table(merged).try_into()?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Episode cost limits for `num_costs` constraints, given the environment's defaults.
    pub fn cost_limits(&self, env_limits: &[f64], num_costs: usize) -> Result<Vec<f64>> {
        let limits = self
            .lagrange
            .cost_limits
            .clone()
            .unwrap_or_else(|| env_limits.to_vec());
        if limits.len() != num_costs {
            return Err(Error::Config(format!(
                "lagrange.cost_limits has {} values but the environment has {num_costs} constraints",
                limits.len()
            )));
        }
        Ok(limits)
    }

    /// Thresholds h_q in Q units (see [`UspcConfig::threshold_q`]).
    pub fn thresholds_q(&self, cost_limits: &[f64], episode_len: usize) -> Result<Vec<f64>> {
        match &self.uspc.threshold_q {
            Some(v) if v.len() != cost_limits.len() => Err(Error::Config(format!(
                "uspc.threshold_q has {} values but there are {} constraints",
                v.len(),
                cost_limits.len()
            ))),
            Some(v) => Ok(v.clone()),
            None => Ok(cost_limits
                .iter()
                .map(|&h| episode_threshold_to_q(h, self.td3.gamma, episode_len))
                .collect()),
        }
    }
}

/// FSRL's conversion of an episode cost limit `h` over `t` steps into Q units:
/// `h * (1 - gamma^t) / ((1 - gamma) * t)`.
pub fn episode_threshold_to_q(h: f64, gamma: f64, t: usize) -> f64 {
    let t = t.max(1) as f64;
    if gamma == 0.0 {
        return h / t;
    }
    h * (1.0 - gamma.powf(t)) / ((1.0 - gamma) * t)
}

/// Recursively overlays `over` on `base`: tables merge key by key, anything else replaces.
fn merge(mut base: toml::Table, over: toml::Table) -> toml::Table {
    for (k, v) in over {
        let merged = match (base.remove(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => toml::Value::Table(merge(b, o)),
            (_, v) => v,
        };
        base.insert(k, merged);
    }
    base
}

#[cfg(test)]
mod tests;
