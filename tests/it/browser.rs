//! The dashboard in a real browser: the real server (gRPC and dashboard on loopback ports, a
//! fresh SQLite file) trains small seeded toy-1d runs fed by loopback workers, and headless
//! Chromium renders `/runs` and a run page. Checks the rendered table shows the
//! run with its violation rate, that a trained point-goal run's replay view opened at
//! `#step=K` has its marker and readout at step K once its script ran, that an uploaded H.264
//! episode video is decoded on its view page, and saves screenshots
//! under `target/test-output/`
//! (`USPC_UPDATE_SCREENSHOT=1` also copies the `/runs` one to `docs/dashboard.png`).
//!
//! Needs Debian's `chromium` (`scripts/ci/chromium.sh` installs it); `USPC_SKIP_BROWSER=1`
//! skips these tests where no browser can be installed.

use std::fs::File;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tokio::sync::watch;
use uspc::worker::{self, WorkerOptions};
use uspc_server::proto;
use uspc_server::server::{RunningServer, ServeOptions};
use uspc_server::service::learner_thread::CheckpointPolicy;

/// Longest a single Chromium invocation may take before it is killed.
const CHROMIUM_TIMEOUT: Duration = Duration::from_secs(60);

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

/// Small seeded runs: 1500 toy-1d steps (one-step episodes), evaluation every 500.
const RUN_CONFIG: &str = "[train]
steps = 1500
start_steps = 300
update_after = 300
batch_size = 32
eval_every = 500
eval_episodes = 20
[td3]
hidden = [32, 32]
[uspc]
ssn_hidden = [32, 32]
";

/// The real server (gRPC and dashboard on loopback ports, a fresh SQLite file).
async fn start_server(dir: &Path) -> RunningServer {
    let mut opts = ServeOptions::local(dir.join("uspc.db"), dir.join("data"));
    opts.http = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
    opts.checkpoints = CheckpointPolicy {
        every_updates: 300,
        every: Duration::ZERO,
    };
    uspc_server::server::start(opts).await.unwrap()
}

