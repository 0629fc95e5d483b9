#!/usr/bin/env bash
# The CUDA build on a GPU in one command, for whenever a GPU machine is at hand:
#   1. the parity tests on the GPU: DINOv2 and AoMSG against the published fixtures
#      (model_parity::) and GroundingDINO against transformers (detector::end_to_end::),
#      the same tests and tolerances CI runs on the CPU, on MSG_TEST_DEVICE;
#   2. a live session: the curl walk-through's graph test (tests/curl/graph_parity.sh) with
#      the server and `infer` on the GPU (MSG_DEVICE);
#   3. `bench --what model`, `--what detector` and `--what server` on the GPU;
# and writes one JSON summary (GPU, driver, each step's status, time and output).
#
#   bench/gpu_check.sh [DEVICE] [OUT]       # defaults: cuda:0, target/gpu_check.json
#
# Needs a GPU with its driver, a CUDA 12 or 13 toolkit (nvcc on PATH, or
# `eval "$(bash build/cuda_toolkit.sh)"`) and ../shared. CUDA_COMPUTE_CAP defaults to what
# nvidia-smi reports. Builds with `--release --features cuda`. Exit status 1 if a step failed.
set -uo pipefail
cd "$(dirname "$0")/.."
DEVICE="${1:-cuda:0}"
OUT="${2:-target/gpu_check.json}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
mkdir -p "$(dirname "$OUT")"

gpu="$(nvidia-smi --query-gpu=name,compute_cap,driver_version --format=csv,noheader 2>/dev/null | head -n 1)"
[ -n "$gpu" ] || { echo "gpu_check: nvidia-smi finds no GPU" >&2; exit 1; }
command -v nvcc >/dev/null || { echo "gpu_check: no nvcc on PATH (see build/cuda_toolkit.sh)" >&2; exit 1; }
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-$(echo "$gpu" | cut -d, -f2 | tr -d ' .')}"
echo "gpu_check: $gpu; CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP; $(nvcc --version | tail -n 2 | head -n 1)" >&2

# step NAME COMMAND...: runs it, keeping its status, seconds, stdout and stderr for the summary.
step() {
    local name="$1" start rc
    shift
    echo "gpu_check: $name" >&2
    start=$(date +%s)
    "$@" >"$WORK/$name.out" 2>"$WORK/$name.err"
    rc=$?
    printf '%s\t%s\t%s\n' "$name" "$rc" "$(($(date +%s) - start))" >>"$WORK/steps.tsv"
    [ "$rc" = 0 ] || { echo "gpu_check: $name FAILED (exit $rc):" >&2; tail -n 20 "$WORK/$name.out" "$WORK/$name.err" >&2; }
}

step build cargo build --release --locked --features cuda --bin msg-server
step build_tests cargo test --release --locked --features cuda --test it --no-run
export MSG_REQUIRE_SHARED=1
step parity_dinov2_aomsg env MSG_TEST_DEVICE="$DEVICE" \
    cargo test --release --locked --features cuda --test it -- model_parity:: --test-threads 1
step parity_detector env MSG_TEST_DEVICE="$DEVICE" \
    cargo test --release --locked --features cuda --test it -- detector::end_to_end:: --test-threads 1
step live_session env MSG_DEVICE="$DEVICE" MSG_SERVER_BIN=target/release/msg-server bash tests/curl/graph_parity.sh
for what in model detector server; do
    step "bench_$what" target/release/msg-server bench --what "$what" --device "$DEVICE"
done

python3 - "$WORK" "$OUT" "$gpu" "$DEVICE" <<'PY'
import json, os, subprocess, sys
work, summary_path, gpu, device = sys.argv[1:5]
name, cap, driver = (x.strip() for x in gpu.split(","))
summary = {
    "gpu": name, "compute_cap": cap, "driver": driver, "device": device,
    "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
    "steps": {},
}
for line in open(os.path.join(work, "steps.tsv")):
    step, rc, secs = line.rstrip("\n").split("\t")
    stdout, stderr = (open(os.path.join(work, f"{step}.{k}"), errors="replace").read() for k in ("out", "err"))
    entry = {"ok": rc == "0", "exit": int(rc), "seconds": int(secs)}
    if step.startswith("bench_") and rc == "0":
        entry["report"] = json.loads(stdout)  # bench prints one JSON report on stdout, logs on stderr
    else:
        entry["tail"] = (stdout + stderr).splitlines()[-15:]
    summary["steps"][step] = entry
summary["ok"] = all(s["ok"] for s in summary["steps"].values())
json.dump(summary, open(summary_path, "w"), indent=2)
print(f"gpu_check: {'PASS' if summary['ok'] else 'FAIL'}; summary in {summary_path}", file=sys.stderr)
sys.exit(0 if summary["ok"] else 1)
PY
