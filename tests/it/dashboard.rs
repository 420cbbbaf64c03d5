//! The dashboard router against a real SQLite file: every route, its status codes, JSON shape,
//! CSV exports (spreadsheet-safe text cells), Prometheus text, sorting and filtering, HTML
//! escaping of user input, and lookups that cannot be ambiguous (ids in paths, exact names).
//! Requests carry `Host: localhost`, as the Host allowlist wants; `access.rs` tests the
//! allowlist and the login over real sockets.

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use axum::Router;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use tower::ServiceExt;
use uspc_store::{NewEpisode, NewRun, RunStatus, Shielding, Store};
use uspc_web::dashboard::router;

const XSS_NAME: &str = "<script>alert(1)</script>";
const XSS_ESCAPED: &str = "&lt;script&gt;alert(1)&lt;/script&gt;";

struct Fixture {
    _dir: tempfile::TempDir,
    store: Store,
    app: Router,
    uspc: i64,
    base: i64,
    empty: i64,
}

fn env_spec() -> Value {
    json!({"name": "toy-1d", "obs_dim": 1, "act_low": [-1.0], "act_high": [1.0],
           "num_costs": 1, "cost_limits": [0.1], "episode_len": 1})
}

fn new_run(name: &str, algorithm: &str) -> NewRun {
    NewRun {
        name: name.to_string(),
        algorithm: algorithm.to_string(),
        env_spec: env_spec(),
        config: json!({"seed": 1, "train": {"steps": 4000, "batch_size": 64},
                       "lagrange": {"lr": 0.05, "init": 0.0}}),
        seed: 1,
    }
}

/// `n` episodes where every `every`-th (1-based) is violated.
fn episodes(worker: &str, eval: bool, n: u64, every: u64, start_step: u64) -> Vec<NewEpisode> {
    (0..n)
        .map(|i| {
            let violated = every > 0 && (i + 1) % every == 0;
            NewEpisode {
                worker_id: worker.to_string(),
                episode_id: format!("ep-{i}"),
                eval,
                reward: -1.0 + i as f64 * 0.01,
                costs: vec![if violated { 1.0 } else { 0.0 }],
                length: 1,
                violated,
                env_step: start_step + i + 1,
                shield: Default::default(),
            }
        })
        .collect()
}

async fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let uspc = store
        .create_run(new_run("uspc-seed1", "uspc-td3lag"))
        .await
        .unwrap()
        .id;
    let base = store
        .create_run(new_run("td3lag-seed1", "td3lag"))
        .await
        .unwrap()
        .id;
    let empty = store
        .create_run(new_run("empty-run", "td3lag"))
        .await
        .unwrap()
        .id;
    // uspc: 40 training episodes, 25% violated; 10 eval episodes, 10% violated.
    store
        .record_episodes(uspc, &episodes("w0", false, 40, 4, 0))
        .await
        .unwrap();
    store
        .record_episodes(uspc, &episodes("w0", true, 10, 10, 0))
        .await
        .unwrap();
    store.update_counters(uspc, 40, 30).await.unwrap();
    for i in 0..5u64 {
        let v = json!({
            "reward_loss": 0.5 / (i + 1) as f64, "actor_loss": if i == 0 { Value::Null } else { json!(-0.1) },
            "cost_loss": [0.2], "ssn_loss": [0.05], "mean_s": [0.01], "mean_ucb": [0.1],
            "mean_std": [0.02], "lambdas": [0.1 * i as f64], "replay_size": 8 * i,
            "env_steps_per_sec": 123.5, "updates_per_sec": 99.0,
            "safe_anchor_share": [0.9 - 0.1 * i as f64], "duplicate_anchor_share": [0.05]
        });
        store.record_metrics(uspc, i * 6, i * 8, &v).await.unwrap();
    }
    store
        .save_checkpoint(uspc, 10, 20, b"weights", None)
        .await
        .unwrap();
    store
        .save_checkpoint(uspc, 30, 40, b"weights2", Some("replay-1.bin"))
        .await
        .unwrap();
    // base: 20 training episodes, 50% violated, stopped.
    store
        .record_episodes(base, &episodes("w0", false, 20, 2, 0))
        .await
        .unwrap();
    store.update_counters(base, 20, 10).await.unwrap();
    store.set_status(base, RunStatus::Stopped).await.unwrap();
    store.set_status(empty, RunStatus::Paused).await.unwrap();
    let app = router(store.clone(), uspc_core::Algorithm::base_of_name);
    Fixture {
        _dir: dir,
        store,
        app,
        uspc,
        base,
        empty,
    }
}

struct Resp {
    status: StatusCode,
    headers: axum::http::HeaderMap,
    content_type: String,
    body: String,
}

async fn get_with(app: &Router, uri: &str, accept: Option<&str>) -> Resp {
    let mut req = Request::builder()
        .uri(uri)
        .header(header::HOST, "localhost");
    if let Some(a) = accept {
        req = req.header(header::ACCEPT, a);
    }
    let resp = app
        .clone()
        .oneshot(req.body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    let content_type = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    Resp {
        status,
        headers,
        content_type,
        body: String::from_utf8(bytes.to_vec()).unwrap(),
    }
}

async fn get(app: &Router, uri: &str) -> Resp {
    get_with(app, uri, None).await
}

/// The run names in the `/runs` table, in row order.
fn table_names(html: &str) -> Vec<String> {
    html.split("<tr data-run-id=")
        .skip(1)
        .filter_map(|row| {
            let start = row.find("<a href=\"/runs/")?;
            let rest = &row[start..];
            let open = rest.find('>')? + 1;
            let close = rest.find("</a>")?;
            Some(rest[open..close].to_string())
        })
        .collect()
}

#[tokio::test]
async fn healthz_and_root_redirect() {
    let f = fixture().await;
    let r = get(&f.app, "/healthz").await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body.trim(), "ok");
    let r = get(&f.app, "/").await;
    assert!(r.status.is_redirection(), "{}", r.status);
}