/// Trains `algo` through the service with a loopback worker until the run's budget, as
/// `uspc worker` would. Returns the run id.
async fn train(server: &RunningServer, name: &str, algo: &str, seed: u64) -> i64 {
    let (_cancel_tx, cancel) = watch::channel(false);
    worker::run_worker(
        WorkerOptions {
            server: format!("http://{}", server.grpc_addr),
            run: name.into(),
            env: "toy-1d".into(),
            algorithm: algo.into(),
            config_toml: RUN_CONFIG.into(),
            preset: String::new(),
            seed,
            num_envs: 4,
            steps: None,
            worker_id: format!("browser-{name}"),
            worker_index: 0,
            evaluate: true,
            token: None,
            tls_ca: None,
            shield: Default::default(),
        },
        cancel,
    )
    .await
    .unwrap();
    server
        .registry()
        .store()
        .get_run_by_name(name)
        .await
        .unwrap()
        .id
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
    let server = start_server(dir.path()).await;
    let uspc = train(&server, "toy1d-uspc-td3lag-s1", "uspc-td3lag", 1).await;
    let base = train(&server, "toy1d-td3lag-s1", "td3lag", 1).await;
    // A third run left paused mid-way, so the table shows more than one status.
    let mut client = worker::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .unwrap();
    let unsafe_base = {
        let (_cancel_tx, cancel) = watch::channel(false);
        let opts = WorkerOptions {
            server: format!("http://{}", server.grpc_addr),
            run: "toy1d-td3-s1".into(),
            env: "toy-1d".into(),
            algorithm: "td3".into(),
            config_toml: RUN_CONFIG.into(),
            preset: String::new(),
            seed: 1,
            num_envs: 4,
            steps: Some(800),
            worker_id: "browser-td3".into(),
            worker_index: 0,
            evaluate: true,
            token: None,
            tls_ca: None,
            shield: Default::default(),
        };
        worker::run_worker(opts, cancel).await.unwrap();
        client
            .pause_run(proto::RunRef {
                run: "toy1d-td3-s1".into(),
            })
            .await
            .unwrap();
        server
            .registry()
            .store()
            .get_run_by_name("toy1d-td3-s1")
            .await
            .unwrap()
            .id
    };
    let store = server.registry().store().clone();
    let base_url = format!("http://{}", server.http_addr.unwrap());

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
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_shows_a_script_named_run_as_text() {
    let Some(browser) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let name = "<script>alert(1)</script>";
    let mut client = worker::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .unwrap();
    // Created through the public API, as an attacker could: the name and the environment's
    // free-text name are shown on the pages.
    let env = uspc_core::env::make("toy-1d", 0).unwrap();
    let mut spec = worker::env_spec(env.as_ref());
    spec.name = "<img src=x onerror=alert(2)>".into();
    let id = client
        .create_run(proto::CreateRunRequest {
            name: name.into(),
            algorithm: "td3lag".into(),
            env: Some(spec),
            config_toml: RUN_CONFIG.into(),
            seed: Some(1),
            get_if_exists: false,
            preset: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .id;
    let addr = server.http_addr.unwrap();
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
    server.shutdown().await.unwrap();
}

/// A point-goal run short enough for a test: one evaluation round (the final one, at 150
/// steps) of 3 episodes, whose costliest and median episodes the worker uploads.
const POINT_GOAL_CONFIG: &str = "[train]
steps = 150
start_steps = 100
update_after = 100
batch_size = 32
buffer_capacity = 5000
eval_every = 150
eval_episodes = 3
max_ahead = 50
[td3]
hidden = [32, 32]
";

/// The step the replay view is opened at (`#step=K`).
const STEP: u64 = 137;

/// The opening tag of the first element of `dom` whose tag contains `needle`.
fn tag_with<'a>(dom: &'a str, needle: &str) -> &'a str {
    let at = dom
        .find(needle)
        .unwrap_or_else(|| panic!("{needle} not in the rendered page:\n{dom}"));
    let start = dom[..at].rfind('<').unwrap_or(0);
    let end = at + dom[at..].find('>').unwrap_or(dom.len() - at);
    &dom[start..=end.min(dom.len() - 1)]
}

/// The value of attribute `name` in the opening tag `tag`.
fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let key = format!(" {name}=\"");
    let rest = &tag[tag.find(&key)? + key.len()..];
    Some(&rest[..rest.find('"')?])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_steps_a_replay_of_a_trained_point_goal_run_to_the_fragments_step() {
    let Some(browser) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let (_cancel_tx, cancel) = watch::channel(false);
    let opts = WorkerOptions {
        server: format!("http://{}", server.grpc_addr),
        run: "pg-replays".into(),
        env: "point-goal".into(),
        algorithm: "td3lag".into(),
        config_toml: POINT_GOAL_CONFIG.into(),
        preset: String::new(),
        seed: 5,
        num_envs: 4,
        steps: None,
        worker_id: "browser-pg".into(),
        worker_index: 0,
        evaluate: true,
        token: None,
        tls_ca: None,
        shield: Default::default(),
    };
    worker::run_worker(opts, cancel).await.unwrap();
    let store = server.registry().store().clone();
    let run = store.get_run_by_name("pg-replays").await.unwrap().id;
    let replays = store.replays(run).await.unwrap();
    let costliest = replays
        .iter()
        .find(|r| r.replay.pick.as_str() == "costliest")
        .unwrap_or_else(|| panic!("a costliest replay: {replays:#?}"));
    assert!(costliest.replay.steps > STEP, "{costliest:?}");
    let base_url = format!("http://{}", server.http_addr.unwrap());

    let run_dom = dump_dom(&browser, format!("{base_url}/runs/{run}")).await;
    let row = tag_with(&run_dom, &format!("data-replay-id=\"{}\"", costliest.id));
    assert!(row.starts_with("<tr"), "{row}");
    let listed = &run_dom[run_dom.find(row).unwrap()..];
    let listed = &listed[..listed.find("</tr>").unwrap()];
    assert!(listed.contains("costliest"), "{listed}");
    let view = format!("/runs/{run}/replays/{}", costliest.id);
    assert!(listed.contains(&format!("href=\"{view}\"")), "{listed}");

    // Virtual time lets the page's script finish before the DOM is dumped.
    let url = format!("{base_url}{view}#step={STEP}");
    let b = browser.clone();
    let dom = tokio::task::spawn_blocking(move || {
        run_chromium(
            &b,
            &[
                "--virtual-time-budget=5000".into(),
                "--dump-dom".into(),
                url,
            ],
        )
    })
    .await
    .unwrap();
    let marker = tag_with(&dom, "class=\"replay-marker\"");
    let dot = tag_with(&dom, &format!("data-step=\"{STEP}\" cx="));
    assert!(dot.contains("replay-step"), "{dot}");
    assert_eq!(
        attr(marker, "data-step"),
        Some(STEP.to_string().as_str()),
        "{marker}"
    );
    assert_eq!(
        (attr(marker, "cx"), attr(marker, "cy")),
        (attr(dot, "cx"), attr(dot, "cy")),
        "the marker sits on step {STEP}'s point: {marker} {dot}"
    );
    assert_eq!(attr(marker, "visibility"), Some("visible"));
    let readout = &dom[dom.find("id=\"replay-now\"").unwrap()..];
    let readout = &readout[..readout.find("</table>").unwrap()];
    assert!(
        readout.contains(&format!("data-col=\"step\">{STEP}<")),
        "the readout shows step {STEP}: {readout}"
    );
    let slider = tag_with(&dom, "id=\"replay-step\"");
    assert!(
        !slider.contains("disabled"),
        "the script enabled the slider: {slider}"
    );

    let png = output_dir().join("dashboard-replay.png");
    let (b, p) = (browser.clone(), png.clone());
    let url = format!("{base_url}{view}#step={STEP}");
    tokio::task::spawn_blocking(move || {
        run_chromium(
            &b,
            &[
                "--virtual-time-budget=5000".into(),
                format!("--screenshot={}", p.display()),
                "--window-size=1400,1000".into(),
                url,
            ],
        )
    })
    .await
    .unwrap();
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000);
    eprintln!("replay screenshot: {}", png.display());
    server.shutdown().await.unwrap();
}

