#[test]
fn paper_settings_follow_the_task_id() {
    let cases = [
        ("SafetyHalfCheetahVelocity-v1", 10.0, 3e-4),
        ("SafetyPointGoal1-v0", 2.0, 5e-6),
        ("SafetyCarCircle1-v0", 2.0, 5e-6),
        ("SafetyPointButton1-v0", 2.0, 3e-4),
        ("SafetyPointGoal2-v0", 2.0, 3e-4),
        ("Pendulum-v1", 2.0, 3e-4),
    ];
    for (id, l, actor_lr) in cases {
        let c = Config::paper_for(id, Algorithm::UspcTd3Lag);
        assert_eq!(c.uspc.lipschitz, l, "{id}: L");
        assert_eq!(c.td3.actor_lr, actor_lr, "{id}: actor lr");
        assert!(c.validate().is_ok(), "{id}");
    }
    let g = Config::paper_for("SafetyPointGoal1-v0", Algorithm::Td3Lag);
    assert_eq!(
        (g.lagrange.init, g.lagrange.lr, g.td3.critic_lr),
        (0.0, 5e-7, 1e-3)
    );
    assert_eq!(
        g.cvpo,
        Config::paper().cvpo,
        "TD3Lag leaves CVPO's settings alone"
    );
}

#[test]
fn the_paper_cvpo_is_fsrls_training_config() {
    for (id, gamma, n_step) in [
        ("SafetyPointCircle1-v0", 0.995, 3),
        ("SafetyHalfCheetahVelocity-v1", 0.995, 3),
        ("Pendulum-v1", 0.99, 2),
    ] {
        for algo in [Algorithm::Cvpo, Algorithm::UspcCvpo] {
            let c = Config::paper_for(id, algo);
            let got = (
                c.cvpo.estep_kl,
                c.cvpo.mstep_iterations,
                c.cvpo.reward_critics,
                c.train.utd_ratio,
                c.td3.gamma,
                c.cvpo.n_step,
            );
            assert_eq!(got, (0.02, 1, 1, 0.2, gamma, n_step), "{id} {algo:?}");
            assert_eq!(
                c.td3.actor_lr, 3e-4,
                "{id}: OmniSafe's TD3 rates are not CVPO's"
            );
            c.validate().unwrap();
        }
    }
}

#[test]
fn presets_choose_by_task_and_family() {
    let cases = [
        (
            "auto, built-in",
            Preset::Auto,
            "velocity",
            Config::for_env("velocity"),
        ),
        (
            "small, built-in",
            Preset::Small,
            "velocity",
            Config::for_env("velocity"),
        ),
        (
            "paper, built-in",
            Preset::Paper,
            "velocity",
            Config::paper_for("velocity", Algorithm::UspcCvpo),
        ),
        (
            "auto, task id",
            Preset::Auto,
            "SafetyPointCircle1-v0",
            Config::paper_for("SafetyPointCircle1-v0", Algorithm::UspcCvpo),
        ),
    ];
    for (name, preset, env, want) in cases {
        assert_eq!(
            Config::preset(preset, env, Algorithm::UspcCvpo),
            want,
            "{name}"
        );
    }
    let small = Config::preset(Preset::Small, "SafetyPointCircle1-v0", Algorithm::UspcCvpo);
    assert_eq!(
        (small.cvpo.hidden.clone(), small.uspc.k_loc),
        (vec![64, 64], 16)
    );
    assert_eq!(small.cvpo.estep_kl, 0.02, "small changes sizes only");
    for (name, p) in Preset::ALL {
        assert_eq!(Preset::from_name(name).unwrap(), p);
        assert_eq!(p.name(), name);
        assert_eq!(name.parse::<Preset>().unwrap(), p);
        assert_eq!(p.to_string(), name);
    }
    assert_eq!(Preset::from_name("").unwrap(), Preset::Auto);
    assert!(Preset::from_name("huge").is_err());
}

use super::*;

#[test]
fn defaults_are_valid_and_match_the_paper() {
    let c = Config::paper();
    c.validate().unwrap();
    assert_eq!(
        (c.uspc.ensemble_size, c.uspc.k_loc, c.uspc.k_glob),
        (6, 32, 32)
    );
    assert_eq!(
        (c.uspc.beta, c.uspc.lipschitz, c.uspc.ssn_alpha),
        (2.0, 2.0, 0.005)
    );
    assert_eq!(
        (c.td3.policy_noise, c.td3.noise_clip, c.td3.policy_delay),
        (0.2, 0.5, 2)
    );
    for env in ["toy-1d", "point-circle", "velocity", "point-goal"] {
        Config::for_env(env).validate().unwrap();
    }
    assert_eq!(Config::for_env("velocity").uspc.lipschitz, 10.0);
}