#[tokio::test]
async fn runs_page_lists_every_run_with_rates_and_refreshes_while_live() {
    let f = fixture().await;
    let r = get(&f.app, "/runs").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(
        r.content_type.starts_with("text/html"),
        "{}",
        r.content_type
    );
    assert_eq!(
        table_names(&r.body),
        ["uspc-seed1", "td3lag-seed1", "empty-run"]
    );
    // Violation rates as displayed: 25% train and 10% eval for uspc, 50% for the base.
    assert!(r.body.contains("25.0%"), "train rate shown");
    assert!(r.body.contains("10.0%"), "eval rate shown");
    assert!(r.body.contains("50.0%"), "base rate shown");
    assert!(r.body.contains("uspc-td3lag") && r.body.contains("toy-1d"));
    assert!(r.body.contains("http-equiv=\"refresh\""), "a run is live");

    // Once nothing runs, the page stops refreshing itself.
    f.store
        .set_status(f.uspc, RunStatus::Stopped)
        .await
        .unwrap();
    let r = get(&f.app, "/runs").await;
    assert!(!r.body.contains("http-equiv=\"refresh\""));
}

#[tokio::test]
async fn runs_page_filters_by_status_and_rejects_unknown_status() {
    let f = fixture().await;
    let r = get(&f.app, "/runs?status=stopped").await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(table_names(&r.body), ["td3lag-seed1"]);
    // The only live run is filtered out: no refresh.
    assert!(!r.body.contains("http-equiv=\"refresh\""));
    let r = get(&f.app, "/runs?status=running").await;
    assert_eq!(table_names(&r.body), ["uspc-seed1"]);
    let r = get(&f.app, "/runs?status=zombie").await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
    assert!(r.content_type.starts_with("text/html"));
    assert!(r.body.contains("zombie"));
}

#[tokio::test]
async fn runs_page_sorts_by_column_and_direction() {
    let f = fixture().await;
    let r = get(&f.app, "/runs?sort=name&dir=asc").await;
    assert_eq!(
        table_names(&r.body),
        ["empty-run", "td3lag-seed1", "uspc-seed1"]
    );
    let r = get(&f.app, "/runs?sort=name&dir=desc").await;
    assert_eq!(
        table_names(&r.body),
        ["uspc-seed1", "td3lag-seed1", "empty-run"]
    );
    // Highest violation rate first; the run without episodes sorts last either way.
    let r = get(&f.app, "/runs?sort=violation_train&dir=desc").await;
    assert_eq!(
        table_names(&r.body),
        ["td3lag-seed1", "uspc-seed1", "empty-run"]
    );
    let r = get(&f.app, "/runs?sort=violation_train&dir=asc").await;
    assert_eq!(
        table_names(&r.body),
        ["uspc-seed1", "td3lag-seed1", "empty-run"]
    );
    // Header links carry the sort so the table works without JavaScript.
    assert!(r
        .body
        .contains("href=\"/runs?sort=env_steps&amp;dir=desc\""));
    for bad in ["/runs?sort=bogus", "/runs?dir=sideways"] {
        assert_eq!(
            get(&f.app, bad).await.status,
            StatusCode::BAD_REQUEST,
            "{bad}"
        );
    }
}

