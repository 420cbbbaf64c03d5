#!/usr/bin/env bash
# The project's test command: formatting, lints, then every test (release-grade optimisation is
# configured for the test profile in Cargo.toml, so the learning smoke tests finish in seconds).
#
# Installs what the tests need and the machine lacks: Debian's Chromium for the dashboard's
# browser test, and the Python venvs (3.11 + gymnasium, 3.10 + safety-gymnasium) for the Python
# client's tests, which run against the `uspc` binary `cargo test` has just built.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
./scripts/ci/chromium.sh
cargo test --workspace --locked
./scripts/ci/python.sh target/debug/uspc
