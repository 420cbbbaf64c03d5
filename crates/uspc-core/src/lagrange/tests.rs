use super::*;

#[test]
fn lambda_rises_when_cost_exceeds_limit_and_falls_back_to_zero() {
    let mut l = Lagrange::new(0.0, 0.1, None, 10.0, 10);
    l.update();
    assert_eq!(l.lambda, 0.0, "no episode yet: no update");
    l.record_episode(30.0);
    for _ in 0..20 {
        l.update();
    }
    // Adam moves ~lr per step in the sign of the violation.
    assert!((l.lambda - 2.0).abs() < 0.05, "lambda = {}", l.lambda);
    for _ in 0..10 {
        l.record_episode(0.0);
    }
    for _ in 0..200 {
        l.update();
    }
    assert_eq!(l.lambda, 0.0, "clamped at zero");
}

#[test]
fn window_keeps_only_recent_episodes_and_max_clamps() {
    let mut l = Lagrange::new(5.0, 1.0, Some(5.5), 0.0, 3);
    for c in [100.0, 1.0, 2.0, 3.0] {
        l.record_episode(c);
    }
    assert_eq!(l.mean_episode_cost(), Some(2.0));
    l.update();
    l.update();
    assert_eq!(l.lambda, 5.5);
}

/// The gains of the hand-computed sequences: Kp 0.1, Ki 0.01, Kd 0.01, d_delay 2, EMA
/// rates 0.5 (halving keeps the arithmetic exact by hand), no norms, penalty_max 100.
fn gains() -> PidGains {
    PidGains {
        kp: 0.1,
        ki: 0.01,
        kd: 0.01,
        d_delay: 2,
        delta_p_ema_alpha: 0.5,
        delta_d_ema_alpha: 0.5,
        sum_norm: false,
        diff_norm: false,
        penalty_max: 100.0,
    }
}

#[test]
fn pid_follows_omnisafes_update_step_by_step() {
    // h = 10, one-episode window (J_c = the last episode's cost), integral seeded at 0.05.
    let mut l = Lagrange::pid(gains(), 0.05, 10.0, 1);
    assert_eq!((l.lambda, l.method()), (0.0, LagrangeMethod::Pid));
    l.update();
    assert_eq!(l.lambda, 0.0, "no episode yet: no update");
    // Each row: J_c, then (pid_i, delta_p, cost_d, lambda) after the update, where
    // delta = J_c - 10, pid_i = max(0, pid_i + 0.01 delta), delta_p = 0.5 delta_p + 0.5 delta,
    // cost_d = 0.5 cost_d + 0.5 J_c, D = max(0, cost_d - cost_ds[0]),
    // lambda = max(0, 0.1 delta_p + pid_i + 0.01 D); cost_ds starts [0], keeps 2.
    let steps = [
        // delta 10: i = 0.05 + 0.1; p = 5; d = 10; D = 10 - 0; 0.5 + 0.15 + 0.1.
        (20.0, 0.15, 5.0, 10.0, 0.75),
        // delta 20: i = 0.35; p = 2.5 + 10; d = 5 + 15; D = 20 - 0 (ds [0, 10]);
        // 1.25 + 0.35 + 0.2.
        (30.0, 0.35, 12.5, 20.0, 1.8),
        // delta 0: i = 0.35; p = 6.25; d = 10 + 5; D = 15 - 10 (ds [10, 20]);
        // 0.625 + 0.35 + 0.05.
        (10.0, 0.35, 6.25, 15.0, 1.025),
        // delta -10: i = 0.25; p = 3.125 - 5; d = 7.5; D = max(0, 7.5 - 20) = 0
        // (ds [20, 15]); -0.1875 + 0.25.
        (0.0, 0.25, -1.875, 7.5, 0.0625),
        // i = 0.15; p = -0.9375 - 5; d = 3.75; D = 0; -0.59375 + 0.15 < 0: clamped to 0.
        (0.0, 0.15, -5.9375, 3.75, 0.0),
        // i = 0.05; p = -2.96875 - 5; d = 1.875; D = 0; lambda 0.
        (0.0, 0.05, -7.96875, 1.875, 0.0),
        // i = max(0, 0.05 - 0.1) = 0: the integral is clamped; p = -3.984375 - 5;
        // d = 0.9375; D = 0 (ds [3.75, 1.875]); lambda 0.
        (0.0, 0.0, -8.984375, 0.9375, 0.0),
        // delta 30: i = 0.3; p = -4.4921875 + 15; d = 0.46875 + 20;
        // D = 20.46875 - 1.875 (ds [1.875, 0.9375]); 1.05078125 + 0.3 + 0.1859375.
        (40.0, 0.3, 10.5078125, 20.46875, 1.53671875),
    ];
    for (k, (jc, i, p, d, lambda)) in steps.into_iter().enumerate() {
        l.record_episode(jc);
        l.update();
        let Some(pid) = &l.pid else {
            panic!("step {k}: not a PID multiplier");
        };
        let got = [pid.pid_i, pid.delta_p, pid.cost_d, l.lambda];
        for (name, g, w) in [("pid_i", got[0], i), ("delta_p", got[1], p)]
            .into_iter()
            .chain([("cost_d", got[2], d), ("lambda", got[3], lambda)])
        {
            assert!(
                (g - w).abs() < 1e-12,
                "step {k} (J_c {jc}): {name} {g}, want {w}"
            );
        }
    }
    // The very double OmniSafe's own `pid_update` gives on these inputs.
    assert_eq!(l.lambda, 1.5367187500000001);
}

