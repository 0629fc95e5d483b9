#!/usr/bin/env bash
# Contract test: Schemathesis generates requests from the committed OpenAPI document
# (api/openapi.json) and sends them to a live server with every check on (Schemathesis 4
# runs them all by default; schemathesis.toml names the exceptions and why): no 5xx,
# documented status codes, content types, headers and bodies, schema-valid requests
# accepted and schema-violating ones refused, resources usable after creation and gone
# after deletion. Its stateful phase chains calls through the document's links.
#
#   MSG_SCHEMATHESIS_ENV   virtualenv to install Schemathesis into (default target/schemathesis-env)
#   MSG_SCHEMATHESIS_SEED  seed (default 1); MSG_SCHEMATHESIS_EXAMPLES  examples per operation (default 25)
#   MSG_SCHEMATHESIS_REPORT  folder for its JUnit report (default target/schemathesis-report)
#   extra arguments go to `schemathesis run`
set -euo pipefail
# shellcheck source=../curl/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/../curl/lib.sh"
HERE="$ROOT/tests/schemathesis"
require_shared

# Pinned, with the seed: the same version and seed send the same requests.
VERSION="${MSG_SCHEMATHESIS_VERSION:-4.32.5}"
ENV_DIR="${MSG_SCHEMATHESIS_ENV:-$ROOT/target/schemathesis-env}"
if python3 -c "import ensurepip, venv" 2>/dev/null; then
    [ -x "$ENV_DIR/bin/python" ] || python3 -m venv "$ENV_DIR"
    "$ENV_DIR/bin/pip" install --quiet --no-cache-dir --retries 5 "schemathesis==$VERSION"
    st() { "$ENV_DIR/bin/python" -m schemathesis.cli "$@"; }
else
    python3 -m pip install --quiet --no-cache-dir --retries 5 --target "$ENV_DIR/site" "schemathesis==$VERSION"
    st() { PYTHONPATH="$ENV_DIR/site" python3 -m schemathesis.cli "$@"; }
fi
st --version

# hooks.py assumes this server: aomsg mode, no detector, 16 boxes a frame at most.
start_server --in-memory --detector off --max-boxes 16 --max-sessions 100000
report="${MSG_SCHEMATHESIS_REPORT:-$ROOT/target/schemathesis-report}"
status=0
SCHEMATHESIS_HOOKS="$HERE/hooks.py" st --config-file "$HERE/schemathesis.toml" --no-color \
    run "$ROOT/api/openapi.json" --url "$BASE" \
    --seed "${MSG_SCHEMATHESIS_SEED:-1}" --max-examples "${MSG_SCHEMATHESIS_EXAMPLES:-25}" \
    --generation-database none --request-timeout 20 --workers 1 --report junit --report-dir "$report" "$@" || status=$?
[ "$status" -eq 0 ] || fail "schemathesis found contract failures (exit $status; its report is above)"
# A 5xx is a failure of its own check; the server must also not have logged an error.
if sed 's/\x1b\[[0-9;]*m//g' "$WORK/server.log" | grep -q ' ERROR '; then
    fail "the server logged errors during the run"
fi
log "ok: no failures"
