#!/usr/bin/env bash
# Bounded loopback load test (see loadtest.py); extra arguments go to it, e.g.
#   bash tests/load/loadtest.sh --sessions 32 --seconds 30 --queue-capacity 8
#   MSG_SERVER_BIN=target/release/msg-server bash tests/load/loadtest.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
BIN="${MSG_SERVER_BIN:-$ROOT/target/debug/msg-server}"
VIDEO=41069025
[ -d "$SHARED/fixtures" ] || { echo "skipping: needs the shared fixtures and data at $SHARED" >&2; exit 0; }
[ -x "$BIN" ] || { echo "FAIL: no binary at $BIN (cargo build first)" >&2; exit 1; }
FIXTURE="$SHARED/fixtures/reference/$VIDEO"
exec python3 "$ROOT/tests/load/loadtest.py" --bin "$BIN" \
    --dinov2 "$FIXTURE/dinov2-tiny" --aomsg "$FIXTURE/aomsg-tiny/aomsg-tiny.pth" \
    --data "$SHARED/data/arkitscenes-minival/$VIDEO" --video "$VIDEO" "$@"
