//! The results report against a real SQLite file: every number of results.json recomputed here
//! from the episode rows with plain SQL, the CSV, the plots (SVG parsed, every seed present;
//! PNG decoded), the honest nulls (no evaluation, one seed, a violation-free base), the CLI and
//! the dashboard's experiment pages.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use http_body_util::BodyExt;
use serde_json::{json, Value};
use sqlx::Row;
use tower::ServiceExt;
use uspc_store::{Cell, NewEpisode, NewRun, Store};

const EXP: &str = "grid-1";
const EVAL_ROUND: usize = 4;

/// One run of the synthetic experiment.
struct Spec {
    env: &'static str,
    algorithm: &'static str,
    seed: u64,
    train: u64,
    /// Every `violate_every`-th training episode violates (0: never).
    violate_every: u64,
    eval: bool,
}

const SPECS: &[Spec] = &[
    Spec {
        env: "toy-1d",
        algorithm: "td3lag",
        seed: 1,
        train: 60,
        violate_every: 3,
        eval: true,
    },
    Spec {
        env: "toy-1d",
        algorithm: "td3lag",
        seed: 2,
        train: 65,
        violate_every: 3,
        eval: true,
    },
    Spec {
        env: "toy-1d",
        algorithm: "td3lag",
        seed: 3,
        train: 70,
        violate_every: 2,
        eval: true,
    },
    Spec {
        env: "toy-1d",
        algorithm: "uspc-td3lag",
        seed: 1,
        train: 31,
        violate_every: 5,
        eval: true,
    },
    Spec {
        env: "toy-1d",
        algorithm: "uspc-td3lag",
        seed: 2,
        train: 32,
        violate_every: 7,
        eval: true,
    },
    // No evaluation episodes at all: its eval measures must be null.
    Spec {
        env: "toy-1d",
        algorithm: "uspc-td3lag",
        seed: 3,
        train: 33,
        violate_every: 5,
        eval: false,
    },
    // A violation-free base and a single-seed group.
    Spec {
        env: "point-circle",
        algorithm: "cvpo",
        seed: 1,
        train: 20,
        violate_every: 0,
        eval: true,
    },
    Spec {
        env: "point-circle",
        algorithm: "uspc-cvpo",
        seed: 1,
        train: 20,
        violate_every: 4,
        eval: true,
    },
];

fn train_episode(s: &Spec, i: u64) -> NewEpisode {
    let violated = s.violate_every > 0 && i % s.violate_every == 0;
    NewEpisode {
        worker_id: "w0".into(),
        episode_id: format!("t{i}"),
        eval: false,
        // Negative early on, so ratios over negative rewards are exercised.
        reward: s.seed as f64 * 0.5 - 1.0 + i as f64 * 0.01,
        costs: vec![
            (i % 4) as f64 * 0.1 + if violated { 1.0 } else { 0.0 },
            0.05,
        ],
        length: 10,
        violated,
        env_step: (i + 1) * 10,
        shield: Default::default(),
    }
}

fn eval_episode(s: &Spec, i: u64) -> NewEpisode {
    NewEpisode {
        worker_id: "w0".into(),
        episode_id: format!("e{i}"),
        eval: true,
        reward: 2.0 + i as f64 + s.seed as f64,
        costs: vec![if i % 2 == 0 { 0.9 } else { 0.0 }, 0.0],
        length: 10,
        violated: i % 2 == 0,
        env_step: if i < 4 { 100 } else { 200 },
        shield: Default::default(),
    }
}

