#!/usr/bin/env bash
# msg-server vs PyTorch on the same work (DINOv2-base + AoMSG-S-4 shapes, 224x224, 4 boxes a
# frame), alternating runs in one command so machine noise hits both; prints the ratio of
# median frames/s (msg-server / PyTorch) per batch size for f32 and for PyTorch bf16 autocast.
#
#   bench/compare.sh [rounds] [msg-server binary] [msg-server precision for the bf16 row: f32 on CPU]
# Needs: python with torch + transformers (pip install torch transformers [torchvision]);
# PYTHON overrides the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
bin=${2:-target/release/msg-server}
ours_bf16=${3:-f32}
py=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for r in $(seq 1 "$rounds"); do
  "$bin" bench --what model --batches 1,8 --precision f32 2>/dev/null > "$tmp/ours_f32_$r.json"
  "$py" bench/torch_ref.py --batches 1,8 --precision f32 --threads "$threads" > "$tmp/torch_f32_$r.json"
  "$bin" bench --what model --batches 1,8 --precision "$ours_bf16" 2>/dev/null > "$tmp/ours_bf16_$r.json"
  "$py" bench/torch_ref.py --batches 1,8 --precision bf16 --threads "$threads" > "$tmp/torch_bf16_$r.json"
done
"$py" - "$tmp" "$rounds" <<'PY'
import json, statistics, sys, glob
tmp, rounds = sys.argv[1], int(sys.argv[2])
def fps(kind):
    out = {}
    for f in sorted(glob.glob(f"{tmp}/{kind}_*.json")):
        for row in json.load(open(f))["results"]:
            out.setdefault(row["batch"], []).append(row["frames_per_s"])
    return {b: statistics.median(v) for b, v in out.items()}
print(f"{'precision':<10}{'batch':>6}{'msg-server f/s':>16}{'PyTorch f/s':>13}{'ratio':>8}")
for prec in ["f32", "bf16"]:
    ours, ref = fps(f"ours_{prec}"), fps(f"torch_{prec}")
    for b in sorted(ref):
        print(f"{prec:<10}{b:>6}{ours[b]:>16.2f}{ref[b]:>13.2f}{ours[b] / ref[b]:>8.2f}")
PY
