#!/usr/bin/env bash
# msg-server's GroundingDINO vs HF transformers' (PyTorch) on the grounding-dino-tiny
# architecture with random weights, one frame at each size, the 44-token ARKitScenes prompt;
# alternating runs in one command so machine noise hits both. Prints seconds per frame (median
# over rounds), the speed ratio (PyTorch time / msg-server time) and both peak RSS.
#
#   bench/compare_detector.sh [rounds] [msg-server binary] [sizes] [f32|bf16]
# bf16: msg-server's `--precision bf16` (bf16 projections) against PyTorch's bf16 autocast.
# Where msg-server refuses bf16 (a CPU without AVX512-BF16 or AMX, or a build without MKL),
# its side runs f32 against PyTorch's bf16, and says so.
# Needs: python with torch + transformers; PYTHON overrides the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
bin=${2:-target/release/msg-server}
sizes=${3:-800x1066,480x640}
precision=${4:-f32}
py=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
case "$precision" in
  f32) torch_flags=() ;;
  bf16) torch_flags=(--bf16) ;;
  *) echo "precision $precision: expected f32 or bf16" >&2; exit 2 ;;
esac
ours=$precision
if [ "$ours" = bf16 ] && ! why=$("$bin" bench --what detector --sizes 64x64 --precision bf16 --iters 1 2>&1 >/dev/null); then
  echo "note: msg-server refuses bf16 here (${why##*error: }): its side runs f32 against PyTorch bf16" >&2
  ours=f32
fi
echo "msg-server $ours, PyTorch $precision${torch_flags[*]:+ (autocast)}" >&2
for r in $(seq 1 "$rounds"); do
  "$bin" bench --what detector --sizes "$sizes" --iters 1 --precision "$ours" 2>/dev/null > "$tmp/ours_$r.json"
  "$py" bench/torch_gdino.py --runs 1 --threads "$threads" --sizes "$sizes" "${torch_flags[@]}" --json > "$tmp/torch_$r.json"
done
"$py" - "$tmp" <<'PY'
import json, statistics, sys, glob
tmp = sys.argv[1]
def load(kind):
    secs, rss = {}, []
    for f in sorted(glob.glob(f"{tmp}/{kind}_*.json")):
        doc = json.load(open(f))
        rss.append(doc["peak_rss_mib"])
        for row in doc["results"]:
            secs.setdefault(f"{row['height']}x{row['width']}", []).append(row["seconds_per_frame"])
    return {k: statistics.median(v) for k, v in secs.items()}, max(rss)
ours, ours_rss = load("ours")
ref, ref_rss = load("torch")
print(f"{'size':<10}{'msg-server s/frame':>20}{'PyTorch s/frame':>17}{'speed ratio':>13}")
for k in ref:
    print(f"{k:<10}{ours[k]:>20.2f}{ref[k]:>17.2f}{ref[k] / ours[k]:>13.2f}")
print(f"peak RSS: msg-server {ours_rss:.0f} MiB, PyTorch {ref_rss:.0f} MiB")
PY
