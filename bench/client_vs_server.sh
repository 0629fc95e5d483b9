#!/usr/bin/env bash
# Frames/s through the Python client next to `msg-server bench --what server`, same machine,
# same weights' shapes (DINOv2-base + AoMSG-S-4, random values, as bench/soak.py writes them):
#  1. `msg-server bench --what server --sessions S`: the server's own HTTP clients (one frame a
#     request, S sessions at once), acknowledged frames/s;
#  2. the Python client's `session.stream` (one session over /ws, 8 frames in flight) of the
#     first N frames of an ARKitScenes video in ../shared against `msg-server serve` with those
#     weights, timed from the first frame sent to the last one applied.
#
#   bash bench/client_vs_server.sh [--frames 64] [--sessions 1,16]
#
#   MSG_SERVER_BIN   binary (default target/release/msg-server when built, else target/debug)
#   MSG_CLIENT_VENV  a venv with msg-client installed (default target/client-venv, as
#                    clients/python/ci.sh makes it; made here when missing)
#   MSG_SHARED_DIR   fixtures and frames (default ../shared beside the repository)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
FRAMES=64
SESSIONS=1,16
while [ $# -gt 0 ]; do
    case "$1" in
        --frames) FRAMES="$2"; shift 2 ;;
        --sessions) SESSIONS="$2"; shift 2 ;;
        *) echo "unknown argument $1" >&2; exit 2 ;;
    esac
done
if [ -n "${MSG_SERVER_BIN:-}" ]; then BIN="$MSG_SERVER_BIN"
elif [ -x "$ROOT/target/release/msg-server" ]; then BIN="$ROOT/target/release/msg-server"
else BIN="$ROOT/target/debug/msg-server"; fi
[ -x "$BIN" ] || { echo "no binary at $BIN (cargo build first)" >&2; exit 1; }
SOURCE="$SHARED/data/arkitscenes-minival/41069025/41069025_frames/lowres_wide"
[ -d "$SOURCE" ] || { echo "needs the frames at $SOURCE" >&2; exit 1; }
VENV="${MSG_CLIENT_VENV:-$ROOT/target/client-venv}"
if [ ! -x "$VENV/bin/msg-client" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --retries 5 "$ROOT/clients/python"
fi
WORK="$(mktemp -d)"
server_pid=""
cleanup() {
    [ -z "$server_pid" ] || kill "$server_pid" 2>/dev/null || true
    rm -rf "$WORK"
}
trap cleanup EXIT

weights="$ROOT/target/soak-weights"
read -r DINOV2 AOMSG < <(python3 -c "
import sys; sys.path.insert(0, '$ROOT/bench'); sys.dont_write_bytecode = True
import soak; print(*soak.ensure_random_weights('$weights'))")

echo "== CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; binary ${BIN#"$ROOT"/}"
IFS=, read -ra session_counts <<<"$SESSIONS"
for s in "${session_counts[@]}"; do
    echo "== msg-server bench --what server --sessions $s --server-frames $FRAMES"
    "$BIN" bench --what server --sessions "$s" --server-frames "$FRAMES" 2>/dev/null \
        | python3 -c "
import json, sys
def rows(v):
    if isinstance(v, dict):
        if 'frames_per_s' in v and 'sessions' in v:
            yield v
        for x in v.values():
            yield from rows(x)
    elif isinstance(v, list):
        for x in v:
            yield from rows(x)
found = list(rows(json.load(sys.stdin)))
for r in found:
    print(f\"server bench: {r['sessions']} sessions, {r['frames_per_s']:.1f} frames/s acknowledged, p50 {r['latency_ms_p50']:.0f} ms\")
sys.exit(0 if found else 1)
" || echo "(bench printed no server row)"
done

mkdir -p "$WORK/frames"
find "$SOURCE" -maxdepth 1 -name '*.png' | sort | head -n "$FRAMES" | while read -r f; do
    ln -s "$f" "$WORK/frames/"
done
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$BIN" serve --host 127.0.0.1 --port "$port" --dinov2 "$DINOV2" --aomsg "$AOMSG" --data-dir "$WORK/data" \
    --detector off >"$WORK/server.log" 2>&1 &
server_pid=$!
for _ in $(seq 600); do
    curl -sf "http://127.0.0.1:$port/ready" >/dev/null 2>&1 && break
    kill -0 "$server_pid" 2>/dev/null || { tail -20 "$WORK/server.log"; exit 1; }
    sleep 0.5
done
n=$(find "$WORK/frames" -maxdepth 1 -name '*.png' | wc -l)
echo "== msg_client: session.stream($n frames of 41069025, window 8) against msg-server serve"
"$VENV/bin/python" - "$port" "$WORK/frames" <<'EOF'
import sys
import time
from pathlib import Path

from msg_client import Client

port, folder = sys.argv[1:]
session = Client(f"http://127.0.0.1:{port}").create_session()
images = sorted(Path(folder).glob("*.png"))
started = time.monotonic()
acked = sum(1 for ack in session.stream(images, window=8) if ack.delta is not None)
seconds = time.monotonic() - started
print(f"client stream: {acked} of {len(images)} frames applied in {seconds:.2f} s: {acked / seconds:.1f} frames/s")
EOF
