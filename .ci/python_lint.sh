#!/usr/bin/env bash
# The Python files outside clients/python (bench/, build/, tests/ drivers and helpers): ruff check,
# ruff format --check and mypy --strict (.ci/ruff.toml, .ci/mypy.ini). House style: the bench
# scripts and test helpers are ruff and mypy --strict clean, like the client. The venv holds the
# pinned tools and the typed libraries the scripts use; torch, transformers, OpenVINO and
# Schemathesis are not installed (mypy sees them as Any).
#
#   MSG_LINT_VENV   the venv (default target/lint-venv; reused while its pins match)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="${MSG_LINT_VENV:-target/lint-venv}"
PINS=(ruff==0.17.8 mypy==2.5.0 numpy==2.4.6 pillow==13.0.0)

[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
if [ "$(cat "$VENV/pins" 2>/dev/null)" != "${PINS[*]}" ]; then
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-cache-dir --retries 5 "${PINS[@]}"
    echo "${PINS[*]}" >"$VENV/pins"
fi

mapfile -t files < <(git ls-files '*.py' | grep -v '^clients/')
[ ${#files[@]} -gt 0 ] || { echo "no Python files outside clients/ found" >&2; exit 1; }
echo "python lint: ${#files[@]} files; $("$VENV/bin/ruff" --version), $("$VENV/bin/mypy" --version)"
"$VENV/bin/ruff" check --config .ci/ruff.toml --no-cache "${files[@]}"
"$VENV/bin/ruff" format --check --config .ci/ruff.toml --no-cache "${files[@]}"
# One run: the scripts' names do not clash, and mypy_path finds the helpers they import.
"$VENV/bin/mypy" --config-file .ci/mypy.ini --cache-dir "$VENV/mypy-cache" "${files[@]}"
# The bench scripts' docstring examples (e.g. soak.py's calibration step) are their unit tests.
"$VENV/bin/python" -m doctest bench/soak.py
