#!/usr/bin/env bash
# A live server fed 20 real frames of 41069025 with their ground-truth boxes (10 as one
# multipart request, 10 streamed as NDJSON) builds the graph `msg-server infer` builds for
# the same frames; every graph format is fetched; SSE replays after Last-Event-ID.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
require_shared

FRAMES=20
PP="$(json_field "$FIXTURE/expected/run.json" 'd["pp_threshold"]')"
OBJ="$(json_field "$FIXTURE/expected/run.json" 'd["object_threshold"]')"

# The first 20 frames in the published (sorted) order: their GT detections as the server
# takes them, an NDJSON upload of the second half, and a dataset folder holding only them
# (refine_topo_gt.json restricted to those frames) for `infer`.
python3 - "$DATA" "$WORK" "$FRAMES" "$VIDEO" <<'PY'
import base64, json, os, sys
data, work, n, video = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
gt = json.load(open(os.path.join(data, "refine_topo_gt.json")))
# The published ARKitScenes class list; a detection's label is its index.
classes = ["background", "bathtub", "bed", "cabinet", "chair", "dishwasher", "fireplace", "oven",
           "refrigerator", "shelf", "sink", "sofa", "stool", "stove", "table", "toilet",
           "tv_monitor", "washer", "unknown"]
label_of = {}
for cls, uids in gt["uidmap"].items():
    for uid in uids:
        label_of[uid] = (cls, classes.index(cls))
frames = sorted(gt["sampled_frames"])[:n]
def image(f):
    return os.path.join(data, f"{video}_frames", "lowres_wide", f"{video}_{f}.png")
dets = {}
for f in frames:
    out = []
    for uid, box in gt["annotations"].get(f, {}).items():
        cls, label = label_of[uid]
        out.append({"bbox": box, "label": label, "uniq": f"{cls}:{int(gt['obj2col'][uid])}", "score": 1.0})
    dets[f] = out