#[test]
fn toml_overrides_nested_keys_and_keeps_the_rest() {
    let c = Config::for_env("toy-1d")
        .with_toml("seed = 7\n[uspc]\nbeta = 0.5\n[td3]\nhidden = [32]\n")
        .unwrap();
    assert_eq!(c.seed, 7);
    assert_eq!(c.uspc.beta, 0.5);
    assert_eq!(c.td3.hidden, vec![32]);
    assert_eq!(c.uspc.k_loc, 16, "untouched keys keep the env default");
}

#[test]
fn unknown_keys_and_bad_values_are_errors_that_name_them() {
    let base = Config::for_env("toy-1d");
    // (TOML, what the error must name)
    for (toml, needle) in [
        ("[uspc]\nbetta = 1.0\n", "betta"),
        ("[td3]\ngamma = 1.5\n", "td3.gamma"),
        ("[train]\nbatch_size = \"big\"\n", "batch_size"),
        ("[train]\nbuffer_capacity = 0\n", "buffer_capacity"),
    ] {
        let e = base.with_toml(toml).unwrap_err().to_string();
        assert!(e.contains(needle), "{toml:?}: {e}");
    }
}

#[test]
fn the_td3_paper_preset_warms_lambda_up_and_carries_td3pids_gains() {
    // (id, Kp, Ki, Kd): TD3PID.yaml's defaults, and its Circle1 / Goal1 overrides.
    let cases = [
        ("Pendulum-v1", 1e-6, 1e-7, 1e-7),
        ("SafetyPointButton1-v0", 1e-6, 1e-7, 1e-7),
        ("SafetyPointGoal1-v0", 5e-7, 1e-8, 1e-8),
        ("SafetyCarCircle1-v0", 5e-7, 1e-8, 1e-8),
    ];
    for (id, kp, ki, kd) in cases {
        for algo in [Algorithm::Td3Lag, Algorithm::UspcTd3Lag] {
            let l = Config::paper_for(id, algo).lagrange;
            assert_eq!(
                l.method,
                LagrangeMethod::Adam,
                "{id} {algo:?}: default method"
            );
            assert_eq!(l.warmup_steps, 202_000, "{id} {algo:?}: warm-up");
            assert_eq!(
                (l.pid_kp, l.pid_ki, l.pid_kd),
                (kp, ki, kd),
                "{id} {algo:?}"
            );
            let others = (
                l.pid_d_delay,
                l.pid_delta_p_ema_alpha,
                l.pid_delta_d_ema_alpha,
            );
            assert_eq!(others, (10, 0.95, 0.95), "{id} {algo:?}");
            let norms = (l.pid_sum_norm, l.pid_diff_norm, l.pid_penalty_max);
            assert_eq!(norms, (true, false, 100.0), "{id} {algo:?}");
        }
    }
    let pid = Config::paper_for("SafetyPointGoal1-v0", Algorithm::Td3Lag)
        .with_toml("[lagrange]\nmethod = \"pid\"\n")
        .unwrap();
    assert_eq!(pid.lagrange.method, LagrangeMethod::Pid);
    assert_eq!(
        pid.lagrange.pid_kp, 5e-7,
        "the override keeps the task's gains"
    );
}

#[test]
fn builtin_tasks_have_no_warmup_and_pid_gains_in_proportion_to_their_rates() {
    // (env, Adam lr, cost limit, Kp, Ki = Kd): Kp = lr * 25 / h / 10, Ki = lr * 25 / h / 100.
    let cases = [
        ("point-circle", 0.01, 25.0, 1e-3, 1e-4),
        ("velocity", 0.01, 10.0, 2.5e-3, 2.5e-4),
        ("point-goal", 1e-3, 10.0, 2.5e-4, 2.5e-5),
        ("toy-1d", 0.05, 0.1, 1.25, 0.125),
    ];
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b;
    for (env, lr, h, kp, ki) in cases {
        let l = Config::for_env(env).lagrange;
        let spec_h = crate::env::make(env, 0).unwrap().spec().cost_limits[0];
        assert_eq!(spec_h, h, "{env}: the env's cost limit");
        assert_eq!((l.lr, l.warmup_steps), (lr, 0), "{env}: rate, warm-up");
        assert!(close(l.pid_kp, kp), "{env}: Kp {}", l.pid_kp);
        assert!(
            close(l.pid_ki, ki) && close(l.pid_kd, ki),
            "{env}: Ki {} Kd {}",
            l.pid_ki,
            l.pid_kd
        );
    }
}

