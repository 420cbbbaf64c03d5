#!/usr/bin/env bash
# The project's test command: formatting, lints, then every test (release-grade optimisation is
# configured for the test profile in Cargo.toml, so the learning smoke tests finish in seconds).
#
# Installs what the tests need and the machine lacks: Debian's Chromium for the dashboard's
# browser test, and the Python venvs (3.11 + gymnasium, 3.10 + safety-gymnasium) for the Python
# client's tests, which run against the `uspc` binary `cargo test` has just built. Both installs
# run in the background while cargo compiles, and are waited for before their tests.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .cache
./scripts/ci/chromium.sh > .cache/chromium-install.log 2>&1 &
chromium_pid=$!
USPC_PY_SETUP_ONLY=1 ./scripts/ci/python.sh > .cache/python-setup.log 2>&1 &
python_pid=$!
wait_for() {
  if ! wait "$1"; then
    echo "test.sh: $2 failed:" >&2
    cat "$3" >&2
    exit 1
  fi
}

# Where CI's minutes go: each phase's end, in seconds since the start.
phase() { echo "test.sh: $1 done at ${SECONDS}s" >&2; }

cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
phase clippy
cargo test --workspace --locked --no-run
phase "test build"
wait_for "$chromium_pid" "installing chromium" .cache/chromium-install.log
cargo test --workspace --locked
phase "Rust tests"
wait_for "$python_pid" "setting up the Python venvs" .cache/python-setup.log
phase "Python setup"
./scripts/ci/python.sh target/debug/uspc
phase "Python tests"
