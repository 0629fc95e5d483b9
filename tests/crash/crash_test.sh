#!/usr/bin/env bash
# Crash test against the real binary: SIGKILLs `msg-server serve` at random points of a
# stream of real frames (at least 5 kills), restarts it on the same --data-dir, and checks
# the final graph equals an uninterrupted run (see crash_test.py for the client rule).
#
#   MSG_SERVER_BIN   binary (default target/debug/msg-server; build it first)
#   MSG_SHARED_DIR   fixtures and data (default ../shared beside the repository)
#   CRASH_FRAMES, CRASH_KILLS, CRASH_SEED   stream length, kills, seed
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
BIN="${MSG_SERVER_BIN:-$ROOT/target/debug/msg-server}"
VIDEO=41069025
if [ ! -d "$SHARED/fixtures" ]; then
    [ -z "${MSG_REQUIRE_SHARED:-}" ] || { echo "FAIL: MSG_REQUIRE_SHARED is set but $SHARED has no fixtures/" >&2; exit 1; }
    echo "skipping: needs the shared fixtures and data at $SHARED" >&2
    exit 0
fi
[ -x "$BIN" ] || { echo "FAIL: no binary at $BIN (cargo build first)" >&2; exit 1; }
FIXTURE="$SHARED/fixtures/reference/$VIDEO"
seed_args=()
[ -z "${CRASH_SEED:-}" ] || seed_args=(--seed "$CRASH_SEED")
exec python3 "$ROOT/tests/crash/crash_test.py" --bin "$BIN" \
    --dinov2 "$FIXTURE/dinov2-tiny" --aomsg "$FIXTURE/aomsg-tiny/aomsg-tiny.pth" \
    --data "$SHARED/data/arkitscenes-minival/$VIDEO" --video "$VIDEO" \
    --frames "${CRASH_FRAMES:-30}" --kills "${CRASH_KILLS:-6}" "${seed_args[@]}"
