//! The presets: the paper's configuration ([`Config::paper`], [`Config::paper_for`]), the
//! built-in tasks' ([`Config::for_env`]) and the small sizes ([`Config::preset`]), each value
//! with where it comes from.

use super::validate::pos;
use super::*;

impl Config {
    /// The paper's configuration: OmniSafe TD3Lag defaults (its lambda warm-up included) and
    /// Table 2.
    pub fn paper() -> Self {
        Self {
            seed: 0,
            train: TrainConfig::default(),
            td3: Td3Config::default(),
            lagrange: LagrangeConfig {
                warmup_steps: OMNISAFE_LAMBDA_WARMUP_STEPS,
                ..LagrangeConfig::default()
            },
            uspc: UspcConfig::default(),
            cvpo: CvpoConfig::default(),
            onpolicy: OnPolicyConfig::default(),
        }
    }

    /// The paper's configuration for a task id and algorithm: [`Config::paper`], then Table 2's
    /// L = 10 for the velocity tasks (L = 2 elsewhere), then the framework the paper took the
    /// algorithm's other settings from (its Appendix C):
    /// - TD3 family, OmniSafe: the per-task TD3Lag settings for the Circle and Goal tasks (actor
    ///   lr 5e-6, critic lr 1e-3, lambda init 0, lambda lr 5e-7) and TD3PID's PID gains there
    ///   (Kp 5e-7, Ki 1e-8, Kd 1e-8; used with `lagrange.method = "pid"`); the lambda
    ///   warm-up of [`Config::paper`];
    /// - CVPO family, FSRL's training config (see [`CvpoConfig`]): E-step KL 0.02, one M-step
    ///   iteration, one reward critic, 0.2 updates per step; for `Safety*` ids its
    ///   `MujocoBaseCfg`, gamma 0.995 and n = 3.
    pub fn paper_for(env_id: &str, algo: Algorithm) -> Self {
        let mut c = Self::paper();
        if env_id.contains("Velocity") {
            c.uspc.lipschitz = 10.0;
        }
        if algo.is_on_policy() {
            c.on_policy_paper(algo);
            return c;
        }
        if algo.is_cvpo() {
            c.cvpo.estep_kl = 0.02;
            c.cvpo.mstep_iterations = 1;
            c.cvpo.reward_critics = 1;
            c.train.utd_ratio = 0.2;
            if env_id.starts_with("Safety") {
                c.td3.gamma = 0.995;
                c.cvpo.n_step = 3;
            }
            return c;
        }
        let omnisafe_override = ["PointCircle1", "CarCircle1", "PointGoal1", "CarGoal1"]
            .iter()
            .any(|task| env_id.starts_with(&format!("Safety{task}-")));
        if omnisafe_override {
            c.td3.actor_lr = 5e-6;
            c.td3.critic_lr = 1e-3;
            c.lagrange.init = 0.0;
            c.lagrange.lr = 5e-7;
            c.lagrange.pid_kp = 5e-7;
            c.lagrange.pid_ki = 1e-8;
            c.lagrange.pid_kd = 1e-8;
        }
        c
    }

    /// OmniSafe 0.5's on-policy values of the shared sections (`configs/on-policy/*.yaml`):
    /// 1e7 steps, no uniform warm-up, the multiplier's `lagrangian_multiplier_init` 0.001 and
    /// `lambda_lr` 0.035, `J_c` over the logger's `window_lens` of 100 episodes; CPO's four
    /// differences from PPOLag.yaml in `[onpolicy]`.
    fn on_policy_paper(&mut self, algo: Algorithm) {
        self.train.steps = 10_000_000;
        self.train.start_steps = 0;
        self.train.update_after = 0;
        self.lagrange.init = 0.001;
        self.lagrange.lr = 0.035;
        self.lagrange.cost_window = 100;
        // OmniSafe's on-policy algorithms have no lambda warm-up.
        self.lagrange.warmup_steps = 0;
        self.lagrange.method = LagrangeMethod::Adam;
        if algo == Algorithm::CppoPid {
            self.cppo_pid_gains();
        }
        if algo == Algorithm::Cpo {
            let o = &mut self.onpolicy;
            o.update_iters = 10;
            o.batch_size = 128;
            o.target_kl = 0.01;
            o.critic_lr = 1e-3;
            o.kl_early_stop = false;
        }
    }