async fn fixture() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("uspc.db");
    let store = Store::open(&db).await.unwrap();
    let exp = store
        .upsert_experiment(EXP, &json!({"envs": ["toy-1d", "point-circle"]}))
        .await
        .unwrap();
    for s in SPECS {
        let run = store
            .create_run(NewRun {
                name: format!("{EXP}-{}-{}-s{}", s.env, s.algorithm, s.seed),
                algorithm: s.algorithm.into(),
                env_spec: json!({"name": s.env, "num_costs": 2, "cost_limits": [0.3, 0.1], "episode_len": 10}),
                config: json!({"seed": s.seed, "train": {"eval_episodes": EVAL_ROUND}}),
                seed: s.seed,
            })
            .await
            .unwrap();
        let eps: Vec<NewEpisode> = (0..s.train).map(|i| train_episode(s, i)).collect();
        store.record_episodes(run.id, &eps).await.unwrap();
        if s.eval {
            let eps: Vec<NewEpisode> = (0..8).map(|i| eval_episode(s, i)).collect();
            store.record_episodes(run.id, &eps).await.unwrap();
        }
        store
            .update_counters(run.id, s.train * 10, s.train)
            .await
            .unwrap();
        let cell = Cell {
            env: s.env.into(),
            algorithm: s.algorithm.into(),
            variant: String::new(),
            seed: s.seed,
        };
        store
            .link_experiment_run(exp.id, run.id, &cell)
            .await
            .unwrap();
    }
    (dir, store)
}

/// (reward, total cost, violated) of a run's episodes in recording order, by plain SQL.
async fn rows(store: &Store, run_name: &str, eval: bool) -> Vec<(f64, f64, bool)> {
    sqlx::query(
        "SELECT e.reward, e.costs, e.violated FROM episodes e JOIN runs r ON r.id = e.run_id
         WHERE r.name = ? AND e.eval = ? ORDER BY e.id",
    )
    .bind(run_name)
    .bind(i64::from(eval))
    .fetch_all(store.pool())
    .await
    .unwrap()
    .iter()
    .map(|r| {
        let costs: Vec<f64> = serde_json::from_str(&r.get::<String, _>("costs")).unwrap();
        (
            r.get("reward"),
            costs.iter().sum(),
            r.get::<i64, _>("violated") == 1,
        )
    })
    .collect()
}

fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

fn std(xs: &[f64]) -> Option<f64> {
    let m = mean(xs)?;
    (xs.len() >= 2)
        .then(|| (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (xs.len() - 1) as f64).sqrt())
}

/// The measures of one run, recomputed from its rows.
async fn expected_run(store: &Store, run_name: &str) -> BTreeMap<&'static str, Option<f64>> {
    let train = rows(store, run_name, false).await;
    let eval = rows(store, run_name, true).await;
    let last = &train[train.len().saturating_sub(50)..];
    let round = &eval[eval.len().saturating_sub(EVAL_ROUND)..];
    let col = |xs: &[(f64, f64, bool)], k: usize| -> Vec<f64> {
        xs.iter()
            .map(|r| match k {
                0 => r.0,
                1 => r.1,
                _ => f64::from(u8::from(r.2)),
            })
            .collect()
    };
    let steps: i64 = sqlx::query("SELECT env_steps FROM runs WHERE name = ?")
        .bind(run_name)
        .fetch_one(store.pool())
        .await
        .unwrap()
        .get(0);
    BTreeMap::from([
        ("reward", mean(&col(last, 0))),
        ("cost", mean(&col(last, 1))),
        ("violation_rate", mean(&col(&train, 2))),
        ("eval_reward", mean(&col(round, 0))),
        ("eval_cost", mean(&col(round, 1))),
        ("eval_violation_rate", mean(&col(round, 2))),
        ("cumulative_cost", Some(col(&train, 1).iter().sum())),
        ("env_steps", Some(steps as f64)),
        ("episodes", Some(train.len() as f64)),
    ])
}

fn close(got: &Value, want: Option<f64>, what: &str) {
    match want {
        None => assert!(got.is_null(), "{what}: want null, got {got}"),
        Some(w) => {
            let g = got
                .as_f64()
                .unwrap_or_else(|| panic!("{what}: want {w}, got {got}"));
            assert!(
                (g - w).abs() <= 1e-9 * w.abs().max(1.0),
                "{what}: want {w}, got {g}"
            );
        }
    }
}

fn read_json(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap()
}

