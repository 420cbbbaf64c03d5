//! `uspc experiment`: a tiny grid end to end through the real service, overrides reaching the
//! runs' resolved configs, a rerun that skips finished runs, and a process killed mid-grid
//! whose rerun finishes the grid with one run per cell.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::*;
use uspc::experiment::{run, CellOutcome, ExperimentSpec, RunnerOptions};
use uspc_store::{RunStatus, Store};

/// A grid of toy-1d runs small enough for the suite: the networks of `SMALL`.
fn spec_text(name: &str, steps: u64, seeds: &str) -> String {
    let small: toml::Table = SMALL.parse().expect("SMALL parses");
    let mut config = small.clone();
    // The experiment's own `steps` sets the budget.
    if let Some(t) = config.get_mut("train").and_then(|t| t.as_table_mut()) {
        t.remove("steps");
    }
    format!(
        "name = \"{name}\"\nenvs = [\"toy-1d\"]\nalgorithms = [\"td3lag\", \"uspc-td3lag\"]\n\
         seeds = {seeds}\nsteps = {steps}\n[config]\n{}\n[overrides.L0]\nuspc = {{ lipschitz = 0.0 }}\n",
        toml::to_string(&config).expect("config as TOML")
            .replace("[train]", "[config.train]")
            .replace("[td3]", "[config.td3]")
            .replace("[uspc]", "[config.uspc]")
    )
}

