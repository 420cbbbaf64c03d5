//! `uspc serve` as a child process: killed abruptly mid-run and restarted on the same database,
//! and shut down gracefully by SIGTERM.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::common::*;
use uspc::worker;
use uspc_server::proto;
use uspc_store::Store;

pub struct Serve {
    pub child: Child,
    pub url: String,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `uspc serve` on ports the OS picks and reads the bound address it prints.
pub fn serve(dir: &Path, extra: &[&str]) -> Serve {
    serve_in(dir, &dir.join("uspc.db"), &dir.join("data"), extra)
}

/// `uspc serve` started in working directory `cwd` (`data` may be relative to it).
pub fn serve_in(cwd: &Path, db: &Path, data: &Path, extra: &[&str]) -> Serve {
    let mut child = serve_command(cwd, db, data, extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("uspc serve starts");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).expect("banner");
    let addr = line
        .split_whitespace()
        .skip_while(|w| *w != "gRPC")
        .nth(2)
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Serve {
        child,
        url: format!("http://{addr}"),
    }
}

/// The `uspc serve` command line of [`serve_in`].
pub fn serve_command(cwd: &Path, db: &Path, data: &Path, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_uspc"));
    cmd.current_dir(cwd)
        .arg("serve")
        .args(["--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0"])
        .arg("--db")
        .arg(db)
        .arg("--data-dir")
        .arg(data)
        .args(extra);
    cmd
}

fn sigterm(child: &Child) {
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_resumes_its_runs_from_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let first = serve(dir.path(), &["--checkpoint-every", "50"]);
    let mut c = worker::connect(&first.url, None).await.unwrap();
    c.create_run(create_req("k", "uspc-td3lag", &cfg))
        .await
        .unwrap();
    let batches: Vec<_> = (0..300)
        .map(|i| toy_batch("k", "w1", i, (i % 10) as f32 / 10.0, 0.1))
        .collect();
    send_all(&mut c, batches).await.unwrap();
    let ck = c
        .checkpoint(proto::RunRef { run: "k".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ck.env_step, 300);
    assert!(ck.update_step > 0, "the learner had started");
    let before = get_run(&mut c, "k").await;
    assert_eq!(before.episodes, 300);

    // Kill -9: no shutdown path runs.
    let mut first = first;
    first.child.kill().unwrap();
    first.child.wait().unwrap();

    let second = serve(dir.path(), &["--checkpoint-every", "50"]);
    let mut c = worker::connect(&second.url, None).await.unwrap();
    let after = get_run(&mut c, "k").await;
    assert!(after.loaded, "resumed on start-up");
    assert_eq!(after.status, proto::RunStatus::Running as i32);
    assert!(
        after.env_steps >= 300,
        "step counter continues: {}",
        after.env_steps
    );
    assert!(
        after.updates >= ck.update_step,
        "{} < {}",
        after.updates,
        ck.update_step
    );
    assert_eq!(
        after.episodes, 300,
        "episode count neither lost nor doubled"
    );
    assert!(
        after.replay_size >= 300,
        "the buffer came back with the checkpoint"
    );

    // A worker re-sending episodes it is unsure about does not double-count them, and new
    // ones count on from the restored numbers.
    let resend: Vec<_> = (290..310)
        .map(|i| toy_batch("k", "w1", i, 0.5, 0.1))
        .collect();
    send_all(&mut c, resend).await.unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let row = store.get_run_by_name("k").await.unwrap();
    assert_eq!(
        row.episodes, 310,
        "10 re-sent episodes skipped, 10 new ones counted"
    );
    let resumed = wait_run(&mut c, "k", |r| r.updates > after.updates).await;
    assert!(resumed.env_steps >= 320);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_checkpoints_every_run_and_exits_zero() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let mut s = serve(
        dir.path(),
        &["--checkpoint-every", "0", "--checkpoint-secs", "0"],
    );
    let mut c = worker::connect(&s.url, None).await.unwrap();
    c.create_run(create_req("g", "td3lag", &cfg)).await.unwrap();
    let batches: Vec<_> = (0..150).map(|i| toy_batch("g", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches).await.unwrap();
    // An open stream must not hold the shutdown up.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut open = c
        .stream_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(toy_batch("g", "w", 1000, 0.5, 0.1)).await.unwrap();
    open.message().await.unwrap().unwrap();

    sigterm(&s.child);
    let mut status = None;
    for _ in 0..600 {
        if let Some(st) = s.child.try_wait().unwrap() {
            status = Some(st);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let status = status.expect("exits within 30 s");
    assert!(status.success(), "{status:?}");
    let e = open.message().await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unavailable, "{}", e.message());

    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let row = store.get_run_by_name("g").await.unwrap();
    let ck = store
        .latest_checkpoint(row.id)
        .await
        .unwrap()
        .expect("checkpoint at shutdown");
    assert_eq!(ck.meta.env_step, 151);
    assert_eq!(row.episodes, 151, "every episode was flushed");
    assert_eq!(row.status.as_str(), "running", "resumed by the next start");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_binary_trains_a_run_on_the_server_binary() {
    let dir = tempfile::tempdir().unwrap();
    let s = serve(dir.path(), &[]);
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, SMALL).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_uspc"))
        .args([
            "worker",
            "--env",
            "toy-1d",
            "--run",
            "cli",
            "--num-envs",
            "4",
        ])
        .args(["--algo", "uspc-td3lag", "--seed", "2", "--server", &s.url])
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("uspc worker runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("worker done: 600 steps"), "{stdout}");
    let mut c = worker::connect(&s.url, None).await.unwrap();
    let run = wait_run(&mut c, "cli", |r| {
        r.status == proto::RunStatus::Stopped as i32
    })
    .await;
    assert_eq!(run.env_steps, 600);
    assert_eq!(run.updates, 501);
    assert!(
        run.eval_episodes >= 10,
        "evaluation rounds ran: {}",
        run.eval_episodes
    );

    // After a restart the finished run is not resumed, but its final policy and critics still
    // answer queries (loaded on first use).
    let mut s = s;
    sigterm(&s.child);
    assert!(s.child.wait().unwrap().success());
    let s2 = serve(dir.path(), &[]);
    let mut c = worker::connect(&s2.url, None).await.unwrap();
    assert!(!get_run(&mut c, "cli").await.loaded);
    let a = c
        .act(proto::ActRequest {
            run: "cli".into(),
            obs: vec![0.3, 0.9],
            explore: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.model_version, 501);
    let sc = c
        .score_action(proto::ScoreRequest {
            run: "cli".into(),
            obs: vec![0.3],
            actions: vec![0.0, 0.5],
            actions_per_obs: 2,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sc.safe.len(), 2);
    let after = get_run(&mut c, "cli").await;
    assert!(after.loaded);
    assert_eq!(after.status, proto::RunStatus::Stopped as i32);
    assert_eq!(after.episodes, 600);
    let e = send_all(&mut c, vec![toy_batch("cli", "w", 1, 0.5, 0.1)])
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
}