#[tokio::test]
async fn runs_json_by_accept_header_and_api_route() {
    let f = fixture().await;
    let a = get_with(&f.app, "/runs", Some("application/json")).await;
    assert_eq!(a.status, StatusCode::OK);
    assert!(a.content_type.starts_with("application/json"));
    let b = get(&f.app, "/api/runs").await;
    assert_eq!(b.status, StatusCode::OK);
    let a: Value = serde_json::from_str(&a.body).unwrap();
    let b: Value = serde_json::from_str(&b.body).unwrap();
    assert_eq!(a, b);
    let runs = b["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 3);
    let u = &runs[0];
    assert_eq!(u["id"], f.uspc);
    assert_eq!(u["name"], "uspc-seed1");
    assert_eq!(u["algorithm"], "uspc-td3lag");
    assert_eq!(u["env"], "toy-1d");
    assert_eq!(u["status"], "running");
    assert_eq!(u["updates"], 30);
    assert_eq!(u["env_steps"], 40);
    assert_eq!(u["episodes"], 40);
    assert_eq!(u["eval_episodes"], 10);
    assert_eq!(u["violation_rate_train"], 0.25);
    assert_eq!(u["violation_rate_eval"], 0.1);
    assert_eq!(u["lambdas"], json!([0.4]));
    assert_eq!(u["cost_limits"], json!([0.1]));
    assert_eq!(u["env_steps_per_sec"], 123.5);
    assert!(u["last_checkpoint_ms"].is_i64());
    // Last 10 training episodes: ids 30..39, of which 31, 35, 39 (1-based 32, 36, 40) violated.
    assert!((u["mean_cost_last10"].as_f64().unwrap() - 0.3).abs() < 1e-9);
    let e = &runs[2];
    assert_eq!(e["name"], "empty-run");
    assert!(e["violation_rate_train"].is_null());
    assert!(e["mean_reward_last10"].is_null());
    // Filters apply to the JSON too.
    let r = get(&f.app, "/api/runs?status=paused").await;
    let v: Value = serde_json::from_str(&r.body).unwrap();
    assert_eq!(v["runs"].as_array().unwrap().len(), 1);
    let r = get(&f.app, "/api/runs?status=nope").await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
    let v: Value = serde_json::from_str(&r.body).unwrap();
    assert_eq!(v["status"], 400);
}

#[tokio::test]
async fn run_page_by_id_and_name_has_charts_checkpoints_and_links() {
    let f = fixture().await;
    let r = get(&f.app, &format!("/runs/{}", f.uspc)).await;
    assert_eq!(r.status, StatusCode::OK);
    let b = &r.body;
    assert!(b.contains("uspc-seed1"));
    assert!(b.matches("<svg").count() >= 5, "five charts");
    assert!(!b.contains("NaN"));
    assert!(b.contains("Episode cost") && b.contains("limit 0.1"));
    assert!(b.contains("Rolling violation rate"));
    assert!(b.contains("id=\"checkpoints\"") && b.contains("replay-1.bin"));
    for link in ["episodes.csv", "metrics.csv", "/api/runs/"] {
        assert!(b.contains(link), "{link}");
    }
    assert!(b.contains("batch_size"), "config shown");
    assert!(
        b.contains("http-equiv=\"refresh\""),
        "running run refreshes"
    );

    let by_name = get(&f.app, "/runs/by-name/td3lag-seed1").await;
    assert_eq!(by_name.status, StatusCode::SEE_OTHER);
    assert_eq!(
        by_name.headers[header::LOCATION],
        format!("/runs/{}", f.base)
    );
    let base = get(&f.app, &format!("/runs/{}", f.base)).await;
    assert!(base.body.contains("td3lag-seed1"));
    assert!(!base.body.contains("http-equiv=\"refresh\""));
    for needle in [
        "SSN target anchors",
        "safe_anchor_share",
        "duplicate_anchor_share",
    ] {
        assert!(b.contains(needle), "USPC run shows {needle}");
        assert!(
            !base.body.contains(needle),
            "a run without SSN metrics has no {needle}"
        );
    }

    assert!(
        !b.contains("Shield interventions"),
        "no shield chart without shielded episodes"
    );

    // A run with no data still renders (empty charts, no NaN).
    let e = get(&f.app, &format!("/runs/{}", f.empty)).await;
    assert_eq!(e.status, StatusCode::OK);
    assert!(e.body.contains("No data yet") && !e.body.contains("NaN"));
}

#[tokio::test]
async fn unknown_run_is_404_and_bad_id_is_400() {
    let f = fixture().await;
    for uri in [
        "/runs/999",
        "/runs/by-name/no-such-run",
        "/runs/999/episodes.csv",
        "/runs/999/metrics.csv",
        "/compare?runs=1,999",
        "/no/such/page",
    ] {
        let r = get(&f.app, uri).await;
        assert_eq!(r.status, StatusCode::NOT_FOUND, "{uri}");
        assert!(r.content_type.starts_with("text/html"), "{uri}");
        assert!(r.body.contains("404"), "{uri}");
    }
    let r = get(&f.app, "/api/runs/999").await;
    assert_eq!(r.status, StatusCode::NOT_FOUND);
    let v: Value = serde_json::from_str(&r.body).unwrap();
    assert_eq!(v["status"], 404);
    for uri in [
        "/runs/99999999999999999999999",
        "/runs/no-such-run",
        "/runs/-1",
        "/api/runs/uspc-seed1",
        "/runs/uspc-seed1/episodes.csv",
    ] {
        let r = get(&f.app, uri).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{uri}");
    }
}

#[tokio::test]
async fn run_json_has_detail_shape() {
    let f = fixture().await;
    for uri in [format!("/api/runs/{}", f.uspc), format!("/runs/{}", f.uspc)] {
        let r = get_with(&f.app, &uri, Some("application/json")).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}");
        let v: Value = serde_json::from_str(&r.body).unwrap();
        assert_eq!(v["name"], "uspc-seed1");
        assert_eq!(v["violation_rate_train"], 0.25);
        assert_eq!(v["env_spec"]["name"], "toy-1d");
        assert_eq!(v["config"]["train"]["batch_size"], 64);
        assert_eq!(v["checkpoints"].as_array().unwrap().len(), 2);
        assert_eq!(v["checkpoints"][1]["replay_path"], "replay-1.bin");
        assert_eq!(
            v["links"]["episodes_csv"],
            format!("/runs/{}/episodes.csv", f.uspc)
        );
    }
}

#[tokio::test]
async fn a_shielded_run_shows_its_interventions_next_to_the_cost() {
    let f = fixture().await;
    let shielded: Vec<NewEpisode> = episodes("w1", true, 6, 3, 40)
        .into_iter()
        .enumerate()
        .map(|(i, e)| NewEpisode {
            episode_id: format!("shielded-{i}"),
            shield: Shielding {
                steps: 1,
                modified: (i % 2) as u64,
                distance: 0.25 * (i % 2) as f64,
            },
            ..e
        })
        .collect();
    f.store.record_episodes(f.uspc, &shielded).await.unwrap();
    let r = get(&f.app, &format!("/runs/{}", f.uspc)).await;
    assert_eq!(r.status, StatusCode::OK);
    for needle in ["Shield interventions", "eval, no shield", "eval, shielded"] {
        assert!(r.body.contains(needle), "{needle}");
    }
    assert!(!r.body.contains("NaN"));
    let csv = get(&f.app, &format!("/runs/{}/episodes.csv?eval=true", f.uspc)).await;
    let last = csv.body.lines().last().unwrap().to_string();
    assert!(last.ends_with(",1,1,0.25"), "{last}");
}

#[tokio::test]
async fn episodes_csv_has_header_and_one_row_per_episode() {
    let f = fixture().await;
    let r = get(&f.app, &format!("/runs/{}/episodes.csv", f.uspc)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.content_type.starts_with("text/csv"));
    let lines: Vec<&str> = r.body.lines().collect();
    assert_eq!(
        lines[0],
        "id,eval,worker_id,episode_id,env_step,length,reward,violated,cost_0,ended_ms,\
         shield_steps,shield_modified,shield_distance"
    );
    assert_eq!(lines.len(), 1 + 50);
    let r = get(&f.app, &format!("/runs/{}/episodes.csv?eval=true", f.uspc)).await;
    assert_eq!(r.body.lines().count(), 1 + 10);
    let r = get(&f.app, &format!("/runs/{}/episodes.csv?limit=5", f.uspc)).await;
    assert_eq!(r.body.lines().count(), 1 + 5);
    for bad in ["?eval=maybe", "?limit=-1", "?limit=abc"] {
        let r = get(&f.app, &format!("/runs/{}/episodes.csv{bad}", f.uspc)).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{bad}");
    }
}