    /// CPPOPID.yaml's `lagrange_cfgs`: Kp 0.1, Ki 0.01, Kd 0.01, d_delay 10, EMA rates 0.95 /
    /// 0.95, `sum_norm` true, `diff_norm` false, `penalty_max` 100, initial integral 0.001.
    fn cppo_pid_gains(&mut self) {
        let l = &mut self.lagrange;
        l.method = LagrangeMethod::Pid;
        l.pid_kp = 0.1;
        l.pid_ki = 0.01;
        l.pid_kd = 0.01;
        l.pid_d_delay = 10;
        l.pid_delta_p_ema_alpha = 0.95;
        l.pid_delta_d_ema_alpha = 0.95;
        l.pid_sum_norm = true;
        l.pid_diff_norm = false;
        l.pid_penalty_max = 100.0;
        l.init = 0.001;
    }

    /// A built-in task's on-policy settings, on top of [`Config::for_env`] (which already
    /// holds the epoch length): the paper's on-policy values ([`Config::on_policy_paper`])
    /// where they concern the algorithm, with the step budget, evaluation and cost limits of
    /// the task, and two scaled quantities:
    /// - `J_c` over 10 episodes (100 on toy-1d), as the task's off-policy runs: OmniSafe's 100
    ///   episodes span 5 of its epochs of 20 episodes, 10 span 5 epochs of 2 here;
    /// - lambda lr 0.1 instead of 0.035: Adam moves lambda by about its rate per epoch, and
    ///   OmniSafe's 500 epochs become 8-60 here (the grid's budgets), so 0.035 could not
    ///   bring lambda past 1 where `(A_r - lambda A_c) / (1 + lambda)` starts to weigh the cost
    ///   advantage (standardised `A_r`) as much as the reward.
    fn on_policy_builtin(&mut self, env: &str, algo: Algorithm) {
        let (steps, eval_every, eval_episodes) = (
            self.train.steps,
            self.train.eval_every,
            self.train.eval_episodes,
        );
        let window = if env == "toy-1d" { 100 } else { 10 };
        self.on_policy_paper(algo);
        self.train.steps = steps;
        self.train.eval_every = eval_every;
        self.train.eval_episodes = eval_episodes;
        self.lagrange.cost_window = window;
        self.lagrange.lr = 0.1;
    }

    /// The defaults of a preset for a task and algorithm: see [`Preset`].
    pub fn preset(preset: Preset, env: &str, algo: Algorithm) -> Self {
        let builtin = crate::env::ENV_NAMES.contains(&env);
        match (preset, builtin) {
            (Preset::Auto | Preset::Small, true) if algo.is_on_policy() => {
                let mut c = Self::for_env(env);
                c.on_policy_builtin(env, algo);
                c
            }
            (Preset::Auto | Preset::Small, true) => Self::for_env(env),
            (Preset::Auto, false) | (Preset::Paper, _) => Self::paper_for(env, algo),
            (Preset::Small, false) => {
                let mut c = Self::paper_for(env, algo);
                c.shrink_networks();
                c
            }
        }
    }

    /// The built-in tasks' sizes: [64, 64] networks, 16 + 16 anchors, batch 128.
    fn shrink_networks(&mut self) {
        self.td3.hidden = vec![64, 64];
        self.cvpo.hidden = vec![64, 64];
        self.uspc.ssn_hidden = vec![64, 64];
        self.uspc.k_loc = 16;
        self.uspc.k_glob = 16;
        self.train.batch_size = 128;
    }

