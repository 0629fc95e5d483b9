#!/usr/bin/env bash
# CI for the Python client (clients/python): a fresh venv under target/, the wheel built
# and installed with its extras, ruff, mypy --strict, and pytest against a live server.
#
#   MSG_SERVER_BIN        server binary for the live tests (default target/debug/msg-server)
#   MSG_SHARED            fixtures and data (default ../shared beside the repository)
#   MSG_REQUIRE_SHARED=1  live tests fail instead of skipping when either is missing
#   MSG_CLIENT_VENV       the venv (default target/client-venv; recreated each run)
#   PYTHON                interpreter for the venv (default python3; 3.9 or newer)
#
# Needs only PyPI (no model hub): the live tests use the fixture weights in ../shared.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
start=$(date +%s)
# Paths given relative to the caller's directory must survive the `cd` below.
for var in MSG_SERVER_BIN MSG_SHARED MSG_CLIENT_VENV; do
    if [ -n "${!var:-}" ]; then
        printf -v "$var" '%s' "$(realpath -m -- "${!var}")"
        export "${var?}"
    fi
done
VENV="${MSG_CLIENT_VENV:-$ROOT/target/client-venv}"
WORK="$ROOT/target/client-ci"
step() { echo "=== client: $* ($(( $(date +%s) - start ))s)"; }

step "fresh venv at ${VENV#"$ROOT"/}"
rm -rf "$VENV" "$WORK"
mkdir -p "$WORK"
"${PYTHON:-python3}" -m venv "$VENV"
PY="$VENV/bin/python"
"$PY" -m pip install --quiet --disable-pip-version-check --retries 5 --upgrade pip
"$PY" -m pip install --quiet --disable-pip-version-check --retries 5 \
    build ruff mypy pytest types-networkx types-tqdm

step "build the wheel (from a copy, so the source tree gets no build output)"
mkdir -p "$WORK/src"
tar -C "$HERE" --exclude=build --exclude=dist --exclude='*.egg-info' --exclude=__pycache__ \
    --exclude=.pytest_cache --exclude=.mypy_cache --exclude=.ruff_cache -cf - . | tar -C "$WORK/src" -xf -
"$PY" -m build --wheel --outdir "$WORK/dist" "$WORK/src" >"$WORK/build.log" 2>&1 \
    || { tail -n 40 "$WORK/build.log"; exit 1; }
wheel="$(ls "$WORK"/dist/msg_client-*.whl)"
echo "built ${wheel#"$ROOT"/}"

step "install the wheel with its extras (runtime deps from PyPI)"
"$PY" -m pip install --quiet --disable-pip-version-check --retries 5 "${wheel}[all]"
"$VENV/bin/msg-client" --version

cd "$HERE"
step "ruff check, ruff format --check"
"$VENV/bin/ruff" check --no-cache .
"$VENV/bin/ruff" format --check --no-cache .

step "mypy --strict (package and tests)"
"$VENV/bin/mypy" --strict --cache-dir "$WORK/mypy-cache" src tests

step "pytest (unit tests, then the live server tests)"
# The installed wheel is what the tests import (src/ is not on the path).
"$PY" -m pytest -p no:cacheprovider -q -rs --durations=8 tests
step "done"