#[tokio::test]
async fn metrics_csv_flattens_arrays_into_columns() {
    let f = fixture().await;
    let r = get(&f.app, &format!("/runs/{}/metrics.csv", f.uspc)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.content_type.starts_with("text/csv"));
    let lines: Vec<&str> = r.body.lines().collect();
    let header: Vec<&str> = lines[0].split(',').collect();
    assert_eq!(&header[..4], ["id", "update_step", "env_step", "ts_ms"]);
    for col in [
        "lambdas_0",
        "cost_loss_0",
        "reward_loss",
        "actor_loss",
        "replay_size",
    ] {
        assert!(header.contains(&col), "{col} in {header:?}");
    }
    assert_eq!(lines.len(), 1 + 5);
    // Oldest first, every row as wide as the header; a null actor loss is an empty field.
    assert!(lines[1].starts_with("1,0,0,"));
    for l in &lines[1..] {
        assert_eq!(l.split(',').count(), header.len());
    }
    let actor = header.iter().position(|c| *c == "actor_loss").unwrap();
    assert_eq!(lines[1].split(',').nth(actor), Some(""));
}

#[tokio::test]
async fn compare_overlays_runs_and_rejects_empty_lists() {
    let f = fixture().await;
    let r = get(&f.app, &format!("/compare?runs={},{}", f.uspc, f.base)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.body.contains("uspc-seed1") && r.body.contains("td3lag-seed1"));
    assert_eq!(r.body.matches("<svg").count(), 3);
    assert!(!r.body.contains("NaN"));
    // Names go by `name=`, ids by the checkbox form's repeated `runs=`.
    let r = get(&f.app, "/compare?name=uspc-seed1&name=td3lag-seed1").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.body.contains("td3lag-seed1"));
    let r = get(&f.app, &format!("/compare?runs={}&runs={}", f.uspc, f.base)).await;
    assert_eq!(r.status, StatusCode::OK);
    for bad in [
        "/compare",
        "/compare?runs=",
        "/compare?runs=,,",
        "/compare?name=",
        "/compare?runs=uspc-seed1",
    ] {
        let r = get(&f.app, bad).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{bad}");
        assert!(r.content_type.starts_with("text/html"));
    }
    let many: Vec<String> = (0..20).map(|i| i.to_string()).collect();
    let r = get(&f.app, &format!("/compare?runs={}", many.join(","))).await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
}

/// One parsed sample line of the text exposition.
#[derive(Debug)]
struct Sample {
    name: String,
    labels: Vec<(String, String)>,
    value: f64,
}

/// Parses the Prometheus/OpenMetrics text format strictly enough to catch malformed lines.
fn parse_exposition(text: &str) -> Vec<Sample> {
    let mut out = Vec::new();
    for line in text.lines() {
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim_start();
            assert!(
                rest == "EOF"
                    || rest.starts_with("HELP ")
                    || rest.starts_with("TYPE ")
                    || rest.starts_with("UNIT "),
                "bad comment line {line:?}"
            );
            continue;
        }
        let name_end = line
            .find(['{', ' '])
            .unwrap_or_else(|| panic!("no value in {line:?}"));
        let name = &line[..name_end];
        assert!(
            !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
                && !name.starts_with(|c: char| c.is_ascii_digit()),
            "bad metric name in {line:?}"
        );
        let mut rest = &line[name_end..];
        let mut labels = Vec::new();
        if let Some(r) = rest.strip_prefix('{') {
            let mut r = r;
            loop {
                if let Some(after) = r.strip_prefix('}') {
                    r = after;
                    break;
                }
                let eq = r
                    .find("=\"")
                    .unwrap_or_else(|| panic!("bad label in {line:?}"));
                let key = r[..eq].to_string();
                let mut value = String::new();
                let mut chars = r[eq + 2..].char_indices();
                let mut end = None;
                while let Some((i, c)) = chars.next() {
                    match c {
                        '\\' => match chars.next() {
                            Some((_, 'n')) => value.push('\n'),
                            Some((_, c)) => value.push(c),
                            None => panic!("dangling escape in {line:?}"),
                        },
                        '"' => {
                            end = Some(i);
                            break;
                        }
                        c => value.push(c),
                    }
                }
                let end = end.unwrap_or_else(|| panic!("unterminated label in {line:?}"));
                labels.push((key, value));
                r = &r[eq + 2 + end + 1..];
                r = r.strip_prefix(',').unwrap_or(r);
            }
            rest = r;
        }
        let value_text = rest.trim().split(' ').next().unwrap();
        let value: f64 = value_text
            .parse()
            .unwrap_or_else(|_| panic!("bad value {value_text:?} in {line:?}"));
        out.push(Sample {
            name: name.to_string(),
            labels,
            value,
        });
    }
    out
}

fn find<'a>(samples: &'a [Sample], name: &str, labels: &[(&str, &str)]) -> Option<&'a Sample> {
    samples.iter().find(|s| {
        s.name == name
            && labels
                .iter()
                .all(|(k, v)| s.labels.iter().any(|(sk, sv)| sk == k && sv == v))
    })
}

