#!/usr/bin/env bash
# The system routes and the error answers of a live server, with curl only: each error has
# its status and a JSON body {"error", "error_type"}.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
require_shared

start_server --max-body-bytes 100000 --max-pixels 40000 --max-boxes 2 --max-sessions 2
FRAME="$DATA/${VIDEO}_frames/lowres_wide/${VIDEO}_589.877.png"

# System routes.
[ "$(curl -s "$BASE/health" | python3 -c 'import json,sys; print(json.load(sys.stdin)["status"])')" = "ok" ] || fail "/health"
curl -s "$BASE/info" > "$WORK/info.json"
[ "$(json_field "$WORK/info.json" 'd["mode"]')" = "aomsg" ] || fail "/info mode"
[ "$(json_field "$WORK/info.json" 'd["limits"]["max_boxes"]')" = "2" ] || fail "/info limits"
[ "$(json_field "$WORK/info.json" 'd["model"]["output_dim"] > 0')" = "True" ] || fail "/info model"
curl -s "$BASE/metrics" > "$WORK/metrics.txt"
for m in msg_request_duration_seconds_bucket msg_queue_depth msg_batch_size_bucket msg_model_frames_total msg_sessions; do
    grep -q "^$m" "$WORK/metrics.txt" || fail "/metrics lacks $m"
done
[ "$(curl -s -o /dev/null -w '%{http_code}' "$BASE/v1/openapi.json")" = "200" ] || fail "openapi"
log "ok: health, info, metrics, openapi"

ID="$(create_session '{"box_source": "ground_truth"}')"
URL="$BASE/v1/sessions/$ID/frames"

expect_error 404 session_not_found "$BASE/v1/sessions/no-such-session"
expect_error 404 session_not_found -X POST "$BASE/v1/sessions/no-such-session/frames" -F "a=@$FRAME"
expect_error 415 unsupported_media_type -X POST "$URL" -H 'Content-Type: text/csv' --data-binary 'a,b'
expect_error 400 malformed_json -X POST "$URL" -H 'Content-Type: application/json' -d '{"frames": ['
expect_error 400 invalid_image -X POST "$URL" -F "bad=@$WORK/info.json;type=image/png"
expect_error 413 image_too_large -X POST "$URL" -F "589.877=@$FRAME"
head -c 150000 /dev/urandom > "$WORK/big.bin"
expect_error 413 payload_too_large -X POST "$URL" -F "big=@$WORK/big.bin;type=image/png"
expect_error 422 mode_mismatch -X POST "$BASE/v1/sessions" -H 'Content-Type: application/json' -d '{"mode": "direct"}'

# A small frame (within --max-pixels) for the box and duplicate checks.
python3 - "$WORK/small.png" <<'PY'
import struct, sys, zlib
w, h = 64, 48
raw = b"".join(b"\x00" + bytes((x * 3 + y * 5) % 256 for x in range(w) for _ in range(3)) for y in range(h))
def chunk(t, d):
    return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
open(sys.argv[1], "wb").write(png)
PY
expect_error 422 too_many_boxes -X POST "$URL" -F "s1=@$WORK/small.png" \
    -F 'detections={"s1": [{"bbox": [0,0,5,5]}, {"bbox": [1,1,6,6]}, {"bbox": [2,2,7,7]}]}'
expect_error 422 invalid_detections -X POST "$URL" -F "s1=@$WORK/small.png" -F 'detections={"s1": [{"bbox": [10,0,5,5]}]}'
expect_error 422 invalid_detections -X POST "$URL" -F "s1=@$WORK/small.png" -F 'detections={"s1": [{"bbox": [0,0,65,5]}]}'
status="$(curl -s -o "$WORK/ok.json" -w '%{http_code}' -X POST "$URL" -F "s1=@$WORK/small.png" -F 'detections={"s1": [{"bbox": [0,0,20,20], "label": 3}]}')"
[ "$status" = "200" ] || fail "valid small frame: $status $(cat "$WORK/ok.json")"
expect_error 409 duplicate_frame -X POST "$URL" -F "s1=@$WORK/small.png"
[ "$(curl -s "$BASE/v1/sessions/$ID" | python3 -c 'import json,sys; print(json.load(sys.stdin)["counts"]["places"])')" = "1" ] || fail "refused requests changed the session"

create_session '{}' > /dev/null
expect_error 429 session_limit -X POST "$BASE/v1/sessions"
[ "$(curl -s -o /dev/null -w '%{http_code}' -X DELETE "$BASE/v1/sessions/$ID")" = "204" ] || fail "delete"
expect_error 404 session_not_found "$BASE/v1/sessions/$ID/graph"

# Graceful shutdown: SIGTERM with an SSE client attached still ends the process promptly.
ID2="$(curl -s "$BASE/v1/sessions" | python3 -c 'import json,sys; print(json.load(sys.stdin)["sessions"][0]["id"])')"
curl -sN "$BASE/v1/sessions/$ID2/events" > /dev/null &
SSE_PID=$!
sleep 0.5
kill -TERM "$SERVER_PID"
for _ in $(seq 100); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
kill -0 "$SERVER_PID" 2>/dev/null && fail "server still running 10 s after SIGTERM"
wait "$SERVER_PID" || fail "server exited non-zero after SIGTERM"
SERVER_PID=""
wait "$SSE_PID" 2>/dev/null || true
log "ok: SIGTERM shuts down gracefully"
log "PASS"
