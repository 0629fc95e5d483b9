#!/usr/bin/env bash
# Soak test of `msg-server serve` (bench/soak.py has the details): every kind of client at
# once (multipart, NDJSON /stream, WebSocket, 50 SSE subscribers, a viewer poller, session
# churn, one model-boxes session) at 80% of the throughput a calibration measures first in
# the same run, for --minutes; per interval the server's RSS, open fds, frames/s, p50/p99
# latency and 5xx; exit status 1 when a target fails (RSS growth after the warm-up, p99
# drift, any 5xx, a lost or doubled frame). Extra arguments go to bench/soak.py.
#
#   bash bench/soak.sh                          # 60 min, real-size random weights
#   bash bench/soak.sh --tiny --minutes 5       # the fixture's tiny weights
#   bash bench/soak.sh --minutes 10 --interval 60 --out target/soak/run.json
#
# Weights: by default DINOv2-base + AoMSG-S-4 at the published shapes with random values,
# written once (about 390 MB) into $MSG_SOAK_WEIGHTS (default target/soak-weights);
# `--tiny` uses the fixture's tiny ones, `--dinov2 DIR --aomsg FILE` any others. The
# model-boxes session uses the fixture's tiny GroundingDINO (`--detector off`: none).
#
#   MSG_SERVER_BIN    binary (default target/release/msg-server when built, else target/debug/msg-server)
#   MSG_SHARED_DIR    fixtures and frames (default ../shared beside the repository)
#   MSG_REQUIRE_SHARED=1  fail instead of skipping when that folder is absent
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
if [ -n "${MSG_SERVER_BIN:-}" ]; then
    BIN="$MSG_SERVER_BIN"
elif [ -x "$ROOT/target/release/msg-server" ]; then
    BIN="$ROOT/target/release/msg-server"
else
    BIN="$ROOT/target/debug/msg-server"
fi
VIDEO=41069025
FIXTURE="$SHARED/fixtures/reference/$VIDEO"

if [ ! -d "$SHARED/fixtures" ]; then
    if [ -n "${MSG_REQUIRE_SHARED:-}" ]; then
        echo "FAIL [soak]: MSG_REQUIRE_SHARED is set but $SHARED has no fixtures/" >&2
        exit 1
    fi
    echo "[soak] skipping: needs the shared fixtures and frames at $SHARED" >&2
    exit 0
fi
[ -x "$BIN" ] || { echo "FAIL [soak]: no binary at $BIN (cargo build first)" >&2; exit 1; }

weights=(--random-weights "${MSG_SOAK_WEIGHTS:-$ROOT/target/soak-weights}")
args=()
for a in "$@"; do
    case "$a" in
        --tiny) weights=(--dinov2 "$FIXTURE/dinov2-tiny" --aomsg "$FIXTURE/aomsg-tiny/aomsg-tiny.pth") ;;
        --dinov2 | --dinov2=* | --random-weights | --random-weights=*) weights=(); args+=("$a") ;;
        *) args+=("$a") ;;
    esac
done

exec python3 "$ROOT/bench/soak.py" --bin "$BIN" "${weights[@]}" \
    --detector "$SHARED/fixtures/grounding-dino/$VIDEO/gdino-tiny" \
    --data "$SHARED/data/arkitscenes-minival/$VIDEO" --video "$VIDEO" \
    --minutes 60 --out "$ROOT/target/soak/soak.json" ${args[@]+"${args[@]}"}
