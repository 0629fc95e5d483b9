#!/usr/bin/env bash
# msg-server against PyTorch and OpenVINO on the same work, alternating runs in one command so
# machine noise hits every side, printing the ratio of median frames/s (msg-server / other)
# per batch size, with the issue's target for each row:
# - the whole model (DINOv2-base + AoMSG-S-4 shapes, 224x224, 4 boxes a frame) against PyTorch
#   (bench/torch_ref.py) in f32 and against PyTorch bf16 autocast;
# - the backbone alone (HF DINOv2-base converted by openvino.convert_model) against OpenVINO
#   (bench/openvino_ref.py) in f32 and with OpenVINO's bf16 inference precision.
#
#   bench/compare.sh [rounds] [msg-server binary] [msg-server precision for the bf16 rows]
# Where this CPU has no bf16 (no AVX512-BF16 nor AMX: msg-server refuses it), the bf16 rows
# compare msg-server's f32 with the other side's bf16 (each side's fastest), and say so.
# Needs: python with torch + transformers (pip install torch transformers [torchvision]);
# PYTHON overrides the interpreter. OpenVINO is pip-installed into target/openvino-py when
# that python lacks it; OPENVINO=0 leaves its rows out. THREADS (default: all cores) is every
# side's thread count.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
bin=${2:-target/release/msg-server}
ours_bf16=${3:-bf16}
py=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
export RAYON_NUM_THREADS=$threads
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

ov=${OPENVINO:-1}
if [ "$ov" != 0 ] && ! "$py" -c "import openvino" 2>/dev/null; then
  export PYTHONPATH="$PWD/target/openvino-py${PYTHONPATH:+:$PYTHONPATH}"
  if ! "$py" -c "import openvino" 2>/dev/null; then
    echo "installing openvino from PyPI into target/openvino-py" >&2
    "$py" -m pip install --quiet --retries 5 --target target/openvino-py openvino >&2 \
      || { echo "warning: could not install openvino: its rows are left out" >&2; ov=0; }
  fi
fi

if [ "$ours_bf16" = bf16 ] && ! why=$("$bin" bench --what backbone --batches 1 --precision bf16 --iters 1 2>&1 >/dev/null); then
  echo "note: msg-server refuses bf16 here (${why#error: }): its bf16 rows run f32" >&2
  ours_bf16=f32
fi
export OURS_BF16=$ours_bf16

for r in $(seq 1 "$rounds"); do
  "$bin" bench --what model --batches 1,8 --precision f32 2>/dev/null > "$tmp/model_ours_f32_$r.json"
  "$py" bench/torch_ref.py --batches 1,8 --precision f32 --threads "$threads" > "$tmp/model_ref_f32_$r.json"
  "$bin" bench --what model --batches 1,8 --precision "$ours_bf16" 2>/dev/null > "$tmp/model_ours_bf16_$r.json"
  "$py" bench/torch_ref.py --batches 1,8 --precision bf16 --threads "$threads" > "$tmp/model_ref_bf16_$r.json"
  if [ "$ov" != 0 ]; then
    for p in f32 bf16; do
      ours_p=$p; [ "$p" = bf16 ] && ours_p=$ours_bf16
      "$bin" bench --what backbone --batches 1,8 --precision "$ours_p" 2>/dev/null > "$tmp/backbone_ours_${p}_$r.json"
      "$py" bench/openvino_ref.py --batches 1,8 --precision "$p" --threads "$threads" > "$tmp/backbone_ref_${p}_$r.json"
    done
  fi
done

"$py" - "$tmp" <<'PY'
import json, os, statistics, sys, glob
tmp = sys.argv[1]
ours_bf16 = os.environ["OURS_BF16"]
def fps(kind):
    out = {}
    for f in sorted(glob.glob(f"{tmp}/{kind}_*.json")):
        for row in json.load(open(f))["results"]:
            out.setdefault(row["batch"], []).append(row["frames_per_s"])
    return {b: statistics.median(v) for b, v in out.items()}
# The targets of the issues (model f32 >= 1.2x PyTorch: issue 30): msg-server / other, median frames/s.
rows = [("model", "PyTorch", "f32", 1.2), ("model", "PyTorch", "bf16", 1.5),
        ("backbone", "OpenVINO", "f32", 1.05), ("backbone", "OpenVINO", "bf16", 1.1)]
if ours_bf16 != "bf16":
    print(f"bf16 rows: msg-server runs {ours_bf16}, the other side bf16")
print(f"{'work':<10}{'vs':<10}{'precision':<10}{'batch':>6}{'msg-server f/s':>16}{'other f/s':>11}{'ratio':>8}{'target':>8}")
for work, other, prec, target in rows:
    ours, ref = fps(f"{work}_ours_{prec}"), fps(f"{work}_ref_{prec}")
    for b in sorted(ref):
        ratio = ours[b] / ref[b]
        mark = "ok" if ratio >= target else "MISS"
        print(f"{work:<10}{other:<10}{prec:<10}{b:>6}{ours[b]:>16.2f}{ref[b]:>11.2f}{ratio:>8.2f}{'>=' + str(target):>8} {mark}")
PY