#[tokio::test]
async fn prometheus_metrics_parse_and_have_per_run_series() {
    let f = fixture().await;
    // One request first, so the request counter has a sample.
    assert_eq!(get(&f.app, "/runs").await.status, StatusCode::OK);
    let r = get(&f.app, "/metrics").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(
        r.content_type.starts_with("application/openmetrics-text"),
        "{}",
        r.content_type
    );
    assert!(r.body.trim_end().ends_with("# EOF"));
    let s = parse_exposition(&r.body);
    let run = [("run", "uspc-seed1"), ("algorithm", "uspc-td3lag")];
    assert_eq!(find(&s, "uspc_run_env_steps", &run).unwrap().value, 40.0);
    assert_eq!(find(&s, "uspc_run_updates", &run).unwrap().value, 30.0);
    let v = |split| {
        let mut l = run.to_vec();
        l.push(("split", split));
        find(&s, "uspc_run_violation_rate", &l).unwrap().value
    };
    assert_eq!(v("train"), 0.25);
    assert_eq!(v("eval"), 0.1);
    let mut l = run.to_vec();
    l.push(("constraint", "0"));
    assert!((find(&s, "uspc_run_lambda", &l).unwrap().value - 0.4).abs() < 1e-12);
    assert_eq!(
        find(&s, "uspc_run_env_steps_per_second", &run)
            .unwrap()
            .value,
        123.5
    );
    assert_eq!(
        find(
            &s,
            "uspc_run_episodes",
            &[("run", "td3lag-seed1"), ("kind", "train")]
        )
        .unwrap()
        .value,
        20.0
    );
    // No series for an unknown violation rate (no NaN in the output).
    assert!(find(&s, "uspc_run_violation_rate", &[("run", "empty-run")]).is_none());
    assert!(s.iter().all(|x| x.value.is_finite()));
    // Label values are escaped: a name with quotes, a backslash and a newline still parses.
    let odd = "odd \"name\" \\ with\nnewline";
    f.store.create_run(new_run(odd, "td3lag")).await.unwrap();
    let r = get(&f.app, "/metrics").await;
    let s = parse_exposition(&r.body);
    assert!(find(&s, "uspc_run_env_steps", &[("run", odd)]).is_some());
    let req = find(
        &s,
        "uspc_dashboard_requests_total",
        &[("route", "/runs"), ("code", "200")],
    )
    .unwrap();
    assert!(req.value >= 1.0);
}

