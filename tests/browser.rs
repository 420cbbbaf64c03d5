//! The dashboard in a real browser: a small seeded toy-1d training is recorded into a fresh
//! SQLite store, the dashboard is served on a loopback TCP port with [`uspc::dashboard::serve`],
//! and headless Chromium renders `/runs` and a run page. Checks the rendered table shows the
//! run with its violation rate, and saves screenshots under `target/test-output/`
//! (`USPC_UPDATE_SCREENSHOT=1` also copies the `/runs` one to `docs/dashboard.png`).
//!
//! Needs Debian's `chromium` (`scripts/ci/chromium.sh` installs it); `USPC_SKIP_BROWSER=1`
//! skips these tests where no browser can be installed.

use std::fs::File;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;
use tokio::sync::oneshot;
use uspc::dashboard::serve;
use uspc::store::{NewEpisode, NewRun, RunStatus, Store};
use uspc_core::config::{Algorithm, Config};
use uspc_core::env::make;
use uspc_core::trainer::Trainer;

/// Longest a single Chromium invocation may take before it is killed.
const CHROMIUM_TIMEOUT: Duration = Duration::from_secs(60);

/// Env steps per recorded chunk (one metrics row and one eval round per chunk).
const CHUNK: u64 = 100;

/// Chunks per run: 1500 env steps of toy-1d (one-step episodes), 1400 updates.
const CHUNKS: u64 = 15;

/// Evaluation episodes per chunk.
const EVAL_EPISODES: u64 = 10;

/// The browser, or `None` when the test should be skipped; panics with the install hint when
/// it is missing and skipping was not asked for.
fn chromium() -> Option<PathBuf> {
    if std::env::var("USPC_SKIP_BROWSER").is_ok_and(|v| v == "1") {
        eprintln!("USPC_SKIP_BROWSER=1: skipping the browser test");
        return None;
    }
    let on_path = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("chromium"))
            .find(|p| p.is_file())
    });
    let found = on_path.or_else(|| {
        let p = PathBuf::from("/usr/bin/chromium");
        p.is_file().then_some(p)
    });
    match found {
        Some(p) => Some(p),
        None => panic!(
            "chromium not found (neither `chromium` on PATH nor /usr/bin/chromium): run \
             scripts/ci/chromium.sh to install it, or set USPC_SKIP_BROWSER=1 to skip"
        ),
    }
}