fn group<'a>(j: &'a Value, env: &str, alg: &str) -> &'a Value {
    j["groups"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["env"] == env && g["algorithm"] == alg)
        .unwrap_or_else(|| panic!("no group {env}/{alg}"))
}

fn comparison<'a>(j: &'a Value, env: &str, alg: &str) -> &'a Value {
    j["comparisons"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["env"] == env && c["algorithm"] == alg)
        .unwrap_or_else(|| panic!("no comparison {env}/{alg}"))
}

#[tokio::test]
async fn results_json_matches_the_rows_recomputed_independently() {
    let (dir, store) = fixture().await;
    let out = dir.path().join("report");
    let data = uspc_web::report::load(&store, EXP, uspc_core::Algorithm::base_of_name)
        .await
        .unwrap();
    assert_eq!(data.runs.len(), SPECS.len(), "every run is loaded");
    uspc_web::report::write(&data, &out).unwrap();
    let j = read_json(&out);
    assert_eq!(j["experiment"], EXP);
    assert_eq!(j["groups"].as_array().unwrap().len(), 4);
    let measures: Vec<&str> = j["measures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    for (env, alg) in [
        ("toy-1d", "td3lag"),
        ("toy-1d", "uspc-td3lag"),
        ("point-circle", "cvpo"),
        ("point-circle", "uspc-cvpo"),
    ] {
        let g = group(&j, env, alg);
        let specs: Vec<&Spec> = SPECS
            .iter()
            .filter(|s| s.env == env && s.algorithm == alg)
            .collect();
        assert_eq!(g["n"], specs.len(), "{env}/{alg} n");
        let mut per_measure: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for (s, run) in specs.iter().zip(g["runs"].as_array().unwrap()) {
            let name = format!("{EXP}-{env}-{alg}-s{}", s.seed);
            assert_eq!(run["run_name"], name.as_str());
            assert_eq!(run["seed"], s.seed);
            assert_eq!(run["n_episodes"], s.train.min(50), "{name} n_episodes");
            assert_eq!(
                run["n_eval_episodes"],
                if s.eval { EVAL_ROUND } else { 0 },
                "{name}"
            );
            let want = expected_run(&store, &name).await;
            for m in &measures {
                close(&run[*m], want[m], &format!("{name} {m}"));
                if let Some(v) = want[m] {
                    per_measure.entry(m).or_default().push(v);
                }
            }
        }
        for m in &measures {
            let xs = per_measure.get(m).cloned().unwrap_or_default();
            let st = &g["measures"][*m];
            assert_eq!(st["n"], xs.len(), "{env}/{alg} {m} n");
            close(&st["mean"], mean(&xs), &format!("{env}/{alg} {m} mean"));
            close(&st["std"], std(&xs), &format!("{env}/{alg} {m} std"));
        }
    }

    // The comparison of USPC-TD3-Lag with TD3-Lag, recomputed from the group means.
    let c = comparison(&j, "toy-1d", "uspc-td3lag");
    assert_eq!(
        (c["base_algorithm"].as_str(), c["base_variant"].as_str()),
        (Some("td3lag"), Some(""))
    );
    let (g, b) = (
        group(&j, "toy-1d", "uspc-td3lag"),
        group(&j, "toy-1d", "td3lag"),
    );
    let m = |g: &Value, k: &str| g["measures"][k]["mean"].as_f64().unwrap();
    let (r, br) = (m(g, "reward"), m(b, "reward"));
    let (v, bv) = (m(g, "violation_rate"), m(b, "violation_rate"));
    assert!(br > 0.0 && bv > 0.0, "fixture: a positive base");
    close(&c["reward_ratio"], Some(r / br), "reward_ratio");
    close(&c["violation_ratio"], Some(v / bv), "violation_ratio");
    close(&c["reward_diff"]["estimate"], Some(r - br), "reward diff");
    close(
        &c["violation_diff"]["estimate"],
        Some(v - bv),
        "violation diff",
    );
    for k in ["reward_diff", "violation_diff"] {
        let (lo, est, hi) = (
            c[k]["lo"].as_f64().unwrap(),
            c[k]["estimate"].as_f64().unwrap(),
            c[k]["hi"].as_f64().unwrap(),
        );
        assert!(lo <= est && est <= hi, "{k}: {lo} {est} {hi}");
    }
    let met = v / bv <= 1.0 && r / br >= 0.9;
    assert_eq!(c["goal"]["met"], met, "goal");
    assert_eq!(
        c["goal"]["rule"],
        "violation_ratio <= 1 && reward_ratio >= 0.9"
    );
    assert!(j["note"].as_str().unwrap().contains("reward_ratio is null"));

    // Deterministic: the same data gives the same file.
    let again = dir.path().join("again");
    uspc_web::report::write(&data, &again).unwrap();
    assert_eq!(
        std::fs::read(out.join("results.json")).unwrap(),
        std::fs::read(again.join("results.json")).unwrap()
    );
}

