//! The README's quick start works as written: its main-job command runs (with this build's
//! `uspc` in place of `cargo run --release --`) and writes the summary it promises, and its
//! test command is the one CI runs.

use std::path::Path;
use std::process::Command;

/// The shell code blocks of the README's "Quick start" section, in order.
fn quick_start_blocks() -> Vec<String> {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .expect("README.md");
    let section = readme
        .split("\n## ")
        .find(|s| s.starts_with("Quick start"))
        .expect("a Quick start section");
    section
        .split("```sh\n")
        .skip(1)
        .filter_map(|b| b.split("\n```").next())
        .map(|b| b.trim().to_string())
        .collect()
}

#[test]
fn the_quick_start_test_command_is_what_ci_runs() {
    let blocks = quick_start_blocks();
    assert_eq!(blocks.len(), 2, "a main job and a test command: {blocks:?}");
    assert_eq!(blocks[1], "./scripts/test.sh");
    let ci = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(".ci/run"))
        .expect(".ci/run");
    assert!(
        ci.lines().any(|l| l.trim() == "exec ./scripts/test.sh"),
        ".ci/run runs the README's test command: {ci}"
    );
}

#[test]
fn the_quick_start_main_job_trains_and_writes_its_summary() {
    let blocks = quick_start_blocks();
    let args = blocks[0]
        .strip_prefix("cargo run --release -- ")
        .unwrap_or_else(|| panic!("the main job is a cargo run of uspc: {}", blocks[0]));
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_uspc"))
        .args(args.split_whitespace())
        .current_dir(dir.path())
        .output()
        .expect("run uspc");
    assert!(
        out.status.success(),
        "{args}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    assert_eq!(summary["algorithm"], "uspc-td3lag");
    assert_eq!(summary["env"], "toy-1d");
    assert_eq!(summary["env_steps"], 4000, "the task's default budget");
    assert!(summary["eval"]["episodes"].as_u64() > Some(0), "{summary}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("uspc-td3lag on toy-1d"));
}