    /// Defaults for a built-in environment, scaled down from [`Config::paper`] so the task
    /// learns in minutes on 2 cores:
    /// - all tasks: hidden [64, 64] for actor, critics and SSN (TD3 and CVPO); 16 + 16 anchors; batch 128
    ///   (64 for toy-1d); warm-up of 1-2k steps instead of 25k; lambda lr 0.01 instead of 1e-5
    ///   (OmniSafe's rate is tuned for 3e6 steps and would barely move in 5e4) and lambda
    ///   starts at 0; learning rates 1e-3 for critics (OmniSafe's Circle override).
    /// - toy-1d (one-step episodes with 0/1 costs): J_c averages 100 episodes, lambda lr 0.05,
    ///   actor lr 1e-3, 4000 steps, and L = 1: its Q_c lies in [0, 1] over an action range of
    ///   2, and with L = 2 the certified safe set collapsed onto the policy's own actions
    ///   (`docs/defaults.md`).
    /// - velocity: L = 10, as the paper's Table 2 does for its velocity task.
    /// - point-goal: 60000 steps (120 episodes; TD3 reaches the greedy controller's reward by
    ///   about 30000), evaluation every 5000, and lambda lr 1e-3: a step earns about 0.05
    ///   reward against a cost of 1 inside a hazard, so lambda of order 0.1 already balances
    ///   them, and 0.01 drove lambda to 50 within ten episodes and then back to 0
    ///   (`docs/defaults.md`).
    /// - the multipliers: no warm-up (200k steps would outlast every built-in run), and PID
    ///   gains in OmniSafe's proportions to the task's Adam rate (see `set_builtin_pid_gains`).
    ///
    /// On-policy epochs (`onpolicy.steps_per_epoch`, OmniSafe 20000 = 20 episodes of 1000
    /// steps): 1000 steps on point-circle, point-goal (2 episodes of 500) and velocity (5 of
    /// 200), 200 on toy-1d (200 one-step episodes), so the grid's budgets of 4000-10000 steps
    /// give 8-20 policy versions; the rest of `[onpolicy]` is OmniSafe's.
    pub fn for_env(env: &str) -> Self {
        let mut c = Self::paper();
        c.shrink_networks();
        c.onpolicy.steps_per_epoch = if env == "toy-1d" { 200 } else { 1_000 };
        c.td3.critic_lr = 1e-3;
        c.lagrange.init = 0.0;
        c.lagrange.lr = 0.01;
        c.lagrange.warmup_steps = 0;
        c.train.eval_episodes = 3;
        match env {
            "toy-1d" => {
                c.train.steps = 4_000;
                c.train.start_steps = 500;
                c.train.update_after = 500;
                c.train.batch_size = 64;
                c.train.buffer_capacity = 20_000;
                c.train.eval_every = 1_000;
                c.train.eval_episodes = 100;
                c.td3.actor_lr = 1e-3;
                c.lagrange.lr = 0.05;
                c.lagrange.cost_window = 100;
                c.uspc.lipschitz = 1.0;
            }
            "point-goal" => {
                c.train.steps = 60_000;
                c.train.start_steps = 2_000;
                c.train.update_after = 1_000;
                c.train.buffer_capacity = 200_000;
                c.train.eval_every = 5_000;
                c.lagrange.lr = 1e-3;
            }
            "velocity" => {
                c.train.steps = 40_000;
                c.train.start_steps = 2_000;
                c.train.update_after = 1_000;
                c.train.buffer_capacity = 200_000;
                c.train.eval_every = 5_000;
                c.uspc.lipschitz = 10.0;
            }
            _ => {
                c.train.steps = 100_000;
                c.train.start_steps = 2_000;
                c.train.update_after = 1_000;
                c.train.buffer_capacity = 200_000;
                c.train.eval_every = 10_000;
            }
        }
        c.set_builtin_pid_gains(builtin_cost_limit(env));
        c
    }

    /// PID gains for a built-in task whose episode cost limit is `h`, set from its Adam rate
    /// `lagrange.lr` in TD3PID's proportions to TD3Lag (Kp = lr / 10, Ki = Kd = lr / 100 at
    /// OmniSafe's h = 25: 1e-6 and 1e-7 for its lr 1e-5), scaled by 25 / h: the PID terms act
    /// on `J_c - h` in cost units while an Adam step is unit-free, so a task whose costs are
    /// k times smaller needs k times the gains for lambda to move as fast. Chosen by this rule,
    /// not tuned on results: point-circle (lr 0.01, h 25) Kp 1e-3, Ki = Kd 1e-4; velocity (0.01,
    /// 10) 2.5e-3, 2.5e-4; point-goal (1e-3, 10) 2.5e-4, 2.5e-5; toy-1d (0.05, 0.1) 1.25, 0.125.
    /// The other PID keys keep TD3PID's values.
    fn set_builtin_pid_gains(&mut self, h: f64) {
        let scaled = self.lagrange.lr * 25.0 / h;
        self.lagrange.pid_kp = scaled / 10.0;
        self.lagrange.pid_ki = scaled / 100.0;
        self.lagrange.pid_kd = scaled / 100.0;
    }
}

/// The first default episode cost limit of built-in task `env`; OmniSafe's 25 for any other.
fn builtin_cost_limit(env: &str) -> f64 {
    crate::env::make(env, 0)
        .ok()
        .and_then(|e| e.spec().cost_limits.first().copied())
        .filter(|h| pos(*h))
        .unwrap_or(25.0)
}
