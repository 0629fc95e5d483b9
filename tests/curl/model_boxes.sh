#!/usr/bin/env bash
# The README's walk-through of a session with model boxes, against a live server with the
# fixture's tiny GroundingDINO: frames go in without boxes, the deltas come back with the
# detector's boxes, scores and labels, the graph carries them, and bad settings are 422s.
# The same boxes as `msg-server detect` on the same files.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
require_shared

RUN="$SHARED/fixtures/grounding-dino/$VIDEO/expected/run.json"
BOX="$(json_field "$RUN" 'd["box_threshold"]')"
TEXT="$(json_field "$RUN" 'd["text_threshold"]')"
F1="$DATA/${VIDEO}_frames/lowres_wide/${VIDEO}_589.877.png"
F2="$DATA/${VIDEO}_frames/lowres_wide/${VIDEO}_689.353.png"

start_server --detector "$DETECTOR"
for _ in $(seq 1 600); do
    [ "$(curl -s "$BASE/info" | python3 -c 'import json,sys; print(json.load(sys.stdin)["detector"]["status"])')" = ready ] && break
    sleep 0.1
done
curl -s "$BASE/info" | python3 -c 'import json,sys; d=json.load(sys.stdin)["detector"]; assert d["status"] == "ready", d'

# Bad settings are refused before any frame: 422 with a reason.
for bad in '{"prompt": ""}' '{"box_threshold": 1.5}' '{"text_threshold": -0.1}'; do
    code="$(curl -s -o "$WORK/err.json" -w '%{http_code}' -X POST "$BASE/v1/sessions" -H 'Content-Type: application/json' \
        -d "{\"model_boxes\": $bad}")"
    [ "$code" = 422 ] || fail "model_boxes $bad: status $code"
    [ "$(json_field "$WORK/err.json" 'd["error_type"]')" = invalid_config ] || fail "model_boxes $bad: $(cat "$WORK/err.json")"
done

# A session whose boxes come from the detector (the fixture's thresholds: its random model
# scores every box about the same), then two frames as multipart, without detections.
SID="$(curl -s -X POST "$BASE/v1/sessions" -H 'Content-Type: application/json' \
    -d "{\"model_boxes\": {\"box_threshold\": $BOX, \"text_threshold\": $TEXT}}" | python3 -c 'import json,sys; print(json.load(sys.stdin)["id"])')"
curl -sf "$BASE/v1/sessions/$SID/frames" -F "589.877=@$F1;type=image/png" -F "689.353=@$F2;type=image/png" > "$WORK/deltas.json" \
    || fail "frames refused"
python3 - "$WORK/deltas.json" <<'PY'
import json, sys
frames = json.load(open(sys.argv[1]))["frames"]
assert [f["frame_id"] for f in frames] == ["589.877", "689.353"], frames
for f in frames:
    assert f["detections"], f"frame {f['frame_id']}: no boxes"
    assert len(f["assignments"]) == len(f["detections"])
    for d in f["detections"]:
        assert d["label_name"] and d["score"] > 0 and len(d["bbox"]) == 4, d
PY

# Boxes sent to a model-boxes session are refused.
code="$(curl -s -o "$WORK/err.json" -w '%{http_code}' "$BASE/v1/sessions/$SID/frames" -F "739.366=@$F1;type=image/png" \
    -F 'detections={"739.366": [{"bbox": [0, 0, 10, 10]}]}')"
[ "$code" = 422 ] || fail "boxes in a model-boxes session: status $code"

# The graph carries every box with its score and label.
curl -sf "$BASE/v1/sessions/$SID/graph?format=node-link" > "$WORK/graph.json" || fail "graph"
python3 - "$WORK/graph.json" "$WORK/deltas.json" <<'PY'
import json, sys
graph, frames = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))["frames"]
links = [l for l in graph["links"] if l["type"] == "place-object"]
assert len(links) == sum(len(f["detections"]) for f in frames), (len(links), frames)
assert all(isinstance(l["score"], float) and isinstance(l["label"], int) for l in links)
PY

# `msg-server detect` finds the same boxes in the same files.
"$BIN" detect --detector "$DETECTOR" --images "$F1" "$F2" --box-threshold "$BOX" --text-threshold "$TEXT" \
    --out "$WORK/detect.json" 2>"$WORK/detect.log" || fail "detect: $(tail -n 3 "$WORK/detect.log")"
python3 - "$WORK/detect.json" "$WORK/deltas.json" "$VIDEO" <<'PY'
import json, sys
det, frames, video = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))["frames"], sys.argv[3]
for f in frames:
    cli = det["frames"][f"{video}_{f['frame_id']}"]["detections"]
    assert [d["bbox"] for d in cli] == [d["bbox"] for d in f["detections"]], f["frame_id"]
    assert [d["label"] for d in cli] == [d["label_name"] for d in f["detections"]], f["frame_id"]
PY
log "ok: model boxes through the service equal msg-server detect"