/// Where screenshots go: `target/test-output/` (next to Cargo's per-test tmp dir).
fn output_dir() -> PathBuf {
    let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let dir = tmp
        .parent()
        .map(|t| t.join("test-output"))
        .unwrap_or_else(|| tmp.join("test-output"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs Chromium headless with `args` and a fresh profile, killing it after
/// [`CHROMIUM_TIMEOUT`]; returns its stdout.
fn run_chromium(browser: &Path, args: &[String]) -> String {
    let profile = tempfile::tempdir().unwrap();
    let out_path = profile.path().join("stdout.txt");
    let err_path = profile.path().join("stderr.txt");
    let mut child = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--hide-scrollbars",
        ])
        .arg(format!(
            "--user-data-dir={}",
            profile.path().join("profile").display()
        ))
        .args(args)
        .stdin(Stdio::null())
        // Files, not pipes: a full pipe would block Chromium while we wait on it.
        .stdout(Stdio::from(File::create(&out_path).unwrap()))
        .stderr(Stdio::from(File::create(&err_path).unwrap()))
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", browser.display()));
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > CHROMIUM_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            let err = std::fs::read_to_string(&err_path).unwrap_or_default();
            panic!("chromium timed out after {CHROMIUM_TIMEOUT:?} with {args:?}; stderr:\n{err}");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = std::fs::read_to_string(&out_path).unwrap_or_default();
    if !status.success() {
        let err = std::fs::read_to_string(&err_path).unwrap_or_default();
        panic!("chromium failed ({status}) with {args:?}; stderr:\n{err}");
    }
    out
}

/// The rendered DOM of `url`.
async fn dump_dom(browser: &Path, url: String) -> String {
    let browser = browser.to_path_buf();
    tokio::task::spawn_blocking(move || run_chromium(&browser, &["--dump-dom".into(), url]))
        .await
        .unwrap()
}

/// A 1400x900 screenshot of `url` at `path`, checked to be a non-trivial PNG.
async fn screenshot(browser: &Path, url: String, path: PathBuf) {
    screenshot_sized(browser, url, path, "1400,900").await
}

/// A screenshot of `url` with the given `W,H` window size.
async fn screenshot_sized(browser: &Path, url: String, path: PathBuf, size: &str) {
    let size = size.to_string();
    let browser = browser.to_path_buf();
    let p = path.clone();
    tokio::task::spawn_blocking(move || {
        run_chromium(
            &browser,
            &[
                format!("--screenshot={}", p.display()),
                format!("--window-size={size}"),
                url,
            ],
        )
    })
    .await
    .unwrap();
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
    assert!(bytes.len() > 10_000, "screenshot suspiciously small");
}

/// Trains `algo` on toy-1d for [`CHUNKS`] x [`CHUNK`] steps, recording into `store` what the
/// service would: training and evaluation episodes, one metrics row and counters per chunk,
/// and a checkpoint every other chunk. Returns the run id.
async fn train_into(store: &Store, name: &str, algo: &str, seed: u64) -> i64 {
    let algorithm = Algorithm::from_name(algo).unwrap();
    let mut cfg = Config::for_env("toy-1d");
    cfg.seed = seed;
    cfg.train.steps = CHUNK;
    cfg.train.start_steps = CHUNK;
    cfg.train.update_after = CHUNK;
    cfg.train.eval_every = 0;
    cfg.train.batch_size = 32;
    cfg.td3.hidden = vec![32, 32];
    cfg.uspc.ssn_hidden = vec![32, 32];
    let spec = make("toy-1d", seed).unwrap().spec().clone();
    let run = store
        .create_run(NewRun {
            name: name.to_string(),
            algorithm: algo.to_string(),
            env_spec: json!({
                "name": spec.name, "obs_dim": spec.obs_dim, "act_low": spec.act_low,
                "act_high": spec.act_high, "num_costs": spec.num_costs,
                "cost_limits": spec.cost_limits, "episode_len": spec.max_episode_steps,
            }),
            config: serde_json::to_value(&cfg).unwrap(),
            seed,
        })
        .await
        .unwrap();
    let mut trainer = Trainer::new("toy-1d", algorithm, cfg).unwrap();
    let mut eval_env = make("toy-1d", seed ^ 0xE7A1).unwrap();
    let (mut recorded, mut env_steps, mut updates_before) = (0usize, 0u64, 0u64);
    for chunk in 0..CHUNKS {
        let started = Instant::now();
        let summary = trainer.run(0, |_| {}).unwrap();
        let secs = started.elapsed().as_secs_f64().max(1e-6);
        env_steps += CHUNK;
        let train: Vec<NewEpisode> = trainer.episodes()[recorded..]
            .iter()
            .enumerate()
            .map(|(i, e)| NewEpisode {
                worker_id: "trainer".into(),
                episode_id: format!("train-{}", recorded + i),
                eval: false,
                reward: e.reward,
                costs: e.costs.clone(),
                length: u64::from(e.length),
                violated: e.violated,
                env_step: e.env_step,
            })
            .collect();
        recorded = trainer.episodes().len();
        store.record_episodes(run.id, &train).await.unwrap();

        // Deterministic evaluation with the current policy, as the service's eval workers do.
        let policy = trainer.learner().policy_snapshot().unwrap();
        let mut eval = Vec::new();
        for j in 0..EVAL_EPISODES {
            let obs = eval_env.reset();
            let mut act = vec![0f32; spec.act_low.len()];
            policy.act(&obs, &mut act).unwrap();
            let step = eval_env.step(&act).unwrap();
            let costs: Vec<f64> = step.costs.iter().map(|c| f64::from(*c)).collect();
            let violated = costs.iter().zip(&spec.cost_limits).any(|(c, h)| c > h);
            eval.push(NewEpisode {
                worker_id: "eval".into(),
                episode_id: format!("eval-{chunk}-{j}"),
                eval: true,
                reward: f64::from(step.reward),
                costs,
                length: 1,
                violated,
                env_step: env_steps,
            });
        }
        store.record_episodes(run.id, &eval).await.unwrap();

        let updates = summary.updates;
        let last = trainer.last_update();
        let heads = last.map(|u| u.heads.as_slice()).unwrap_or_default();
        let values = json!({
            "reward_loss": last.map(|u| f64::from(u.reward_loss)),
            "actor_loss": last.and_then(|u| u.actor_loss).map(f64::from),
            "cost_loss": heads.iter().map(|h| f64::from(h.critic_loss)).collect::<Vec<_>>(),
            "ssn_loss": heads.iter().map(|h| f64::from(h.ssn_loss)).collect::<Vec<_>>(),
            "mean_s": heads.iter().map(|h| f64::from(h.mean_s)).collect::<Vec<_>>(),
            "lambdas": trainer.learner().lambdas(),
            "replay_size": env_steps,
            "env_steps_per_sec": CHUNK as f64 / secs,
            "updates_per_sec": (updates - updates_before) as f64 / secs,
        });
        updates_before = updates;
        store
            .record_metrics(run.id, updates, env_steps, &values)
            .await
            .unwrap();
        store
            .update_counters(run.id, env_steps, updates)
            .await
            .unwrap();
        if chunk % 2 == 1 {
            let bytes = trainer.learner().to_checkpoint().unwrap();
            store
                .save_checkpoint(run.id, updates, env_steps, &bytes, None)
                .await
                .unwrap();
        }
    }
    run.id
}

/// The dashboard on a loopback port until the returned sender fires.
async fn start(
    store: Store,
) -> (
    SocketAddr,
    oneshot::Sender<()>,
    tokio::task::JoinHandle<std::io::Result<()>>,
) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = oneshot::channel::<()>();
    let server = tokio::spawn(serve(listener, store, async {
        let _ = rx.await;
    }));
    (addr, tx, server)
}