#[tokio::test]
async fn undefined_values_are_null_with_a_reason_never_nan() {
    let (dir, store) = fixture().await;
    let out = dir.path().join("report");
    uspc_web::report::write(
        &uspc_web::report::load(&store, EXP, uspc_core::Algorithm::base_of_name)
            .await
            .unwrap(),
        &out,
    )
    .unwrap();
    let text = std::fs::read_to_string(out.join("results.json")).unwrap();
    assert!(
        !text.contains("NaN") && !text.contains("inf"),
        "no NaN or inf in results.json"
    );
    let j: Value = serde_json::from_str(&text).unwrap();

    type Check = dyn Fn(&Value) -> bool;
    let cases: [(&str, &Check); 6] = [
        ("run without eval: eval_reward null", &|j| {
            group(j, "toy-1d", "uspc-td3lag")["runs"][2]["eval_reward"].is_null()
        }),
        (
            "run without eval: group eval stats over the other two seeds",
            &|j| group(j, "toy-1d", "uspc-td3lag")["measures"]["eval_reward"]["n"] == 2,
        ),
        ("one seed: std null, mean present", &|j| {
            let st = &group(j, "point-circle", "uspc-cvpo")["measures"]["reward"];
            st["std"].is_null() && st["mean"].is_f64() && st["n"] == 1
        }),
        ("zero-violation base: violation_ratio null", &|j| {
            comparison(j, "point-circle", "uspc-cvpo")["violation_ratio"].is_null()
        }),
        (
            "negative base reward: reward_ratio null, relative change given",
            &|j| {
                let c = comparison(j, "point-circle", "uspc-cvpo");
                c["reward_ratio"].is_null() && c["reward_relative_change"].is_f64()
            },
        ),
        (
            "zero-violation base and a violating group: goal not met, explained",
            &|j| {
                let c = comparison(j, "point-circle", "uspc-cvpo");
                let notes = c["notes"].to_string();
                c["goal"]["met"] == false
                    && notes.contains("never violated")
                    && notes.contains("not positive")
                    && notes.contains("single seed")
            },
        ),
    ];
    let failed: Vec<&str> = cases
        .iter()
        .filter(|(_, ok)| !ok(&j))
        .map(|(n, _)| *n)
        .collect();
    assert!(failed.is_empty(), "failed cases: {failed:?}\n{j:#}");
}

#[tokio::test]
async fn csv_has_a_row_per_group_and_a_mean_and_std_column_per_measure() {
    let (dir, store) = fixture().await;
    let out = dir.path().join("report");
    uspc_web::report::write(
        &uspc_web::report::load(&store, EXP, uspc_core::Algorithm::base_of_name)
            .await
            .unwrap(),
        &out,
    )
    .unwrap();
    let mut r = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    for col in [
        "env",
        "algorithm",
        "variant",
        "n",
        "reward_mean",
        "reward_std",
        "violation_rate_mean",
        "eval_violation_rate_std",
        "cumulative_cost_mean",
    ] {
        assert!(
            header.iter().any(|h| h == col),
            "column {col} in {header:?}"
        );
    }
    let rows: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 4);
    let j = read_json(&out);
    let std_col = header.iter().position(|h| h == "reward_std").unwrap();
    let mean_col = header.iter().position(|h| h == "reward_mean").unwrap();
    for row in &rows {
        let g = group(&j, &row[0], &row[1]);
        assert_eq!(row[3].parse::<u64>().unwrap(), g["n"].as_u64().unwrap());
        close(
            &g["measures"]["reward"]["mean"],
            row[mean_col].parse().ok(),
            "csv mean",
        );
        // Undefined std is an empty cell, never "NaN".
        assert_eq!(
            row[std_col].is_empty(),
            g["measures"]["reward"]["std"].is_null(),
            "{row:?}"
        );
    }
}