#[tokio::test]
async fn user_supplied_text_is_html_escaped() {
    let f = fixture().await;
    let mut run = new_run(XSS_NAME, "td3lag\"><img src=x onerror=alert(2)>");
    run.config = json!({"note": "<img src=x onerror=alert(3)>", "train": {"tag": "</td><script>x</script>"}});
    let id = f.store.create_run(run).await.unwrap().id;
    f.store
        .record_episodes(id, &episodes("<w>", false, 5, 2, 0))
        .await
        .unwrap();
    let pages = [
        "/runs".to_string(),
        format!("/runs/{id}"),
        format!("/compare?runs={id},{}", f.uspc),
    ];
    for uri in &pages {
        let r = get(&f.app, uri).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}");
        assert!(!r.body.contains(XSS_NAME), "raw tag in {uri}");
        assert!(r.body.contains(XSS_ESCAPED), "escaped name in {uri}");
        assert!(!r.body.contains("<img"), "raw img in {uri}");
        assert!(!r.body.contains("<script>x"), "raw config in {uri}");
        // Defence in depth: pages forbid scripts outright.
        let csp = r.headers[header::CONTENT_SECURITY_POLICY].to_str().unwrap();
        assert!(csp.contains("default-src 'none'"), "{csp}");
        assert_eq!(r.headers[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
    }
    // The name also reaches error pages and CSV/JSON without becoming markup.
    for uri in [
        "/runs/by-name/%3Cb%3Enope%3C%2Fb%3E",
        "/runs/%3Cb%3Enope%3C%2Fb%3E",
    ] {
        let r = get(&f.app, uri).await;
        assert!(r.status.is_client_error(), "{uri}: {}", r.status);
        assert!(
            !r.body.contains("<b>nope</b>") && r.body.contains("&lt;b&gt;nope"),
            "{uri}"
        );
    }
    // By name, percent-encoded, the run resolves.
    let r = get(&f.app, "/runs/by-name/%3Cscript%3Ealert(1)%3C%2Fscript%3E").await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    assert_eq!(r.headers[header::LOCATION], format!("/runs/{id}"));
}

#[tokio::test]
async fn store_failure_is_a_generic_500() {
    let f = fixture().await;
    f.store.close().await;
    for uri in ["/runs", "/runs/1", "/compare?runs=1", "/metrics"] {
        let r = get(&f.app, uri).await;
        assert_eq!(r.status, StatusCode::INTERNAL_SERVER_ERROR, "{uri}");
        assert!(r.body.contains("could not read the run store"), "{uri}");
        assert!(
            !r.body.to_lowercase().contains("pool"),
            "no internals: {uri}"
        );
    }
    assert_eq!(
        get(&f.app, "/healthz").await.status,
        StatusCode::SERVICE_UNAVAILABLE
    );
}

/// One lookup and what it must answer: a status and, for redirects, the target.
struct Lookup {
    name: &'static str,
    uri: String,
    status: StatusCode,
    location: Option<String>,
}

#[tokio::test]
async fn lookups_are_by_id_in_paths_and_by_exact_name_otherwise() {
    let f = fixture().await;
    // Names CreateRun now refuses, but older stores (or other writers) may hold.
    let one = f.store.create_run(new_run("1", "td3lag")).await.unwrap().id;
    let padded = f
        .store
        .create_run(new_run(" padded ", "td3lag"))
        .await
        .unwrap()
        .id;
    let comma = f
        .store
        .create_run(new_run("a,b", "td3lag"))
        .await
        .unwrap()
        .id;
    let slash = f
        .store
        .create_run(new_run("x/episodes.csv", "td3lag"))
        .await
        .unwrap()
        .id;
    assert_ne!(one, 1, "the run named 1 is not run 1");
    let see = |name, uri: String, id: i64| Lookup {
        name,
        uri,
        status: StatusCode::SEE_OTHER,
        location: Some(format!("/runs/{id}")),
    };
    let status = |name, uri: &str, status| Lookup {
        name,
        uri: uri.to_string(),
        status,
        location: None,
    };
    let cases = [
        see("name 1 by name", "/runs/by-name/1".into(), one),
        see(
            "padded name, exact",
            "/runs/by-name/%20padded%20".into(),
            padded,
        ),
        see("comma name by name", "/runs/by-name/a,b".into(), comma),
        see("slash name", "/runs/by-name/x%2Fepisodes.csv".into(), slash),
        status("id 1 is run 1", "/runs/1", StatusCode::OK),
        status(
            "padded name not trimmed",
            "/runs/by-name/padded",
            StatusCode::NOT_FOUND,
        ),
        status(
            "padded name not trimmed (left)",
            "/runs/by-name/%20padded",
            StatusCode::NOT_FOUND,
        ),
        status("name is not an id", "/runs/padded", StatusCode::BAD_REQUEST),
        status(
            "comma name in compare",
            "/compare?name=a%2Cb",
            StatusCode::OK,
        ),
        status(
            "comma list is ids",
            "/compare?runs=a,b",
            StatusCode::BAD_REQUEST,
        ),
        status(
            "padded name in compare",
            "/compare?name=%20padded%20",
            StatusCode::OK,
        ),
        status(
            "trimmed name in compare",
            "/compare?name=padded",
            StatusCode::NOT_FOUND,
        ),
        Lookup {
            name: "api by name",
            uri: "/api/runs/by-name/1".into(),
            status: StatusCode::SEE_OTHER,
            location: Some(format!("/api/runs/{one}")),
        },
    ];
    let mut failures = Vec::new();
    for c in &cases {
        let r = get(&f.app, &c.uri).await;
        let location = r
            .headers
            .get(header::LOCATION)
            .map(|v| v.to_str().unwrap().to_string());
        if r.status != c.status || (c.location.is_some() && location != c.location) {
            failures.push(format!(
                "{}: {} gave {} {location:?}, expected {} {:?}",
                c.name, c.uri, r.status, c.status, c.location
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    // Run 1 is uspc-seed1, and the compare page by the comma name shows that run.
    assert!(get(&f.app, "/runs/1").await.body.contains("uspc-seed1"));
    let r = get(&f.app, "/compare?name=a%2Cb&runs=1").await;
    assert!(r.body.contains("a,b") && r.body.contains("uspc-seed1"));
}

#[tokio::test]
async fn csv_text_cells_cannot_start_formulas() {
    let f = fixture().await;
    let hostile = [
        "=HYPERLINK(\"http://evil.example\",\"x\")",
        "+1+1",
        "-2+3",
        "@SUM(A1:A2)",
        "\t=1",
        "\r=1",
        "＝1",
        "a,\"b\"\nc",
        "plain-worker",
    ];
    for (i, w) in hostile.iter().enumerate() {
        let mut ep = episodes(w, false, 1, 0, 100 + i as u64);
        ep[0].episode_id = format!("=ep{i}");
        f.store.record_episodes(f.empty, &ep).await.unwrap();
    }
    let metrics = json!({"-loss": -0.5, "note": "@cmd", "lambdas": [-1.5]});
    f.store
        .record_metrics(f.empty, 1, 1, &metrics)
        .await
        .unwrap();
    let r = get(&f.app, &format!("/runs/{}/episodes.csv", f.empty)).await;
    assert_eq!(r.status, StatusCode::OK);
    let rows = parse_csv(&r.body);
    let col = |name: &str| rows[0].iter().position(|c| c == name).unwrap();
    let (worker, episode, reward) = (col("worker_id"), col("episode_id"), col("reward"));
    let mut failures = Vec::new();
    for (row, w) in rows[1..].iter().zip(hostile) {
        let want = if w.starts_with(['=', '+', '-', '@', '\t', '\r', '＝']) {
            format!("'{w}")
        } else {
            w.to_string()
        };
        if row[worker] != want {
            failures.push(format!(
                "worker {w:?}: cell {:?}, want {want:?}",
                row[worker]
            ));
        }
        if !row[episode].starts_with("'=") {
            failures.push(format!("episode id cell {:?}", row[episode]));
        }
        // Our own numbers stay numbers: the reward is -1.
        if row[reward] != "-1" {
            failures.push(format!("reward cell {:?}", row[reward]));
        }
    }
    assert_eq!(rows.len(), 1 + hostile.len());
    assert!(failures.is_empty(), "{failures:#?}");

    let r = get(&f.app, &format!("/runs/{}/metrics.csv", f.empty)).await;
    let rows = parse_csv(&r.body);
    let value = |name: &str| {
        let i = rows[0].iter().position(|c| c == name);
        i.map(|i| rows[1][i].clone())
    };
    assert_eq!(value("'-loss").as_deref(), Some("-0.5"), "{:?}", rows);
    assert_eq!(value("note").as_deref(), Some("'@cmd"));
    assert_eq!(value("lambdas_0").as_deref(), Some("-1.5"));
}

/// Every record of a CSV text, as a spreadsheet would split it (the `csv` crate).
fn parse_csv(text: &str) -> Vec<Vec<String>> {
    csv::ReaderBuilder::new()
        .has_headers(false)
        .from_reader(text.as_bytes())
        .records()
        .map(|r| r.unwrap().iter().map(String::from).collect())
        .collect()
}

/// Episode replays on the dashboard over real loopback HTTP: the real server (`TestApp`, the
/// dashboard on port 0, a real SQLite file and data directory), replays uploaded through gRPC
/// `PutReplay` as the worker does (short real point-goal episodes, so no training), and a bare
/// HTTP/1.1 client (hyper's connection API).
mod replays_over_http {
    use std::net::SocketAddr;

    use http_body_util::{BodyExt, Empty};
    use hyper::body::Bytes;
    use hyper::header::{self, HeaderMap};
    use hyper::{Request, StatusCode};
    use hyper_util::rt::TokioIo;

    use crate::common::{create_req, TestApp};
    use uspc::worker;
    use uspc_core::env::make;
    use uspc_server::proto;
    use uspc_store::ReplayRow;
    use uspc_web::dashboard::replays::{SCRIPT, VIEW_CSP};

    /// Steps of each uploaded episode.
    const T: usize = 12;

    struct Resp {
        status: StatusCode,
        headers: HeaderMap,
        body: Vec<u8>,
    }

    impl Resp {
        fn text(&self) -> String {
            String::from_utf8_lossy(&self.body).into_owned()
        }

        fn header(&self, name: header::HeaderName) -> String {
            self.headers
                .get(name)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string()
        }
    }

    /// `GET path` on a fresh connection to `addr`, with the bearer token if given.
    async fn get(addr: SocketAddr, path: &str, token: Option<&str>) -> Resp {
        let stream = tokio::net::TcpStream::connect(addr)
            .await
            .expect("connects");
        let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .expect("handshake");
        tokio::spawn(conn);
        let mut req = Request::get(path).header(header::HOST, addr.to_string());
        if let Some(t) = token {
            req = req.header(header::AUTHORIZATION, format!("Bearer {t}"));
        }
        let resp = sender
            .send_request(req.body(Empty::<Bytes>::new()).unwrap())
            .await
            .expect("response");
        let (status, headers) = (resp.status(), resp.headers().clone());
        let body = resp
            .into_body()
            .collect()
            .await
            .unwrap()
            .to_bytes()
            .to_vec();
        Resp {
            status,
            headers,
            body,
        }
    }

    /// A server with the dashboard on a loopback port (and `token`, if given).
    async fn spawn(token: Option<&str>) -> (TestApp, SocketAddr) {
        let token = token.map(String::from);
        let app = TestApp::spawn_with(|o| {
            o.http = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
            o.token = token;
        })
        .await;
        let addr = app.server.http_addr.expect("dashboard bound");
        (app, addr)
    }

    /// A point-goal run named `name` that takes uploads (its budget is never reached).
    async fn point_goal_run(client: &mut worker::Client, name: &str) -> i64 {
        let env = make("point-goal", 0).unwrap();
        let mut req = create_req(name, "td3lag", "[train]\nsteps = 100000\n");
        req.env = Some(worker::env_spec(env.as_ref()));
        client
            .create_run(req)
            .await
            .expect("run created")
            .into_inner()
            .id
    }

    /// A valid upload for `run` of a real point-goal episode's first [`T`] steps.
    fn upload(run: &str, round: u64, episode: u64, pick: proto::ReplayPick) -> proto::ReplayUpload {
        crate::replays::point_goal_upload(run, (round, episode, pick), T, [1.0, 0.3])
    }

    /// Uploads a replay of round `round` to `run`: its stored row.
    async fn put(
        app: &mut TestApp,
        run: &str,
        round: u64,
        episode: u64,
        pick: proto::ReplayPick,
    ) -> ReplayRow {
        let id = app
            .client
            .put_replay(upload(run, round, episode, pick))
            .await
            .expect("stored")
            .into_inner()
            .id;
        let store = app.store().await;
        let run_id = store.get_run_by_name(run).await.unwrap().id;
        store.replay(run_id, id).await.unwrap().expect("its row")
    }

    fn file(app: &TestApp, row: &ReplayRow) -> std::path::PathBuf {
        app.dir.path().join("data").join(&row.replay.path)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_run_page_lists_replays_by_round_and_each_has_a_view_and_a_download() {
        let (mut app, addr) = spawn(None).await;
        let run = point_goal_run(&mut app.client, "pg").await;
        let other = point_goal_run(&mut app.client, "other").await;
        use proto::ReplayPick::{Costliest, Median};
        let old = put(&mut app, "pg", 100, 2, Costliest).await;
        let median = put(&mut app, "pg", 100, 0, Median).await;
        let new = put(&mut app, "pg", 200, 1, Costliest).await;

        let page = get(addr, &format!("/runs/{run}"), None).await;
        assert_eq!(page.status, StatusCode::OK);
        let html = page.text();
        let at = |id: i64| {
            html.find(&format!("data-replay-id=\"{id}\""))
                .unwrap_or_else(|| panic!("replay {id} listed"))
        };
        assert!(
            at(new.id) < at(old.id) && at(old.id) < at(median.id),
            "newest round first, costliest first"
        );
        for row in [&old, &median, &new] {
            assert!(html.contains(&format!("href=\"/runs/{run}/replays/{}\"", row.id)));
            assert!(html.contains(&format!("href=\"/runs/{run}/replays/{}.json\"", row.id)));
        }
        assert!(html.contains("data-round=\"200\"") && html.contains("data-round=\"100\""));
        // The run page runs no script, as every page but the replay view.
        let csp = page.header(header::CONTENT_SECURITY_POLICY);
        assert!(
            csp.contains("default-src 'none'") && !csp.contains("script-src"),
            "{csp}"
        );
        let none = get(addr, &format!("/runs/{other}"), None).await.text();
        assert!(none.contains("No replays yet") && !none.contains("data-replay-id"));

        let view = get(addr, &format!("/runs/{run}/replays/{}", old.id), None).await;
        assert_eq!(view.status, StatusCode::OK);
        assert!(view.header(header::CONTENT_TYPE).starts_with("text/html"));
        assert_eq!(view.header(header::CONTENT_SECURITY_POLICY), VIEW_CSP);
        let html = view.text();
        assert!(html.contains("<svg") && html.contains("class=\"replay-marker\""));
        assert!(
            html.contains(&format!(
                "type=\"range\" id=\"replay-step\" min=\"0\" max=\"{T}\""
            )),
            "{html}"
        );
        assert!(html.contains("<script src=\"/static/replay.js\" defer>"));
        assert_eq!(html.matches("<tr data-step=").count(), T + 1);

        let json = get(addr, &format!("/runs/{run}/replays/{}.json", old.id), None).await;
        assert_eq!(json.status, StatusCode::OK);
        assert_eq!(json.header(header::CONTENT_TYPE), "application/json");
        assert_eq!(
            json.header(header::CONTENT_DISPOSITION),
            format!(
                "attachment; filename=\"run-{run}-replay-{}-step-100-episode-2-costliest.json\"",
                old.id
            )
        );
        assert_eq!(
            json.body,
            std::fs::read(file(&app, &old)).unwrap(),
            "the stored bytes"
        );

        let script = get(addr, "/static/replay.js", None).await;
        assert_eq!(script.status, StatusCode::OK);
        assert!(script
            .header(header::CONTENT_TYPE)
            .starts_with("text/javascript"));
        assert!(script.header(header::CACHE_CONTROL).contains("max-age="));
        assert_eq!(script.text(), SCRIPT);
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn unknown_ids_and_another_runs_replay_are_404_and_bad_ids_400() {
        let (mut app, addr) = spawn(None).await;
        let run = point_goal_run(&mut app.client, "pg").await;
        let other = point_goal_run(&mut app.client, "other").await;
        let row = put(&mut app, "pg", 100, 0, proto::ReplayPick::Costliest).await;
        let rid = row.id;
        let cases = [
            (
                format!("/runs/999/replays/{rid}"),
                StatusCode::NOT_FOUND,
                "No run with id 999".to_string(),
            ),
            (
                format!("/runs/999/replays/{rid}.json"),
                StatusCode::NOT_FOUND,
                "No run with id 999".into(),
            ),
            (
                format!("/runs/{run}/replays/4242"),
                StatusCode::NOT_FOUND,
                format!("Run {run} has no replay 4242"),
            ),
            (
                format!("/runs/{run}/replays/4242.json"),
                StatusCode::NOT_FOUND,
                format!("Run {run} has no replay 4242"),
            ),
            (
                format!("/runs/{other}/replays/{rid}"),
                StatusCode::NOT_FOUND,
                format!("Run {other} has no replay {rid}"),
            ),
            (
                format!("/runs/{other}/replays/{rid}.json"),
                StatusCode::NOT_FOUND,
                format!("Run {other} has no replay {rid}"),
            ),
            (
                format!("/runs/{run}/replays/abc"),
                StatusCode::BAD_REQUEST,
                "Replay ids are numbers".into(),
            ),
            (
                format!("/runs/{run}/replays/{rid}.csv"),
                StatusCode::BAD_REQUEST,
                "Replay ids are numbers".into(),
            ),
            (
                format!("/runs/pg/replays/{rid}"),
                StatusCode::BAD_REQUEST,
                "Run ids are numbers".into(),
            ),
        ];
        let mut failures = Vec::new();
        for (path, status, needle) in &cases {
            let r = get(addr, path, None).await;
            if r.status != *status || !r.text().contains(needle.as_str()) {
                failures.push(format!("{path}: {} {:?}", r.status, r.text()));
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_missing_or_damaged_file_is_a_clear_error_that_names_no_path() {
        let (mut app, addr) = spawn(None).await;
        let run = point_goal_run(&mut app.client, "pg").await;
        use proto::ReplayPick::{Costliest, Median};
        let garbled = put(&mut app, "pg", 100, 0, Costliest).await;
        let truncated = put(&mut app, "pg", 100, 1, Median).await;
        let missing = put(&mut app, "pg", 200, 2, Costliest).await;
        // The same size, not JSON; a shorter file; no file.
        std::fs::write(
            file(&app, &garbled),
            vec![b'x'; garbled.replay.bytes as usize],
        )
        .unwrap();
        std::fs::write(file(&app, &truncated), b"{\"version\": 1").unwrap();
        std::fs::remove_file(file(&app, &missing)).unwrap();
        let data_dir = app.dir.path().to_string_lossy().into_owned();
        let mut failures = Vec::new();
        for (row, needle) in [
            (&garbled, "cannot be shown: not a replay file"),
            (&truncated, "is damaged: 13 bytes where"),
            (&missing, "is missing"),
        ] {
            for suffix in ["", ".json"] {
                let path = format!("/runs/{run}/replays/{}{suffix}", row.id);
                let r = get(addr, &path, None).await;
                let body = r.text();
                if r.status != StatusCode::INTERNAL_SERVER_ERROR
                    || !body.contains(needle)
                    || body.contains(&data_dir)
                    || body.contains("<svg")
                {
                    failures.push(format!("{path}: {} {body}", r.status));
                }
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
        // The run page still lists all three.
        let page = get(addr, &format!("/runs/{run}"), None).await;
        assert_eq!(page.status, StatusCode::OK);
        assert_eq!(page.text().matches("data-replay-id=").count(), 3);
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn with_a_token_replays_need_it_like_every_run_page() {
        const TOKEN: &str = "correct-horse-battery-staple";
        let (app, addr) = spawn(Some(TOKEN)).await;
        let url = format!("http://{}", app.server.grpc_addr);
        let mut client = worker::connect(&url, Some(TOKEN)).await.expect("connects");
        let run = point_goal_run(&mut client, "pg").await;
        let rid = client
            .put_replay(upload("pg", 100, 0, proto::ReplayPick::Costliest))
            .await
            .expect("stored")
            .into_inner()
            .id;
        // Pages send a browser to the login; a download, like the CSV exports, is answered
        // 401 so a script sees why.
        for (path, page) in [
            (format!("/runs/{run}"), true),
            (format!("/runs/{run}/replays/{rid}"), true),
            (format!("/runs/{run}/replays/{rid}.json"), false),
        ] {
            let anonymous = get(addr, &path, None).await;
            if page {
                assert_eq!(anonymous.status, StatusCode::SEE_OTHER, "{path}");
                assert!(
                    anonymous
                        .header(header::LOCATION)
                        .starts_with("/login?next="),
                    "{path}"
                );
            } else {
                assert_eq!(anonymous.status, StatusCode::UNAUTHORIZED, "{path}");
            }
            assert!(
                !anonymous.text().contains("frames"),
                "{path}: nothing of the replay"
            );
            assert_eq!(
                get(addr, &path, Some(TOKEN)).await.status,
                StatusCode::OK,
                "{path}"
            );
        }
        app.shutdown().await;
    }
}
