#!/usr/bin/env bash
# The project's test command: formatting, lints, then every test (release-grade optimisation is
# configured for the test profile in Cargo.toml, so the learning smoke tests finish in seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
cargo test --workspace --locked