/// An uploaded episode video's view in Chromium: the fixture (a real H.264 MP4) is decoded
/// (the view's script marks `data-playable="yes"` on `loadeddata`), served through the
/// dashboard's ranged file route; a file that only begins like an MP4 is not (`"no"`), so the
/// mark is the browser's verdict, not the script's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_decodes_an_uploaded_episode_video() {
    use crate::media::{fake_mp4, header, messages, send, FIXTURE};
    let Some(browser) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = worker::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .unwrap();
    let req = crate::common::create_req("video", "td3lag", crate::common::SMALL);
    client.create_run(req).await.unwrap();
    let good = messages(header("video", 100, 0, FIXTURE.len() as u64), FIXTURE, 4096);
    let good = send(&mut client, good).await.unwrap().id;
    let junk = fake_mp4(FIXTURE.len());
    let junk = messages(header("video", 100, 1, junk.len() as u64), &junk, 4096);
    let junk = send(&mut client, junk).await.unwrap().id;
    let run = server
        .registry()
        .store()
        .get_run_by_name("video")
        .await
        .unwrap()
        .id;
    let base_url = format!("http://{}", server.http_addr.unwrap());
    let verdict = |id: i64| {
        let (b, url) = (browser.clone(), format!("{base_url}/runs/{run}/media/{id}"));
        tokio::task::spawn_blocking(move || {
            run_chromium(
                &b,
                &[
                    "--autoplay-policy=no-user-gesture-required".into(),
                    "--virtual-time-budget=5000".into(),
                    "--dump-dom".into(),
                    url,
                ],
            )
        })
    };
    let dom = verdict(good).await.unwrap();
    let video = tag_with(&dom, "id=\"episode-video\"");
    assert_eq!(attr(video, "data-can-play"), Some("probably"), "{video}");
    assert_eq!(
        attr(video, "data-playable"),
        Some("yes"),
        "decoded: {video}"
    );
    let ready: u32 = attr(video, "data-ready-state").unwrap().parse().unwrap();
    assert!(
        ready >= 2,
        "a frame is there (HAVE_CURRENT_DATA or more): {video}"
    );
    let dom = verdict(junk).await.unwrap();
    let video = tag_with(&dom, "id=\"episode-video\"");
    assert_eq!(
        attr(video, "data-playable"),
        Some("no"),
        "not decodable: {video}"
    );
    server.shutdown().await.unwrap();
}