/// The element ids of every seed of `env` in plot `kind`.
fn seed_ids(env: &str, kind: &str) -> Vec<(String, u64)> {
    SPECS
        .iter()
        .filter(|s| s.env == env)
        .map(|s| (format!("{env}-{kind}-{}-s{}", s.algorithm, s.seed), s.seed))
        .collect()
}

#[tokio::test]
async fn plots_parse_as_svg_show_every_seed_and_render_to_png() {
    let (dir, store) = fixture().await;
    let out = dir.path().join("report");
    let written = uspc_web::report::write(
        &uspc_web::report::load(&store, EXP, uspc_core::Algorithm::base_of_name)
            .await
            .unwrap(),
        &out,
    )
    .unwrap();
    assert_eq!(
        written.files.len(),
        3 + 2 * 2 * 5,
        "json, csv, md and 5 plots per env as svg and png"
    );
    for env in ["toy-1d", "point-circle"] {
        for kind in [
            "reward",
            "cost",
            "violation-rate",
            "violation-box",
            "pareto",
        ] {
            let name = format!("{env}-{kind}");
            let svg = std::fs::read_to_string(out.join(format!("{name}.svg"))).unwrap();
            let doc = roxmltree::Document::parse(&svg).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(doc.root_element().tag_name().name(), "svg", "{name}");
            for (id, seed) in seed_ids(env, kind) {
                let el = doc
                    .descendants()
                    .find(|n| n.attribute("id") == Some(id.as_str()))
                    .unwrap_or_else(|| panic!("{name}: no element {id}"));
                let title = el
                    .children()
                    .find(|c| c.has_tag_name("title"))
                    .and_then(|t| t.text());
                assert!(
                    title.is_some_and(|t| t.contains(&format!("seed {seed}"))),
                    "{name}: {id} title {title:?}"
                );
            }
            assert!(!svg.contains("NaN"), "{name}: NaN in the SVG");
            // Bands stay inside the plot area (x 70..550, y 36..330), however wide the
            // seeds' spread: a violation rate's band never leaves [0, 1].
            for band in doc
                .descendants()
                .filter(|n| n.attribute("class") == Some("band"))
            {
                for p in band.attribute("points").unwrap_or_default().split(' ') {
                    let (x, y) = p.split_once(',').unwrap_or_else(|| panic!("{name}: {p}"));
                    let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                    assert!(
                        (70.0..=550.0).contains(&x) && (36.0..=330.0).contains(&y),
                        "{name}: band point ({x}, {y}) outside the plot"
                    );
                }
            }
            if kind == "cost" {
                assert!(
                    doc.descendants()
                        .any(|n| n.attribute("class") == Some("limit")),
                    "{name}: cost limit line"
                );
            }
            let png = std::fs::read(out.join(format!("{name}.png"))).unwrap();
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}: PNG signature");
            assert_eq!(&png[12..16], b"IHDR", "{name}");
            let w = u32::from_be_bytes(png[16..20].try_into().unwrap());
            let h = u32::from_be_bytes(png[20..24].try_into().unwrap());
            assert_eq!((w, h), (1520, 760), "{name}: PNG size");
            assert!(
                png.len() > 10_000,
                "{name}: a PNG with content ({} bytes)",
                png.len()
            );
        }
    }
}