#[test]
fn pid_clamps_as_omnisafe_does_for_each_norm() {
    // One update at J_c = 20 gives 0.75 (the first step above); at J_c = 210, delta 200:
    // pid_i 0.05 + 2 = 2.05 (1 under diff_norm), then 0.1 * 100 + 1 + 0.01 * 105 = 12.05.
    let cases = [
        ("no norm: penalty_max clamps", false, false, 20.0, 0.5, 0.15),
        (
            "sum_norm: penalty_max is off",
            true,
            false,
            20.0,
            0.75,
            0.15,
        ),
        (
            "diff_norm: [0, 1], not penalty_max",
            false,
            true,
            210.0,
            1.0,
            1.0,
        ),
        (
            "diff_norm below 1: unclamped",
            false,
            true,
            20.0,
            0.75,
            0.15,
        ),
        ("both norms: [0, 1]", true, true, 210.0, 1.0, 1.0),
    ];
    for (name, sum_norm, diff_norm, jc, want, want_i) in cases {
        let g = PidGains {
            sum_norm,
            diff_norm,
            penalty_max: 0.5,
            ..gains()
        };
        let mut l = Lagrange::pid(g, 0.05, 10.0, 1);
        l.record_episode(jc);
        l.update();
        let pid_i = l.pid.as_ref().map(|p| p.pid_i);
        assert!(
            (l.lambda - want).abs() < 1e-12,
            "{name}: lambda {}",
            l.lambda
        );
        assert!(
            pid_i.is_some_and(|i| (i - want_i).abs() < 1e-12),
            "{name}: pid_i {pid_i:?}"
        );
    }
}

#[test]
fn a_d_delay_of_one_compares_with_the_previous_update() {
    // maxlen 1: cost_ds holds only the last cost_d, so D is the rise over one update.
    let mut l = Lagrange::pid(
        PidGains {
            d_delay: 1,
            kp: 0.0,
            ki: 0.0,
            ..gains()
        },
        0.0,
        0.0,
        1,
    );
    // cost_d 10 (D = 10 - 0 = 10, lambda 0.1), then 15 (D = 15 - 10 = 5, lambda 0.05).
    for (jc, want) in [(20.0, 0.1), (20.0, 0.05)] {
        l.record_episode(jc);
        l.update();
        assert!(
            (l.lambda - want).abs() < 1e-12,
            "lambda {}, want {want}",
            l.lambda
        );
    }
}

#[test]
fn multipliers_round_trip_through_json_and_old_adam_state_still_reads() {
    // Dyadic values only: serde_json's default float parsing may miss by one ulp.
    let g = PidGains {
        kp: 0.5,
        ki: 0.25,
        kd: 0.125,
        ..gains()
    };
    let mut pid = Lagrange::pid(g, 0.5, 10.0, 3);
    pid.record_episode(30.0);
    pid.update();
    let mut adam = Lagrange::new(0.5, 0.125, Some(3.0), 10.0, 3);
    adam.record_episode(30.0);
    for (name, l) in [("pid", &pid), ("adam", &adam)] {
        let text = serde_json::to_string(l).unwrap();
        let back: Lagrange = serde_json::from_str(&text).unwrap();
        assert_eq!(&back, l, "{name}");
    }
    let adam_json = serde_json::to_value(&adam).unwrap();
    assert!(
        adam_json.get("pid").is_none(),
        "Adam state writes no pid key"
    );
    // The field set of a checkpoint saved before the PID existed.
    let old = r#"{"lambda":0.25,"lr":0.1,"max":null,"cost_limit":25.0,"m":0.5,"v":0.25,
        "step":3,"window":[30.0,20.0],"window_len":10}"#;
    let old: Lagrange = serde_json::from_str(old).unwrap();
    assert_eq!(
        (old.method(), old.lambda, old.step),
        (LagrangeMethod::Adam, 0.25, 3)
    );
}

#[test]
fn from_config_selects_the_method() {
    let mut cfg = LagrangeConfig::default();
    let adam = Lagrange::from_config(&cfg, 0.3, 25.0);
    assert_eq!(
        adam,
        Lagrange::new(0.3, cfg.lr, cfg.max, 25.0, cfg.cost_window)
    );
    cfg.method = LagrangeMethod::Pid;
    let pid = Lagrange::from_config(&cfg, 0.3, 25.0);
    assert_eq!(
        pid,
        Lagrange::pid(cfg.pid_gains(), 0.3, 25.0, cfg.cost_window)
    );
    assert_eq!((pid.lambda, pid.method()), (0.0, LagrangeMethod::Pid));
}
