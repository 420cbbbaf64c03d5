//! Architecture invariant: the learning core does no networking, database or async work.
//! Checked on the resolved dependency graph in Cargo.lock, so a transitive dependency that
//! drags in tokio fails this test too.

use std::collections::{BTreeSet, HashMap};

const FORBIDDEN: &[&str] = &[
    "tokio", "tonic", "axum", "hyper", "sqlx", "reqwest", "prost", "tower",
];

#[test]
fn uspc_core_depends_on_no_network_database_or_async_crate() {
    let lock = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.lock"))
        .expect("Cargo.lock");
    let lock: toml::Table = lock.parse().expect("Cargo.lock is TOML");
    let packages = lock["package"].as_array().expect("packages");
    // name -> dependency names (lock entries write "name" or "name version").
    let mut deps: HashMap<String, Vec<String>> = HashMap::new();
    for p in packages {
        let name = p["name"].as_str().expect("name").to_string();
        let ds: Vec<String> = p
            .get("dependencies")
            .and_then(|d| d.as_array())
            .map(|d| {
                d.iter()
                    .filter_map(|x| x.as_str())
                    .map(|s| s.split(' ').next().unwrap_or(s).to_string())
                    .collect()
            })
            .unwrap_or_default();
        deps.entry(name).or_default().extend(ds);
    }
    let mut seen = BTreeSet::new();
    let mut stack = vec!["uspc-core".to_string()];
    while let Some(n) = stack.pop() {
        if seen.insert(n.clone()) {
            stack.extend(deps.get(&n).cloned().unwrap_or_default());
        }
    }
    assert!(
        seen.contains("candle-core"),
        "the walk found the core's real dependencies"
    );
    let bad: Vec<_> = seen
        .iter()
        .filter(|n| FORBIDDEN.contains(&n.as_str()))
        .collect();
    assert!(bad.is_empty(), "uspc-core pulls in {bad:?}");
}

#[test]
fn core_sources_do_not_name_service_crates() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/crates/uspc-core/src");
    let mut stack = vec![std::path::PathBuf::from(root)];
    let mut files = 0;
    while let Some(p) = stack.pop() {
        for e in std::fs::read_dir(&p).expect("read_dir") {
            let path = e.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|x| x == "rs") {
                files += 1;
                let text = std::fs::read_to_string(&path).expect("read");
                for krate in FORBIDDEN {
                    assert!(
                        !text.contains(&format!("{krate}::")),
                        "{} mentions {krate}::",
                        path.display()
                    );
                }
            }
        }
    }
    assert!(files > 5);
}