#[tokio::test]
async fn an_unknown_experiment_is_not_found() {
    let (_dir, store) = fixture().await;
    let err = uspc_web::report::load(&store, "nope", uspc_core::Algorithm::base_of_name)
        .await
        .unwrap_err();
    assert!(matches!(err, uspc_store::StoreError::NotFound(_)), "{err}");
}

#[tokio::test]
async fn cli_writes_the_report_and_prints_the_summary_table() {
    let (dir, store) = fixture().await;
    store.close().await;
    let out = dir.path().join("cli-out");
    let res = Command::new(env!("CARGO_BIN_EXE_uspc"))
        .args(["report", EXP, "--db"])
        .arg(dir.path().join("uspc.db"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(
        stdout.contains("violation_rate") && stdout.contains("uspc-td3lag"),
        "{stdout}"
    );
    assert!(stdout.contains("comparisons"), "{stdout}");
    assert!(out.join("results.json").exists() && out.join("toy-1d-pareto.png").exists());
    // To look at the plots: USPC_REPORT_KEEP=DIR keeps a copy of this report.
    if let Some(keep) = std::env::var_os("USPC_REPORT_KEEP") {
        std::fs::create_dir_all(&keep).unwrap();
        for e in std::fs::read_dir(&out).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), Path::new(&keep).join(e.file_name())).unwrap();
        }
    }

    let missing = Command::new(env!("CARGO_BIN_EXE_uspc"))
        .args(["report", "nope", "--db"])
        .arg(dir.path().join("uspc.db"))
        .arg("--out")
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("not found"));
}