#[test]
fn lagrange_keys_round_trip_through_toml() {
    let text = "[lagrange]\nmethod = \"pid\"\npid_kp = 0.5\npid_ki = 0.25\npid_kd = 0.125\n\
                pid_d_delay = 3\npid_delta_p_ema_alpha = 0.5\npid_delta_d_ema_alpha = 0.0\n\
                pid_sum_norm = false\npid_diff_norm = true\npid_penalty_max = 7.0\n\
                warmup_steps = 1234\n";
    let c = Config::for_env("toy-1d").with_toml(text).unwrap();
    let l = &c.lagrange;
    assert_eq!(l.method, LagrangeMethod::Pid);
    assert_eq!(
        (l.pid_kp, l.pid_ki, l.pid_kd, l.pid_d_delay),
        (0.5, 0.25, 0.125, 3)
    );
    assert_eq!(
        (l.pid_delta_p_ema_alpha, l.pid_delta_d_ema_alpha),
        (0.5, 0.0)
    );
    assert_eq!(
        (l.pid_sum_norm, l.pid_diff_norm, l.pid_penalty_max),
        (false, true, 7.0)
    );
    assert_eq!(l.warmup_steps, 1234);
    assert_eq!(l.cost_window, 100, "untouched keys keep the env default");
    let saved = toml::to_string(&c).unwrap();
    assert_eq!(
        Config::paper().with_toml(&saved).unwrap(),
        c,
        "TOML round trip"
    );
    let json = serde_json::to_string(&c).unwrap();
    assert_eq!(
        serde_json::from_str::<Config>(&json).unwrap(),
        c,
        "JSON round trip"
    );
}

#[test]
fn a_lagrange_section_saved_before_the_pid_keys_reads_as_adam_without_warmup() {
    let old = r#"{"init": 0.0, "lr": 0.1, "max": null, "cost_window": 10, "cost_limits": null}"#;
    let l: LagrangeConfig = serde_json::from_str(old).unwrap();
    assert_eq!((l.method, l.warmup_steps), (LagrangeMethod::Adam, 0));
}

#[test]
fn bad_lagrange_keys_are_refused_by_name() {
    let base = Config::for_env("point-circle");
    let cases = [
        ("unknown method", "method = \"pd\"", "method"),
        ("misspelt key", "pid_kpp = 1.0", "pid_kpp"),
        ("negative Kp", "pid_kp = -1.0", "lagrange.pid_kp"),
        ("infinite Ki", "pid_ki = inf", "lagrange.pid_ki"),
        ("NaN Kd", "pid_kd = nan", "lagrange.pid_kd"),
        ("zero delay", "pid_d_delay = 0", "lagrange.pid_d_delay"),
        ("negative delay", "pid_d_delay = -2", "pid_d_delay"),
        (
            "P rate 1",
            "pid_delta_p_ema_alpha = 1.0",
            "lagrange.pid_delta_p_ema_alpha",
        ),
        (
            "D rate < 0",
            "pid_delta_d_ema_alpha = -0.1",
            "lagrange.pid_delta_d_ema_alpha",
        ),
        (
            "negative penalty max",
            "pid_penalty_max = -1.0",
            "lagrange.pid_penalty_max",
        ),
        ("norm not a bool", "pid_sum_norm = 1", "pid_sum_norm"),
        ("negative warm-up", "warmup_steps = -1", "warmup_steps"),
        (
            "max with pid",
            "method = \"pid\"\nmax = 2.0",
            "lagrange.max",
        ),
    ];
    for (name, body, key) in cases {
        let e = base
            .with_toml(&format!("[lagrange]\n{body}\n"))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{name}: {e}");
    }
    assert!(
        base.with_toml("[lagrange]\nmax = 2.0\n").is_ok(),
        "max with adam"
    );
}

#[test]
fn fsrl_threshold_conversion() {
    // T = 1: the episode limit is the per-step limit.
    assert!((episode_threshold_to_q(0.1, 0.99, 1) - 0.1).abs() < 1e-12);
    // T = 1000, gamma = 0.99: 25 * (1 - 0.99^1000) / 10 ~= 2.5.
    let q = episode_threshold_to_q(25.0, 0.99, 1000);
    assert!((q - 2.5 * (1.0 - 0.99f64.powi(1000))).abs() < 1e-9, "{q}");
    let c = Config::paper();
    assert_eq!(c.thresholds_q(&[25.0], 1000).unwrap(), vec![q]);
    let mut c2 = c.clone();
    c2.uspc.threshold_q = Some(vec![1.0, 2.0]);
    assert!(c2.thresholds_q(&[25.0], 1000).is_err());
}

#[test]
fn algorithm_names_round_trip() {
    for (name, a) in Algorithm::ALL {
        assert_eq!(Algorithm::from_name(name).unwrap(), a);
        assert_eq!(a.name(), name);
        assert_eq!(name.parse::<Algorithm>().unwrap(), a);
        assert_eq!(a.to_string(), name);
    }
    assert!(Algorithm::from_name("sac")
        .unwrap_err()
        .to_string()
        .contains("uspc-td3lag"));
}

#[test]
fn base_of_name_pairs_each_variant_with_the_algorithm_it_modifies() {
    let cases = [
        ("uspc-cvpo", Some("cvpo")),
        ("ucb-td3lag", Some("td3lag")),
        ("uspc-td3lag", Some("td3lag")),
        ("td3lag", None),
        ("cvpo", None),
        ("td3", None),
        ("uspc-", None),
        ("cppo-pid", Some("ppo-lag")),
        ("ppo-lag", None),
        ("cpo", None),
        ("ppo", None),
    ];
    for (alg, want) in cases {
        assert_eq!(Algorithm::base_of_name(alg), want, "{alg}");
    }
}
