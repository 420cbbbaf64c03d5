//! The `uspc` binary, run as a user would.

use std::process::Command;

fn uspc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uspc"))
}

#[test]
fn train_writes_a_summary_with_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("summary.json");
    let out = uspc()
        .args([
            "train",
            "--env",
            "toy-1d",
            "--algo",
            "uspc-td3lag",
            "--steps",
            "700",
            "--seed",
            "3",
            "--quiet",
        ])
        .arg("--summary-json")
        .arg(&summary)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    for key in [
        "episodes",
        "mean_reward_last10",
        "mean_cost_last10",
        "violation_rate",
        "env_steps",
        "updates",
        "seconds",
    ] {
        assert!(s.get(key).is_some(), "summary lacks {key}: {s}");
    }
    assert_eq!(s["env_steps"], 700);
    assert_eq!(s["episodes"], 700, "toy-1d episodes are one step");
    assert_eq!(s["updates"], 201, "updates from step 500 on, one per step");
    assert_eq!(s["algorithm"], "uspc-td3lag");
    let v = s["violation_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&v));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("violation rate"), "{stdout}");
}

#[test]
fn config_file_overrides_and_errors_name_the_bad_key() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.toml");
    std::fs::write(&good, "[uspc]\nbeta = 0.5\n[train]\nsteps = 123\n").unwrap();
    let out = uspc()
        .args(["train", "--env", "toy-1d", "--print-config", "--config"])
        .arg(&good)
        .output()
        .unwrap();
    assert!(out.status.success());
    let cfg: toml::Table = String::from_utf8_lossy(&out.stdout).parse().unwrap();
    assert_eq!(cfg["uspc"]["beta"].as_float(), Some(0.5));
    assert_eq!(cfg["train"]["steps"].as_integer(), Some(123));

    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[uspc]\nlipshitz = 3.0\n").unwrap();
    let out = uspc()
        .args(["train", "--env", "toy-1d", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("lipshitz"), "{err}");

    std::fs::write(&bad, "[td3]\npolicy_delay = 0\n").unwrap();
    let out = uspc()
        .args(["train", "--env", "toy-1d", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("td3.policy_delay"));
}

#[test]
fn unknown_names_are_clear_errors() {
    let out = uspc()
        .args(["train", "--env", "cartpole"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("point-circle"));
    let out = uspc().args(["train", "--algo", "ppo"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("uspc-td3lag"));
}

#[test]
fn serve_refuses_malformed_allowed_hosts_and_documents_the_flags() {
    for bad in ["http://dash.example", "dash.example:8080", "a,,b"] {
        let out = uspc()
            .args(["serve", "--http-allowed-hosts", bad])
            .env_remove("USPC_HTTP_ALLOWED_HOSTS")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{bad} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--http-allowed-hosts"), "{bad}: {err}");
    }
    let out = uspc().args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for needle in ["USPC_HTTP_ALLOWED_HOSTS", "421", "unsafe", "/login"] {
        assert!(help.contains(needle), "{needle} in serve --help");
    }
}
