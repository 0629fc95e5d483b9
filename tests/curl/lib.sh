#!/usr/bin/env bash
# Shared by the curl tests (sourced): finds the repository, ../shared and the binary,
# starts a live `msg-server serve` on a free port and stops it on exit.
#
#   MSG_SERVER_BIN   binary to run (default target/debug/msg-server)
#   MSG_SERVE_BIN    binary for `serve` only, when it differs (default MSG_SERVER_BIN)
#   MSG_SHARED_DIR   fixtures and data (default ../shared beside the repository)
#   MSG_REQUIRE_SHARED=1  fail instead of skipping when the shared folder is absent

set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
BIN="${MSG_SERVER_BIN:-$ROOT/target/debug/msg-server}"
SERVE_BIN="${MSG_SERVE_BIN:-$BIN}"
VIDEO=41069025
FIXTURE="$SHARED/fixtures/reference/$VIDEO"
DATA="$SHARED/data/arkitscenes-minival/$VIDEO"
DINOV2="$FIXTURE/dinov2-tiny"
AOMSG="$FIXTURE/aomsg-tiny/aomsg-tiny.pth"
DETECTOR="$SHARED/fixtures/grounding-dino/$VIDEO/gdino-tiny"
# Servers run without a detector unless a test names one (`start_server --detector DIR`):
# the default would fetch the hub weights.
export MSG_DETECTOR="${MSG_DETECTOR:-off}"
WORK="$(mktemp -d)"
SERVER_PID=""
BASE=""

cleanup() {
    if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
        kill "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
    fi
    rm -rf "$WORK"
}
trap cleanup EXIT

log() { echo "[$(basename "$0")] $*" >&2; }

fail() {
    echo "FAIL [$(basename "$0")]: $*" >&2
    if [ -f "$WORK/server.log" ]; then
        echo "--- server log (last 30 lines) ---" >&2
        tail -n 30 "$WORK/server.log" >&2
    fi
    exit 1
}

require_shared() {
    if [ ! -d "$SHARED/fixtures" ]; then
        if [ -n "${MSG_REQUIRE_SHARED:-}" ]; then
            fail "MSG_REQUIRE_SHARED is set but $SHARED has no fixtures/"
        fi
        log "skipping: needs the shared fixtures and data at $SHARED"
        exit 0
    fi
    [ -x "$BIN" ] || fail "no binary at $BIN (run cargo build first)"
}

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# start_server [extra serve flags...]: starts the server and waits until /ready is 200.
start_server() {
    local port
    port="$(free_port)"
    BASE="http://127.0.0.1:$port"
    "$SERVE_BIN" serve --host 127.0.0.1 --port "$port" --dinov2 "$DINOV2" --aomsg "$AOMSG" --data-dir "$WORK/data" "$@" >"$WORK/server.log" 2>&1 &
    SERVER_PID=$!
    local waited=0
    until [ "$(curl -s -o /dev/null -w '%{http_code}' "$BASE/ready")" = "200" ]; do
        kill -0 "$SERVER_PID" 2>/dev/null || fail "server exited before it was ready"
        [ "$waited" -lt 600 ] || fail "server not ready after 60 s"
        sleep 0.1
        waited=$((waited + 1))
    done
    log "server ready at $BASE"
}

# json_field FILE EXPR: prints a value from a JSON file (python expression on `d`).
json_field() {
    python3 -c 'import json, sys; d = json.load(open(sys.argv[1])); print(eval(sys.argv[2]))' "$1" "$2"
}

# expect_error STATUS ERROR_TYPE CURL_ARGS...: the request answers STATUS with a JSON
# body {"error": ..., "error_type": ERROR_TYPE}.
expect_error() {
    local want_status="$1" want_type="$2"
    shift 2
    local status rc=0
    # A refused upload may be answered before the server has read all of it, which then
    # closes the connection: curl exits non-zero (55/56) although the answer arrived. Under
    # `set -e` that ended the script without a word; the answer is what is checked. When the
    # close cuts curl's send short it reports status 000 even so: the status line it received
    # is then read from the dumped headers.
    rm -f "$WORK/error.headers"
    status="$(curl -s -D "$WORK/error.headers" -o "$WORK/error.json" -w '%{http_code}' "$@")" || rc=$?
    if [ "$status" = "000" ] && [ -s "$WORK/error.headers" ]; then
        status="$(awk '{ sub(/\r$/, "") } toupper($1) ~ /^HTTP\// { code = $2 } END { print code }' "$WORK/error.headers")"
    fi
    [ "$status" = "$want_status" ] || fail "expected $want_status $want_type, got $status (curl exit $rc): $(cat "$WORK/error.json")"
    python3 - "$WORK/error.json" "$want_type" <<'PY' || fail "bad error body for $want_type: $(cat "$WORK/error.json")"
import json, sys
body = json.load(open(sys.argv[1]))
assert body["error_type"] == sys.argv[2], body
assert isinstance(body["error"], str) and body["error"], body
PY
    log "ok: $want_status $want_type"
}

# create_session JSON: prints the new session id.
create_session() {
    local status
    status="$(curl -s -o "$WORK/session.json" -w '%{http_code}' -X POST "$BASE/v1/sessions" -H 'Content-Type: application/json' -d "$1")"
    [ "$status" = "201" ] || fail "create session: $status $(cat "$WORK/session.json")"
    json_field "$WORK/session.json" 'd["id"]'
}
