//! Every dependency a crate of the workspace declares is named in that crate's code (its
//! `src/`, `tests/`, `benches/`, `examples/` and `build.rs`), as `cargo machete` checks: a
//! dependency nothing names is only build time. A crate linked for its side effect names
//! itself too (`use uspc_runtime as _;`).

use std::path::{Path, PathBuf};

const PARTS: &[&str] = &["src", "tests", "benches", "examples", "build.rs"];
const SECTIONS: &[&str] = &["dependencies", "dev-dependencies", "build-dependencies"];

fn rust_text(dir: &Path) -> String {
    let mut text = String::new();
    let mut stack: Vec<PathBuf> = PARTS.iter().map(|p| dir.join(p)).collect();
    while let Some(p) = stack.pop() {
        if p.is_dir() {
            for e in std::fs::read_dir(&p).expect("read_dir") {
                stack.push(e.expect("entry").path());
            }
        } else if p.is_file() && p.extension().is_some_and(|x| x == "rs") {
            // `build.rs` and the folders are optional; what a crate lacks is skipped.
            text.push_str(&std::fs::read_to_string(&p).expect("read"));
            text.push('\n');
        }
    }
    text
}

/// Whether `ident` occurs in `text` as a whole word.
fn names(text: &str, ident: &str) -> bool {
    let word = |c: Option<char>| c.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_');
    text.match_indices(ident).any(|(i, _)| {
        !word(text[..i].chars().next_back()) && !word(text[i + ident.len()..].chars().next())
    })
}

#[test]
fn every_declared_dependency_is_named_in_its_crates_code() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut dirs = vec![root.to_path_buf()];
    for e in std::fs::read_dir(root.join("crates")).expect("crates/") {
        dirs.push(e.expect("entry").path());
    }
    let mut unused = Vec::new();
    for dir in &dirs {
        let manifest: toml::Table = std::fs::read_to_string(dir.join("Cargo.toml"))
            .expect("Cargo.toml")
            .parse()
            .expect("TOML");
        let text = rust_text(dir);
        for section in SECTIONS {
            let deps = manifest.get(*section).and_then(|d| d.as_table());
            for name in deps.into_iter().flat_map(|d| d.keys()) {
                if !names(&text, &name.replace('-', "_")) {
                    unused.push(format!("{}: [{section}] {name}", dir.display()));
                }
            }
        }
    }
    assert!(dirs.len() >= 6, "the workspace's crates were found");
    assert!(unused.is_empty(), "declared but never named: {unused:#?}");
}

#[test]
fn names_matches_whole_words_only() {
    assert!(names("use tokio::net;", "tokio"));
    assert!(!names("use tokio_stream::x;", "tokio"));
    assert!(!names("my_serde_json", "serde_json"));
    assert!(names("uspc_runtime as _;", "uspc_runtime"));
}