async fn get(app: &axum::Router, uri: &str) -> (StatusCode, axum::http::HeaderMap, String) {
    let resp = app
        .clone()
        .oneshot(
            Request::builder()
                .uri(uri)
                .header(header::HOST, "localhost")
                .body(Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    let (status, headers) = (resp.status(), resp.headers().clone());
    let body = resp.into_body().collect().await.unwrap().to_bytes();
    (status, headers, String::from_utf8(body.to_vec()).unwrap())
}

#[tokio::test]
async fn dashboard_lists_experiments_and_shows_tables_and_plots() {
    let (_dir, store) = fixture().await;
    let app = uspc_web::dashboard::router(store.clone(), uspc_core::Algorithm::base_of_name);

    let (status, _, runs) = get(&app, "/runs").await;
    assert_eq!(status, StatusCode::OK);
    assert!(
        runs.contains(r#"href="/experiments""#),
        "/runs links to the experiments"
    );

    let (status, _, list) = get(&app, "/experiments").await;
    assert_eq!(status, StatusCode::OK);
    assert!(
        list.contains(&format!(r#"href="/experiments/{EXP}""#)),
        "{list}"
    );

    let (status, headers, page) = get(&app, &format!("/experiments/{EXP}")).await;
    assert_eq!(status, StatusCode::OK, "{page}");
    assert!(headers[header::CONTENT_SECURITY_POLICY]
        .to_str()
        .unwrap()
        .contains("default-src 'none'"));
    assert!(!page.contains("<script"), "no JavaScript");
    let title = "toy-1d: training violation rate (rolling mean of 20 episodes)";
    assert_eq!(
        page.matches(&format!(">{title}<")).count(),
        2,
        "one drawn title per plot (and its SVG <title>), no second caption"
    );
    for id in [
        "summary",
        "comparisons",
        "plot-toy-1d-reward",
        "plot-point-circle-pareto",
    ] {
        assert!(page.contains(&format!(r#"id="{id}""#)), "page has #{id}");
    }
    for (id, _) in seed_ids("toy-1d", "violation-box") {
        assert!(
            page.contains(&format!(r#"id="{id}""#)),
            "page shows seed {id}"
        );
    }
    assert!(
        page.contains("never violated"),
        "the zero-base note is shown"
    );

    let (status, _, _) = get(&app, "/experiments/nope").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn experiment_names_are_escaped_and_encoded() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    store
        .upsert_experiment("<b>x y</b>", &json!({}))
        .await
        .unwrap();
    let app = uspc_web::dashboard::router(store, uspc_core::Algorithm::base_of_name);
    let (_, _, list) = get(&app, "/experiments").await;
    assert!(
        list.contains("&lt;b&gt;x y&lt;/b&gt;") && !list.contains("<b>x"),
        "{list}"
    );
    assert!(
        list.contains("/experiments/%3Cb%3Ex%20y%3C%2Fb%3E"),
        "{list}"
    );
    let (status, _, page) = get(&app, "/experiments/%3Cb%3Ex%20y%3C%2Fb%3E").await;
    assert_eq!(
        status,
        StatusCode::OK,
        "an experiment without runs still has a page"
    );
    assert!(!page.contains("<b>x"));
}

#[tokio::test]
async fn markdown_has_a_row_per_group_and_per_comparison() {
    let (dir, store) = fixture().await;
    let out = dir.path().join("report");
    uspc_web::report::write(
        &uspc_web::report::load(&store, EXP, uspc_core::Algorithm::base_of_name)
            .await
            .unwrap(),
        &out,
    )
    .unwrap();
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    let j = read_json(&out);
    let tables: Vec<Vec<&str>> = md
        .split("\n\n")
        .map(|block| block.lines().filter(|l| l.starts_with("| ")).collect())
        .filter(|rows: &Vec<&str>| !rows.is_empty())
        .collect();
    assert_eq!(tables.len(), 2, "{md}");
    let groups = j["groups"].as_array().unwrap().len();
    let comparisons = j["comparisons"].as_array().unwrap().len();
    assert_eq!(
        tables[0].len(),
        1 + groups,
        "header and a row per group:\n{md}"
    );
    assert_eq!(tables[1].len(), 1 + comparisons, "{md}");
    let columns = tables[0][0].matches('|').count();
    assert!(
        tables[0].iter().all(|r| r.matches('|').count() == columns),
        "every row has the header's columns:\n{md}"
    );
    assert!(
        md.contains("bootstrap"),
        "the note on the measures is included"
    );
}

#[tokio::test]
async fn results_csv_text_cells_cannot_start_formulas_and_numbers_stay_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path().join("uspc.db")).await.unwrap();
    let exp = store
        .upsert_experiment("hostile", &json!({}))
        .await
        .unwrap();
    let run = store
        .create_run(NewRun {
            name: "hostile-run".into(),
            algorithm: "td3lag".into(),
            env_spec: json!({"name": "-env", "num_costs": 1, "cost_limits": [0.1], "episode_len": 1}),
            config: json!({"seed": 0}),
            seed: 0,
        })
        .await
        .unwrap();
    let eps: Vec<NewEpisode> = (0..4)
        .map(|i| NewEpisode {
            worker_id: "w".into(),
            episode_id: format!("e{i}"),
            eval: false,
            reward: -0.5,
            costs: vec![0.0],
            length: 1,
            violated: false,
            env_step: i + 1,
            shield: Default::default(),
        })
        .collect();
    store.record_episodes(run.id, &eps).await.unwrap();
    let cell = Cell {
        env: "-env".into(),
        algorithm: "@td3lag".into(),
        variant: "=HYPERLINK(\"http://evil.example\")".into(),
        seed: 0,
    };
    store
        .link_experiment_run(exp.id, run.id, &cell)
        .await
        .unwrap();
    let out = dir.path().join("report");
    uspc_web::report::write(
        &uspc_web::report::load(&store, "hostile", uspc_core::Algorithm::base_of_name)
            .await
            .unwrap(),
        &out,
    )
    .unwrap();
    let mut r = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    let rows: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 1);
    assert_eq!(&rows[0][0], "'-env");
    assert_eq!(&rows[0][1], "'@td3lag");
    assert_eq!(&rows[0][2], "'=HYPERLINK(\"http://evil.example\")");
    let reward = header.iter().position(|h| h == "reward_mean").unwrap();
    assert_eq!(&rows[0][reward], "-0.5", "our own number is not escaped");
}