/// Options for running a grid through `app`'s server with `parallel` cells at a time.
fn runner_options(app: &TestApp, parallel: usize) -> RunnerOptions {
    RunnerOptions {
        url: format!("http://{}", app.server.grpc_addr),
        tls_ca: None,
        token: None,
        parallel,
        log_dir: app.dir.path().join("logs"),
        ray: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tiny_grid_runs_every_cell_and_a_rerun_skips_them() {
    let app = TestApp::spawn().await;
    let spec = ExperimentSpec::parse(&spec_text("tiny", 300, "[0, 1]")).unwrap();
    let opts = runner_options(&app, 2);
    let store = app.server.registry().store().clone();
    let (_tx, cancel) = tokio::sync::watch::channel(false);
    let mut last = None;
    let out = run(
        &spec,
        &store,
        &opts,
        |g| last = Some(g.clone()),
        cancel.clone(),
    )
    .await
    .unwrap();
    assert_eq!(out.cells.len(), 8, "2 algorithms x 2 variants x 2 seeds");
    for (name, o) in &out.cells {
        assert_eq!(o, &CellOutcome::Finished, "{name}");
    }
    let last = last.expect("progress was reported");
    assert_eq!((last.ended, last.cells, last.failed), (8, 8, 0));
    assert_eq!((last.steps_done, last.steps_total), (2400, 2400));

    let e = store.experiment("tiny").await.unwrap();
    let runs = store.experiment_runs(e.id).await.unwrap();
    assert_eq!(runs.len(), 8);
    for r in &runs {
        let name = &r.run.name;
        assert_eq!(r.run.status, RunStatus::Stopped, "{name}");
        assert_eq!(r.run.env_steps, 300, "{name}");
        assert_eq!(r.run.seed, r.cell.seed, "{name}");
        assert_eq!(r.run.algorithm, r.cell.algorithm, "{name}");
        let l = r.run.config["uspc"]["lipschitz"].as_f64().unwrap();
        let base = uspc_core::config::Config::for_env("toy-1d").uspc.lipschitz;
        let want = if r.cell.variant == "L0" { 0.0 } else { base };
        assert_eq!(l, want, "{name}: the override reaches the resolved config");
        assert_eq!(
            r.run.config["uspc"]["ensemble_size"], 3,
            "{name}: [config] applies"
        );
    }

    // Again: nothing to do, nothing new.
    let again = run(&spec, &store, &opts, |_| {}, cancel).await.unwrap();
    for (name, o) in &again.cells {
        assert_eq!(o, &CellOutcome::AlreadyFinished, "{name}");
    }
    assert_eq!(store.list_runs().await.unwrap().len(), 8);

    // One at a time, cells start in grid order (run ids follow the plan).
    let spec = ExperimentSpec::parse(&spec_text("ordered", 100, "[0]")).unwrap();
    let one = RunnerOptions {
        parallel: 1,
        ..opts.clone()
    };
    let (_keep, never) = tokio::sync::watch::channel(false);
    run(&spec, &store, &one, |_| {}, never).await.unwrap();
    let e = store.experiment("ordered").await.unwrap();
    let mut runs = store.experiment_runs(e.id).await.unwrap();
    runs.sort_by_key(|r| r.run.id);
    let started: Vec<String> = runs.iter().map(|r| r.run.name.clone()).collect();
    let planned: Vec<String> = spec
        .plan()
        .unwrap()
        .into_iter()
        .map(|p| p.run_name)
        .collect();
    assert_eq!(started, planned);
    app.shutdown().await;
}

fn experiment_cmd(dir: &Path, file: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_uspc"));
    c.arg("experiment")
        .arg(file)
        .arg("--db")
        .arg(dir.join("uspc.db"))
        .arg("--data-dir")
        .arg(dir.join("data"))
        .args(["--checkpoint-secs", "1", "--quiet"])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_mid_grid_the_rerun_finishes_every_cell_once() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("grid.toml");
    std::fs::write(&file, spec_text("killed", 1500, "[0]")).unwrap();
    // The test's handle migrates the database first, so the two processes never race to.
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let mut child = experiment_cmd(dir.path(), &file).spawn().unwrap();

    // Kill it once some of the grid's runs have finished and some not (bounded: 120 s).
    let mut mid_grid = false;
    for _ in 0..2400 {
        let runs = store.list_runs().await.unwrap();
        let stopped = runs
            .iter()
            .filter(|r| r.status == RunStatus::Stopped)
            .count();
        if (1..4).contains(&stopped) {
            mid_grid = true;
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(mid_grid, "the grid was never caught mid-way");
    child.kill().unwrap();
    child.wait().unwrap();

    let status = experiment_cmd(dir.path(), &file).status().unwrap();
    assert!(status.success(), "the rerun finishes: {status}");
    let e = store.experiment("killed").await.unwrap();
    let runs = store.experiment_runs(e.id).await.unwrap();
    assert_eq!(runs.len(), 4, "one run per cell");
    assert_eq!(
        store.list_runs().await.unwrap().len(),
        4,
        "no cell ran twice"
    );
    for r in &runs {
        assert_eq!(r.run.status, RunStatus::Stopped, "{}", r.run.name);
        assert_eq!(r.run.env_steps, 1500, "{}", r.run.name);
    }
}

#[test]
fn every_shipped_experiment_file_plans() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let plan = ExperimentSpec::parse(&text).and_then(|s| s.plan());
        assert!(plan.is_ok(), "{}: {:?}", path.display(), plan.err());
        n += 1;
    }
    assert!(n >= 3, "the experiments/ files were found");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grid_against_a_server_with_a_token_runs_with_it_and_fails_without() {
    const TOKEN: &str = "experiment-test-token-0123456789abcdef";
    let app = TestApp::spawn_with(|o| o.token = Some(TOKEN.into())).await;
    let store = app.server.registry().store().clone();
    let opts = runner_options(&app, 1);
    let (_tx, cancel) = tokio::sync::watch::channel(false);
    let spec = ExperimentSpec::parse(&spec_text("no-token", 100, "[0]")).unwrap();
    let out = run(&spec, &store, &opts, |_| {}, cancel.clone())
        .await
        .unwrap();
    for (name, o) in &out.cells {
        assert!(
            matches!(o, CellOutcome::Failed(_)),
            "{name} without the token: {o:?}"
        );
    }
    let with = RunnerOptions {
        token: Some(TOKEN.into()),
        ..opts
    };
    let spec = ExperimentSpec::parse(&spec_text("token", 100, "[0]")).unwrap();
    let out = run(&spec, &store, &with, |_| {}, cancel).await.unwrap();
    assert_eq!(out.cells.len(), 4);
    for (name, o) in &out.cells {
        assert_eq!(o, &CellOutcome::Finished, "{name} with the token");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grid_of_on_policy_and_off_policy_algorithms_runs_and_its_report_says_what_it_compares() {
    let app = TestApp::spawn().await;
    let text = format!(
        "name = \"mixed\"\nenvs = [\"toy-1d\"]\n\
         algorithms = [\"cpo\", \"ppo-lag\", \"cppo-pid\", \"td3lag\", \"uspc-cvpo\"]\n\
         seeds = [0]\nsteps = 400\n[config]\n{}\n[config.onpolicy]\n\
         steps_per_epoch = 100\nupdate_iters = 2\nhidden = [16, 16]\n",
        "train = { start_steps = 100, update_after = 100, batch_size = 32, eval_every = 200, \
         eval_episodes = 5 }\ntd3 = { hidden = [32, 32] }\ncvpo = { hidden = [32, 32] }\n\
         uspc = { ssn_hidden = [32, 32], ensemble_size = 3, k_loc = 4, k_glob = 4 }"
    );
    let spec = ExperimentSpec::parse(&text).unwrap();
    let store = app.server.registry().store().clone();
    let (_tx, cancel) = tokio::sync::watch::channel(false);
    let out = run(&spec, &store, &runner_options(&app, 2), |_| {}, cancel)
        .await
        .unwrap();
    for (name, o) in &out.cells {
        assert_eq!(o, &CellOutcome::Finished, "{name}");
    }
    let data = uspc_web::report::load(&store, "mixed", uspc_core::Algorithm::base_of_name)
        .await
        .unwrap();
    for r in &data.runs {
        assert_eq!(r.env_steps, 400, "{}", r.run_name);
    }
    let a = uspc_web::report::analyse(&data);
    assert_eq!(a.groups.len(), 5);
    let pairs: Vec<(String, String)> = (a.comparisons.iter())
        .map(|c| (c.group.label(), c.base.label()))
        .collect();
    assert_eq!(pairs, vec![("cppo-pid".to_string(), "ppo-lag".to_string())]);
    assert_eq!(
        a.uncompared,
        vec!["uspc-cvpo on toy-1d: its base cvpo is not in the experiment".to_string()]
    );
    app.shutdown().await;
}
