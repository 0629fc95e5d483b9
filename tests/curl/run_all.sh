#!/usr/bin/env bash
# Runs every curl test against live servers (each script starts its own); exits non-zero
# if any fails. Builds the debug binary first unless MSG_SERVER_BIN names one.
set -uo pipefail
DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$DIR/../.." && pwd)"
if [ -z "${MSG_SERVER_BIN:-}" ]; then
    # Built as `cargo test` builds it (dev-dependencies unify crate features), so right after
    # the test suite this compiles nothing.
    (cd "$ROOT" && cargo test --no-run --quiet) || exit 1
fi
failed=0
passed=0
for script in "$DIR"/*.sh; do
    case "$(basename "$script")" in lib.sh | run_all.sh) continue ;; esac
    if bash "$script"; then
        passed=$((passed + 1))
    else
        echo "curl test failed: $(basename "$script")" >&2
        failed=$((failed + 1))
    fi
done
echo "curl: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