half = frames[: n // 2]
json.dump({f: dets[f] for f in half if dets[f]}, open(os.path.join(work, "detections.json"), "w"))
with open(os.path.join(work, "multipart.args"), "w") as args:
    for f in half:
        args.write(f"-F\n{f}=@{image(f)};type=image/png\n")
with open(os.path.join(work, "stream.ndjson"), "w") as s:
    for f in frames[n // 2:]:
        img = base64.b64encode(open(image(f), "rb").read()).decode()
        s.write(json.dumps({"frame_id": f, "image_base64": img, "detections": dets[f]}) + "\n")
open(os.path.join(work, "frames.txt"), "w").write("\n".join(frames) + "\n")

keep = set(frames)
rows = [i for i, f in enumerate(gt["sampled_frames"]) if f in keep]
sub = dict(gt)
sub["sampled_frames"] = [gt["sampled_frames"][i] for i in rows]
sub["p-p"] = [[gt["p-p"][i][j] for j in rows] for i in rows]
if "p-o" in gt:
    sub["p-o"] = [gt["p-o"][i] for i in rows]
sub["annotations"] = {f: b for f, b in gt["annotations"].items() if f in keep}
for key in ("noobj_frames", "allsmall_frames"):
    sub[key] = [f for f in gt.get(key, []) if f in keep]
vdir = os.path.join(work, "dataset", video)
os.makedirs(vdir)
json.dump(sub, open(os.path.join(vdir, "refine_topo_gt.json"), "w"))
os.symlink(os.path.join(data, f"{video}_frames"), os.path.join(vdir, f"{video}_frames"))
PY

start_server
ID="$(create_session "{\"box_source\": \"ground_truth\", \"pp_threshold\": $PP, \"object_threshold\": $OBJ}")"
log "session $ID"

# 1. Multipart: the first 10 frames in one request, image parts named by frame id.
mapfile -t MP_ARGS < "$WORK/multipart.args"
status="$(curl -s -o "$WORK/multipart.json" -w '%{http_code}' -X POST "$BASE/v1/sessions/$ID/frames" \
    "${MP_ARGS[@]}" -F "detections=<$WORK/detections.json;type=application/json")"
[ "$status" = "200" ] || fail "multipart upload: $status $(cat "$WORK/multipart.json")"
[ "$(json_field "$WORK/multipart.json" 'len(d["frames"])')" = "$((FRAMES / 2))" ] || fail "multipart deltas"

# 2. NDJSON streaming: one line every 0.3 s (a 3 s upload). Answers must come back while
#    the upload is still going (curl reads stdin blocking, so it picks answers up as each
#    new line arrives).
start_ns="$(date +%s%N)"
while IFS= read -r line; do printf '%s\n' "$line"; sleep 0.3; done < "$WORK/stream.ndjson" \
    | curl -sN -T - -X POST -H 'Expect:' -H 'Content-Type: application/x-ndjson' "$BASE/v1/sessions/$ID/stream" \
    | while IFS= read -r line; do printf '%s %s\n' "$(date +%s%N)" "$line"; done > "$WORK/stream.out"
python3 - "$WORK/stream.out" "$WORK/stream.ndjson" "$start_ns" <<'PY' || fail "NDJSON stream answers: $(head -c 2000 "$WORK/stream.out")"
import json, sys
out = [l.split(" ", 1) for l in open(sys.argv[1]).read().splitlines()]
sent = [json.loads(l)["frame_id"] for l in open(sys.argv[2])]
got = [json.loads(l) for _, l in out]
assert [g.get("frame_id") for g in got] == sent, got
assert all("error" not in g for g in got), got
first_after = (int(out[0][0]) - int(sys.argv[3])) / 1e9
upload_s = 0.3 * len(sent)
assert first_after < upload_s - 1.0, f"first answer {first_after:.2f} s after the start of a {upload_s:.1f} s upload: not streamed"
PY
log "ok: NDJSON answers streamed while uploading"

# 3. Every graph format, with its content type.
fetch() { # fetch FORMAT FILE -> prints content type
    local ct
    ct="$(curl -s -o "$2" -w '%{http_code} %{content_type}' "$BASE/v1/sessions/$ID/graph?format=$1&pp_sim=true")"
    [ "${ct%% *}" = "200" ] || fail "graph $1: $ct"
    echo "${ct#* }"
}
[[ "$(fetch node-link "$WORK/node-link.json")" == application/json* ]] || fail "node-link content type"
[[ "$(fetch results "$WORK/results.json")" == application/json* ]] || fail "results content type"
[[ "$(fetch graphml "$WORK/graph.graphml")" == application/graphml+xml* ]] || fail "graphml content type"
[[ "$(fetch pairs "$WORK/pairs.txt")" == text/plain* ]] || fail "pairs content type"
python3 - "$WORK" "$FRAMES" <<'PY' || fail "graph exports disagree"
import json, sys, xml.etree.ElementTree as ET
work, n = sys.argv[1], int(sys.argv[2])
nl = json.load(open(f"{work}/node-link.json"))
places = [x for x in nl["nodes"] if x["type"] == "place"]
pp_links = [l for l in nl["links"] if l["type"] == "place-place"]
assert len(places) == n, len(places)
ns = {"g": "http://graphml.graphdrawing.org/xmlns"}
root = ET.parse(f"{work}/graph.graphml").getroot()
assert len(root.findall(".//g:node", ns)) == len(nl["nodes"])
assert len(root.findall(".//g:edge", ns)) == len(nl["links"])
pairs = open(f"{work}/pairs.txt").read().splitlines()
assert len(pairs) == len(pp_links), (len(pairs), len(pp_links))
frames = open(f"{work}/frames.txt").read().split()
assert all(a in frames and b in frames for a, b in (p.split() for p in pairs))
PY
log "ok: node-link, results, graphml and pairs agree"

# 4. SSE: reconnecting after event 15 replays 16..20.
curl -sN --max-time 2 -H 'Last-Event-ID: 15' "$BASE/v1/sessions/$ID/events" > "$WORK/events.txt" || true
ids="$(grep '^id:' "$WORK/events.txt" | sed 's/^id: *//' | tr '\n' ' ')"
[ "$ids" = "16 17 18 19 20 " ] || fail "SSE replay after 15 gave ids: $ids"
log "ok: SSE resumes after Last-Event-ID"

# 5. The same frames through `msg-server infer`.
"$BIN" infer --dataset "$WORK/dataset" --dinov2 "$DINOV2" --aomsg "$AOMSG" --out "$WORK/infer" \
    --pp-threshold "$PP" --object-threshold "$OBJ" > "$WORK/infer.log" 2>&1 || fail "infer failed: $(tail -n 20 "$WORK/infer.log")"
python3 - "$WORK/results.json" "$WORK/infer/$VIDEO/results.json" "$PP" <<'PY' || fail "the served graph differs from infer's"
import json, sys
ours, ref, t = json.load(open(sys.argv[1])), json.load(open(sys.argv[2])), float(sys.argv[3])
od, rd = ours["detections"], ref["detections"]
assert list(od) == list(rd), "frames differ"
for frame in rd:
    assert list(od[frame]) == list(rd[frame]), f"frame {frame}: object ids {list(od[frame])} vs {list(rd[frame])}"
    for oid, r in rd[frame].items():
        o = od[frame][oid]
        assert o["bbox"] == r["bbox"] and o["uniq"] == r["uniq"] and float(o["label"]) == float(r["label"]), (frame, oid, o, r)
# p-p: identical, except where the similarity sits within 1e-5 of the threshold (batches
# of other sizes move similarities by an ulp).
sim = ours["pp-sim"]
flips = 0
for i, (orow, rrow) in enumerate(zip(ours["p-p"], ref["p-p"])):
    assert len(orow) == len(rrow)
    for j, (a, b) in enumerate(zip(orow, rrow)):
        if a != b:
            assert abs(sim[i][j] - t) <= 1e-5, f"p-p[{i}][{j}] differs at similarity {sim[i][j]}"
            flips += 1
edges = sum(map(sum, ref["p-p"]))
print(f"graph equal to infer's: {len(rd)} frames, {sum(len(v) for v in rd.values())} detections, {edges:.0f} p-p entries, {flips} at the threshold", file=sys.stderr)
PY
log "PASS"