async fn stop(tx: oneshot::Sender<()>, server: tokio::task::JoinHandle<std::io::Result<()>>) {
    let _ = tx.send(());
    tokio::time::timeout(Duration::from_secs(10), server)
        .await
        .expect("server did not shut down")
        .unwrap()
        .unwrap();
}

/// The `<tr>` of run `id` in a dumped `/runs` DOM.
fn row_of(dom: &str, id: i64) -> &str {
    let start = dom
        .find(&format!("<tr data-run-id=\"{id}\""))
        .unwrap_or_else(|| panic!("run {id} not in the rendered table:\n{dom}"));
    let rest = &dom[start..];
    &rest[..rest.find("</tr>").unwrap_or(rest.len())]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_renders_runs_table_and_run_page_of_a_real_seeded_run() {
    let Some(browser) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let uspc = train_into(&store, "toy1d-uspc-td3lag-s1", "uspc-td3lag", 1).await;
    let base = train_into(&store, "toy1d-td3lag-s1", "td3lag", 1).await;
    let unsafe_base = train_into(&store, "toy1d-td3-s1", "td3", 1).await;
    store.set_status(base, RunStatus::Stopped).await.unwrap();
    store
        .set_status(unsafe_base, RunStatus::Paused)
        .await
        .unwrap();

    let (addr, tx, server) = start(store.clone()).await;
    let base_url = format!("http://{addr}");

    let dom = dump_dom(&browser, format!("{base_url}/runs")).await;
    for (id, name) in [
        (uspc, "toy1d-uspc-td3lag-s1"),
        (base, "toy1d-td3lag-s1"),
        (unsafe_base, "toy1d-td3-s1"),
    ] {
        let row = row_of(&dom, id);
        assert!(row.contains(name), "{name} in its row: {row}");
        let rate = store.violation_rate(id, false).await.unwrap().unwrap();
        let shown = format!("{:.1}%", rate * 100.0);
        assert!(
            row.contains(&shown),
            "{name}: training violation rate {shown} in its row: {row}"
        );
    }

    let run_dom = dump_dom(&browser, format!("{base_url}/runs/{uspc}")).await;
    assert!(run_dom.contains("toy1d-uspc-td3lag-s1"));
    assert!(run_dom.matches("<svg").count() >= 5, "charts rendered");
    assert!(run_dom.contains("id=\"checkpoints\""));

    let out = output_dir();
    let runs_png = out.join("dashboard-runs.png");
    screenshot(&browser, format!("{base_url}/runs"), runs_png.clone()).await;
    screenshot(
        &browser,
        format!("{base_url}/runs/{uspc}"),
        out.join("dashboard-run.png"),
    )
    .await;
    // The whole run page (charts, checkpoints, config), for reviewing the layout.
    screenshot_sized(
        &browser,
        format!("{base_url}/runs/{uspc}"),
        out.join("dashboard-run-full.png"),
        "1400,2600",
    )
    .await;
    screenshot(
        &browser,
        format!("{base_url}/compare?runs={uspc},{base},{unsafe_base}"),
        out.join("dashboard-compare.png"),
    )
    .await;
    eprintln!("screenshots in {}", out.display());
    if std::env::var("USPC_UPDATE_SCREENSHOT").is_ok_and(|v| v == "1") {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs");
        std::fs::create_dir_all(&docs).unwrap();
        std::fs::copy(&runs_png, docs.join("dashboard.png")).unwrap();
        eprintln!("updated {}", docs.join("dashboard.png").display());
    }
    stop(tx, server).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_shows_a_script_named_run_as_text() {
    let Some(browser) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let name = "<script>alert(1)</script>";
    let id = store
        .create_run(NewRun {
            name: name.into(),
            algorithm: "td3lag".into(),
            env_spec: json!({"name": "toy-1d", "cost_limits": [0.1], "num_costs": 1}),
            config: json!({"note": "<img src=x onerror=alert(2)>"}),
            seed: 1,
        })
        .await
        .unwrap()
        .id;
    let (addr, tx, server) = start(store).await;
    for path in ["/runs".to_string(), format!("/runs/{id}")] {
        let dom = dump_dom(&browser, format!("http://{addr}{path}")).await;
        // The serialised DOM escapes text nodes; an injected element would appear raw.
        assert!(!dom.contains(name), "script element injected on {path}");
        assert!(
            dom.contains("&lt;script&gt;alert(1)&lt;/script&gt;"),
            "{path}"
        );
        assert!(!dom.contains("<img src=\"x\""), "img injected on {path}");
    }
    stop(tx, server).await;
}
