#!/usr/bin/env bash
# Python client tests on both supported stacks:
#   .cache/python/.venv-py311  the machine's python3 (3.11) + the latest gymnasium
#   .cache/python/.venv-py310  pyenv's 3.10.13 + safety-gymnasium 1.0.0 (gymnasium 0.28.1,
#                              mujoco 2.3.3, numpy < 1.24), which does not import on 3.11
#
#   scripts/ci/python.sh [PATH/TO/uspc]     # or USPC_BIN=PATH/TO/uspc scripts/ci/python.sh
#
# The server binary (first argument, else $USPC_BIN) enables the integration tests, which start
# `uspc serve` on free loopback ports; without it they are skipped (and say so). Idempotent:
# a venv whose requirements are unchanged only gets the package itself reinstalled.
# PY311 / PY310 override the interpreters; USPC_PY_STACKS="311" (or "310") runs one stack;
# USPC_PY_SETUP_ONLY=1 only builds the venvs (the test script does that while cargo compiles).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
PKG="$ROOT/clients/python"
CACHE="$ROOT/.cache/python"
mkdir -p "$CACHE"

if [[ $# -ge 1 && -n "$1" ]]; then
  USPC_BIN="$1"
fi
if [[ -n "${USPC_BIN:-}" ]]; then
  [[ -x "$USPC_BIN" ]] || { echo "python.sh: USPC_BIN=$USPC_BIN is not an executable" >&2; exit 2; }
  USPC_BIN="$(cd "$(dirname "$USPC_BIN")" && pwd)/$(basename "$USPC_BIN")"
  export USPC_BIN
else
  echo "python.sh: no server binary (argument or USPC_BIN): integration tests will be skipped" >&2
fi

GRPC_TOOLS="grpcio-tools==1.85.1"
# Ray (the package's `ray` extra, pinned in pyproject.toml) on 3.11 only: tests/test_ray.py
# skips, saying so, where it is not installed. tensorboard: its event reader reads back what
# `uspc export --tensorboard` writes (tests/test_tensorboard_export.py).
# The `video` extra (PyAV, PyOpenGL; pinned in pyproject.toml) on both: its encoder tests run
# on 3.11 too, the recording tests (MuJoCo rendering) on 3.10's Safety-Gymnasium, with the
# headless GL that scripts/ci/gl.sh installs before the tests.
REQ_311=("gymnasium" "pytest" "pyyaml" "tensorboard==2.22.0" "$GRPC_TOOLS" "$PKG[ray,video]")
REQ_310=("safety-gymnasium==1.0.0" "pytest" "$GRPC_TOOLS" "$PKG[video]")

PYENV_DIR="$( (command -v pyenv >/dev/null 2>&1 && pyenv root) || echo "${PYENV_ROOT:-$HOME/.pyenv}")"

# A Python of version $1 (e.g. 3.11) with a working venv module, else nothing.
usable() {
  "$2" -c "import sys, venv, ensurepip; sys.exit(0 if '%d.%d' % sys.version_info[:2] == '$1' else 1)" \
    >/dev/null 2>&1
}

find_py311() {
  if [[ -n "${PY311:-}" ]]; then echo "$PY311"; return; fi
  local c
  for c in python3 "$PYENV_DIR"/versions/3.11.*/bin/python python3.11; do
    if usable 3.11 "$c"; then echo "$c"; return; fi
  done
  echo "python.sh: no Python 3.11 with venv (python3, pyenv 3.11.x or python3.11)" >&2; exit 2
}

find_py310() {
  if [[ -n "${PY310:-}" ]]; then echo "$PY310"; return; fi
  local c
  for c in "$PYENV_DIR/versions/3.10.13/bin/python" "$PYENV_DIR"/versions/3.10.*/bin/python python3.10; do
    if usable 3.10 "$c"; then echo "$c"; return; fi
  done
  echo "python.sh: no Python 3.10 with venv (pyenv 3.10.13 or python3.10)" >&2; exit 2
}

# setup_venv NAME PYTHON REQUIREMENTS...
setup_venv() {
  local name="$1" py="$2"; shift 2
  local venv="$CACHE/.venv-$name" stamp want
  want="$("$py" -c 'import sys; print(sys.version)')|$*|$(sha256sum "$PKG/pyproject.toml" | cut -d' ' -f1)"
  stamp="$venv/.uspc-stamp"
  if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
    echo "== $name: creating $venv with $("$py" --version 2>&1)"
    rm -rf "$venv"
    "$py" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip setuptools wheel
    "$venv/bin/python" -m pip install -q --disable-pip-version-check "$PKG" "$@"
    echo "$want" > "$stamp"
  fi
  # The package itself, always (its code changes without its requirements changing).
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation \
    --force-reinstall "$PKG"
  rm -rf "$PKG/build" "$PKG"/*.egg-info
  "$venv/bin/python" -m pip freeze --disable-pip-version-check 2>/dev/null \
    | grep -iE '^(grpcio|grpcio-tools|protobuf|numpy|gymnasium|safety-gymnasium|mujoco|pytest|ray|av|pyopengl|uspc-client)[=@ ]' \
    | sed "s/^/   $name: /"
}

run_tests() {
  local name="$1" venv="$CACHE/.venv-$1"
  echo "== $name: pytest clients/python/tests"
  # From the tests folder, so `uspc_client` is the installed package, not the source tree.
  # The Ray tests start Ray runtimes from the test process: in their own process, apart from
  # the threads, channels and servers the other tests leave behind (inside one process their
  # raylet twice failed to start in the full suite, never alone).
  (cd "$PKG/tests" && "$venv/bin/python" -m pytest -p no:cacheprovider -q -rs \
      --ignore=test_ray.py . && "$venv/bin/python" -m pytest -p no:cacheprovider -q -rs test_ray.py)
}

STACKS="${USPC_PY_STACKS:-311 310}"
status=0
for s in $STACKS; do
  case "$s" in
    311) py="$(find_py311)"; setup_venv py311 "$py" "${REQ_311[@]}" ;;
    310) py="$(find_py310)"; setup_venv py310 "$py" "${REQ_310[@]}" ;;
    *) echo "python.sh: unknown stack $s" >&2; exit 2 ;;
  esac
done
if [[ "${USPC_PY_SETUP_ONLY:-0}" == "1" ]]; then
  exit 0
fi
# Headless GL (EGL, OSMesa) for the 3.10 stack's recording tests: apt, so here (after test.sh
# has waited for chromium.sh's apt) rather than in the setup that runs beside it.
if [[ " $STACKS " == *" 310 "* ]]; then
  "$ROOT/scripts/ci/gl.sh" || echo "python.sh: installing headless GL failed (scripts/ci/gl.sh): the video recording tests will fail" >&2
fi
for s in $STACKS; do
  run_tests "py$s" || status=1
done
exit "$status"
