//! Architecture invariants: each library crate of the workspace depends only on what its
//! layer needs. Checked twice: on the resolved dependency graph in Cargo.lock (so a
//! transitive dependency that drags in tokio fails too; the lock does not tell dev-
//! dependencies apart, so those count as well) and on the crate's sources (so a path that
//! names a crate reached some other way fails; comments are not code and may name them).

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// One layer: the crate, a dependency its walk must reach (a check that the walk works),
/// the crates it must not depend on, and the source paths it must not name.
struct Layer {
    krate: &'static str,
    reaches: &'static str,
    forbidden_crates: &'static [&'static str],
    forbidden_text: &'static [&'static str],
}

const LAYERS: &[Layer] = &[
    Layer {
        // Everything that learns, with no network, database, async code or process settings.
        krate: "uspc-core",
        reaches: "candle-core",
        forbidden_crates: &[
            "tokio",
            "tonic",
            "axum",
            "hyper",
            "sqlx",
            "reqwest",
            "prost",
            "tower",
            "uspc-store",
            "uspc-wal",
            "uspc-web",
            "uspc-server",
        ],
        forbidden_text: &[
            "tokio::",
            "tonic::",
            "axum::",
            "hyper::",
            "sqlx::",
            "prost::",
            "tower::",
            "global_allocator",
            "set_var(",
        ],
    },
    Layer {
        // SQLite, no learning and no network; tokio only through sqlx and a sleep.
        krate: "uspc-store",
        reaches: "sqlx",
        forbidden_crates: &[
            "candle-core",
            "tonic",
            "axum",
            "hyper",
            "reqwest",
            "prost",
            "uspc-core",
            "uspc-wal",
            "uspc-web",
            "uspc-server",
        ],
        forbidden_text: &[
            "tokio::runtime",
            "tokio::task",
            "tokio::spawn",
            "tokio::sync",
            "tokio::net",
            "candle_core",
            "uspc_core",
        ],
    },
    Layer {
        // Files and checksums: no async runtime, database, network or learning.
        krate: "uspc-wal",
        reaches: "crc32fast",
        forbidden_crates: &[
            "tokio",
            "sqlx",
            "candle-core",
            "tonic",
            "axum",
            "hyper",
            "prost",
            "uspc-core",
            "uspc-store",
            "uspc-web",
            "uspc-server",
        ],
        forbidden_text: &[
            "tokio::",
            "sqlx::",
            "candle_core",
            "uspc_core",
            "uspc_store",
        ],
    },
    Layer {
        // Pages and plots from stored rows: no candle, gRPC or learning core.
        krate: "uspc-web",
        reaches: "maud",
        forbidden_crates: &[
            "candle-core",
            "tonic",
            "prost",
            "uspc-core",
            "uspc-wal",
            "uspc-server",
        ],
        forbidden_text: &[
            "candle_core",
            "tonic::",
            "prost::",
            "uspc_core::",
            "uspc_server",
        ],
    },
    Layer {
        // Event files from stored rows: no candle, network or learning core.
        krate: "uspc-export",
        reaches: "crc",
        forbidden_crates: &[
            "candle-core",
            "tonic",
            "axum",
            "hyper",
            "uspc-core",
            "uspc-wal",
            "uspc-web",
            "uspc-server",
        ],
        forbidden_text: &[
            "candle_core",
            "tonic::",
            "axum::",
            "tokio::net",
            "uspc_core",
            "uspc_server",
            "uspc_web",
        ],
    },
    Layer {
        // The service: everything below it, but not the binary's jobs (anyhow, which some
        // dependencies use, only by name in its sources).
        krate: "uspc-server",
        reaches: "tonic",
        forbidden_crates: &["uspc", "indicatif", "tracing-subscriber"],
        forbidden_text: &["uspc::", "anyhow::"],
    },
];

/// Dependency names of every package in Cargo.lock (entries write "name" or "name version").
fn lock_graph() -> HashMap<String, Vec<String>> {
    let lock = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.lock"))
        .expect("Cargo.lock");
    let lock: toml::Table = lock.parse().expect("Cargo.lock is TOML");
    let mut deps: HashMap<String, Vec<String>> = HashMap::new();
    for p in lock["package"].as_array().expect("packages") {
        let name = p["name"].as_str().expect("name").to_string();
        let ds = p
            .get("dependencies")
            .and_then(|d| d.as_array())
            .into_iter()
            .flatten()
            .filter_map(|x| x.as_str())
            .map(|s| s.split(' ').next().unwrap_or(s).to_string());
        deps.entry(name).or_default().extend(ds);
    }
    deps
}

fn reachable(deps: &HashMap<String, Vec<String>>, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![from.to_string()];
    while let Some(n) = stack.pop() {
        if seen.insert(n.clone()) {
            stack.extend(deps.get(&n).cloned().unwrap_or_default());
        }
    }
    seen.remove(from);
    seen
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(p) = stack.pop() {
        for e in std::fs::read_dir(&p).expect("read_dir") {
            let path = e.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|x| x == "rs") {
                out.push(path);
            }
        }
    }
    out
}

#[test]
fn every_layer_depends_on_no_crate_above_or_beside_it() {
    let deps = lock_graph();
    for layer in LAYERS {
        let seen = reachable(&deps, layer.krate);
        assert!(
            seen.contains(layer.reaches),
            "{}: the walk finds its real dependency {}",
            layer.krate,
            layer.reaches
        );
        let bad: Vec<_> = seen
            .iter()
            .filter(|n| layer.forbidden_crates.contains(&n.as_str()))
            .collect();
        assert!(bad.is_empty(), "{} pulls in {bad:?}", layer.krate);
    }
}

#[test]
fn no_layer_names_what_it_must_not_depend_on() {
    for layer in LAYERS {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("crates")
            .join(layer.krate)
            .join("src");
        let files = rust_files(&src);
        assert!(files.len() >= 2, "{}: sources found", layer.krate);
        for path in files {
            // Code only: docs may name the layers around a crate.
            let text: String = std::fs::read_to_string(&path)
                .expect("read")
                .lines()
                .filter(|l| !l.trim_start().starts_with("//"))
                .collect::<Vec<_>>()
                .join("\n");
            for needle in layer.forbidden_text {
                assert!(
                    !text.contains(needle),
                    "{}: {} mentions {needle}",
                    layer.krate,
                    path.display()
                );
            }
        }
    }
}
