//! The `uspc` binary, run as a user would.

use std::process::Command;

use crate::restart::serve;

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
fn train_runs_every_on_policy_algorithm_through_the_service() {
    for algo in ["ppo", "ppo-lag", "cppo-pid", "cpo"] {
        let dir = tempfile::tempdir().unwrap();
        let summary = dir.path().join("summary.json");
        let out = uspc()
            .args([
                "train", "--env", "toy-1d", "--algo", algo, "--steps", "600", "--quiet",
            ])
            .arg("--summary-json")
            .arg(&summary)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{algo}: {err}");
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
        assert_eq!(s["algorithm"], algo);
        assert_eq!(s["env_steps"], 600, "{algo}");
        // toy-1d's epochs are 200 transitions: at most 3 versions, at least one.
        let updates = s["updates"].as_u64().unwrap();
        assert!((1..=3).contains(&updates), "{algo}: {updates} updates");
    }
}

#[test]
fn unknown_names_are_clear_errors() {
    let out = uspc()
        .args(["train", "--env", "cartpole"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("point-circle"));
    let out = uspc().args(["train", "--algo", "sac"]).output().unwrap();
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

#[test]
fn bench_learn_trains_each_cell_through_the_service_and_compares_uspc_with_its_base() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("learn.json");
    let out = uspc()
        .args([
            "bench",
            "--learn",
            "--learn-steps",
            "700",
            "--learn-envs",
            "toy-1d",
        ])
        .args(["--learn-algos", "td3lag,uspc-td3lag", "--learn-seeds", "3"])
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = r["rows"].as_array().unwrap();
    let algos: Vec<_> = rows
        .iter()
        .map(|r| r["algorithm"].as_str().unwrap())
        .collect();
    assert_eq!(algos, ["td3lag", "uspc-td3lag"]);
    for row in rows {
        assert_eq!(row["seed"], 3, "{row}");
        assert_eq!(row["env_steps"], 700, "{row}");
        assert_eq!(
            row["updates"], 201,
            "updates from step 500 on, one per step: {row}"
        );
        let (steps, secs) = (
            row["env_steps"].as_f64().unwrap(),
            row["seconds"].as_f64().unwrap(),
        );
        let sps = row["env_steps_per_sec"].as_f64().unwrap();
        assert!((sps - steps / secs).abs() < 1e-6 * sps, "{row}");
    }
    let (base, ours) = (&rows[0], &rows[1]);
    assert!(base["ratio_to_base"].is_null() && base["safe_anchor_share"].is_null());
    let ratio = ours["ratio_to_base"].as_f64().unwrap();
    let want =
        ours["env_steps_per_sec"].as_f64().unwrap() / base["env_steps_per_sec"].as_f64().unwrap();
    assert!((ratio - want).abs() < 1e-9 * want, "{ratio} vs {want}");
    let share = ours["safe_anchor_share"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{share}");
    // toy-1d has one action dimension, so every clamped anchor is a corner twin candidate.
    let twins = ours["duplicate_anchor_share"].as_f64().unwrap();
    assert!((0.0..1.0).contains(&twins), "{twins}");
    assert!(base["duplicate_anchor_share"].is_null());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("vs base") && stdout.contains("uspc-td3lag"),
        "{stdout}"
    );

    let bad = uspc()
        .args(["bench", "--learn", "--learn-envs", "cartpole"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("point-circle"));
}

/// A token under 16 bytes stops `uspc serve` before it binds or creates anything, by flag or
/// environment, with a message naming the way out; `--allow-short-token` lets it start, and
/// the short token then works.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_refuses_a_short_token_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("uspc.db");
    let serve_cmd = || {
        let mut c = uspc();
        c.args(["serve", "--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0"])
            .arg("--db")
            .arg(&db)
            .arg("--data-dir")
            .arg(dir.path().join("data"))
            .env_remove("USPC_TOKEN")
            .env_remove("USPC_ALLOW_SHORT_TOKEN");
        c
    };
    let by_flag = serve_cmd().args(["--token", "short"]).output().unwrap();
    let by_env = serve_cmd().env("USPC_TOKEN", "short").output().unwrap();
    let fifteen = serve_cmd()
        .args(["--token", "fifteen-bytes!!"])
        .output()
        .unwrap();
    for (name, out) in [
        ("--token", by_flag),
        ("USPC_TOKEN", by_env),
        ("15 bytes", fifteen),
    ] {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}: it started");
        for needle in ["at least 16", "--allow-short-token"] {
            assert!(err.contains(needle), "{name}: {needle} in {err}");
        }
    }
    assert!(!db.exists(), "refused before the database was created");

    let help = uspc().args(["serve", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    for needle in ["--allow-short-token", "USPC_ALLOW_SHORT_TOKEN", "16 bytes"] {
        assert!(help.contains(needle), "{needle} in serve --help");
    }

    let server = serve(dir.path(), &["--token", "short", "--allow-short-token"]);
    let mut c = uspc::worker::connect(&server.url, Some("short"))
        .await
        .unwrap();
    c.list_runs(uspc_server::proto::ListRunsRequest::default())
        .await
        .expect("the short token is accepted once allowed");
    drop(server);
    let exact = serve(dir.path(), &["--token", "sixteen-bytes!!!"]);
    let mut c = uspc::worker::connect(&exact.url, Some("sixteen-bytes!!!"))
        .await
        .unwrap();
    c.list_runs(uspc_server::proto::ListRunsRequest::default())
        .await
        .expect("16 bytes need no flag");
}
