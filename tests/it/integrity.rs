//! What start-up refuses rather than serve as whole: a checkpoint's replay file or a run's
//! transition log missing or damaged, and a data directory other than the one the database
//! was written with; and `uspc fsck`, which finds the same offline.

use std::path::{Path, PathBuf};

use uspc_server::proto;
use uspc_store::Store;

use crate::common::*;
use crate::restart::{serve_command, serve_in};

/// A run `name` with `n` transitions and a checkpoint holding them; the server shut down.
async fn checkpointed_run(dir: &Path, name: &str, n: u64) {
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    let server = start(dir).await;
    let mut c = client(&server).await;
    c.create_run(create_req(name, "td3lag", &cfg))
        .await
        .unwrap();
    let batches = (0..n).map(|i| toy_batch(name, "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches).await.unwrap();
    c.checkpoint(proto::RunRef { run: name.into() })
        .await
        .unwrap();
    server.shutdown().await.unwrap();
}

async fn replay_file(dir: &Path, name: &str) -> PathBuf {
    let store = Store::open(dir.join("uspc.db")).await.unwrap();
    let id = store.get_run_by_name(name).await.unwrap().id;
    let ck = store.latest_checkpoint(id).await.unwrap().unwrap();
    dir.join("data").join(ck.meta.replay_path.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_whose_files_are_missing_or_damaged_comes_back_failed_naming_them() {
    type Damage = fn(&Path);
    // Each damages the run's replay file (or, the last, its log) and names what the run's
    // error must say.
    let cases: [(&str, Damage, &str); 4] = [
        (
            "deleted",
            |p| std::fs::remove_file(p).unwrap(),
            "No such file",
        ),
        (
            "one byte flipped",
            |p| {
                let mut bytes = std::fs::read(p).unwrap();
                let at = bytes.len() / 2;
                bytes[at] ^= 0x10;
                std::fs::write(p, bytes).unwrap();
            },
            "damaged",
        ),
        (
            "cut short",
            |p| {
                let bytes = std::fs::read(p).unwrap();
                std::fs::write(p, &bytes[..bytes.len() / 3]).unwrap();
            },
            "damaged",
        ),
        (
            "log directory deleted",
            |p| std::fs::remove_dir_all(p.with_file_name("wal")).unwrap(),
            "the log directory is gone",
        ),
    ];
    let mut failures = Vec::new();
    for (case, damage, why) in cases {
        let dir = tempfile::tempdir().unwrap();
        checkpointed_run(dir.path(), "r", 30).await;
        let file = replay_file(dir.path(), "r").await;
        damage(&file);
        let server = start(dir.path()).await;
        let mut c = client(&server).await;
        let run = get_run(&mut c, "r").await;
        let name = match case {
            "log directory deleted" => "wal".to_string(),
            _ => file.file_name().unwrap().to_string_lossy().to_string(),
        };
        if run.status != proto::RunStatus::Failed as i32 || run.loaded {
            failures.push(format!("{case}: served as {run:?}"));
        } else if !run.error.contains(&name) || !run.error.contains(why) {
            failures.push(format!("{case}: {:?} lacks {name} or {why:?}", run.error));
        }
        let e = send_all(&mut c, vec![toy_batch("r", "w", 99, 0.5, 0.1)])
            .await
            .unwrap_err();
        if e.code() != tonic::Code::FailedPrecondition {
            failures.push(format!("{case}: a batch got {e:?}"));
        }
        server.shutdown().await.unwrap();
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_relative_data_dir_is_resolved_once_and_another_one_is_refused() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let db = a.path().join("uspc.db");
    let rel = Path::new("uspc-data");
    let flags = ["--checkpoint-every", "0", "--checkpoint-secs", "0"];
    let first = serve_in(a.path(), &db, rel, &flags);
    let mut c = uspc::worker::connect(&first.url, None).await.unwrap();
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    c.create_run(create_req("d", "td3lag", &cfg)).await.unwrap();
    let batches = (0..50).map(|i| toy_batch("d", "w", i, 0.5, 0.1)).collect();
    send_all(&mut c, batches).await.unwrap();
    c.checkpoint(proto::RunRef { run: "d".into() })
        .await
        .unwrap();
    drop(first); // kill -9

    // The same relative name from another working directory is another directory.
    let out = serve_command(b.path(), &db, rel, &flags).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started on another data dir");
    let recorded = std::fs::canonicalize(a.path().join(rel)).unwrap();
    assert!(
        stderr.contains(&recorded.display().to_string()) && stderr.contains("--data-dir"),
        "{stderr}"
    );

    // From where it was started, everything acknowledged is back.
    let again = serve_in(a.path(), &db, rel, &flags);
    let mut c = uspc::worker::connect(&again.url, None).await.unwrap();
    let run = get_run(&mut c, "d").await;
    assert_eq!(run.status, proto::RunStatus::Running as i32, "{run:?}");
    assert_eq!((run.env_steps, run.replay_size), (50, 50));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fsck_names_what_is_missing_or_damaged_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    checkpointed_run(dir.path(), "good", 20).await;
    checkpointed_run(dir.path(), "bad", 20).await;
    let fsck = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_uspc"))
            .args(["fsck", "--db"])
            .arg(dir.path().join("uspc.db"))
            .output()
            .unwrap()
    };
    let out = fsck();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{text}");
    assert!(text.contains("2 whole, 0 damaged"), "{text}");

    let file = replay_file(dir.path(), "bad").await;
    let mut bytes = std::fs::read(&file).unwrap();
    bytes[100] ^= 1;
    std::fs::write(&file, &bytes).unwrap();
    let log = dir.path().join("data").join("run-1").join("wal");
    std::fs::remove_dir_all(&log).unwrap();
    let out = fsck();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(!out.status.success(), "{text}");
    let name = file.file_name().unwrap().to_string_lossy().to_string();
    for want in [
        "run 1 \"good\" (running): DAMAGED",
        "the log directory is gone",
        "run 2 \"bad\" (running): DAMAGED",
        name.as_str(),
        "0 whole, 2 damaged",
    ] {
        assert!(text.contains(want), "{want:?} not in {text}");
    }
    assert_eq!(std::fs::read(&file).unwrap(), bytes, "nothing repaired");
    assert!(!log.exists(), "nothing recreated");
}
