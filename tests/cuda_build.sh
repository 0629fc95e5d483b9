#!/usr/bin/env bash
# Checks a `--features cuda` binary on a machine without a GPU (.ci/run's CUDA stage):
#   1. it is a CUDA build: it needs the driver (libcuda.so.1), cuBLAS and the CUDA runtime;
#   2. it starts (with the toolkit's driver stub standing in for the driver) and refuses
#      `--device cuda:0` with a message naming the device, not a panic;
#   3. on `--device cpu` it builds the same graph, byte for byte, as the test build's `infer`
#      on one real video with the fixture's tiny weights.
#
#   eval "$(bash build/cuda_toolkit.sh)"
#   bash tests/cuda_build.sh target/cuda-check/msg-server [reference binary]
#
# The reference binary defaults to target/debug/msg-server (MSG_SERVER_BIN). Needs ../shared
# (MSG_SHARED_DIR); check 3 skips without it unless MSG_REQUIRE_SHARED=1.
set -euo pipefail
CUDA_BIN="${1:?usage: tests/cuda_build.sh CUDA_BINARY [REFERENCE_BINARY]}"
[ -z "${2:-}" ] || export MSG_SERVER_BIN="$2"
: "${CUDA_PATH:?run eval \"\$(bash build/cuda_toolkit.sh)\" first}"
# The curl tests' helpers: ../shared, the fixture's weights, the reference binary ($BIN),
# a work folder removed at exit, log, fail, require_shared.
source "$(dirname "${BASH_SOURCE[0]}")/curl/lib.sh"

# 1. Linked against the CUDA libraries.
needed="$(readelf -d "$CUDA_BIN" | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p' | tr '\n' ' ')"
for lib in libcuda.so.1 libcublas.so libcudart.so; do
    case " $needed" in *" $lib"*) ;; *) fail "$CUDA_BIN does not link $lib (it links: $needed)" ;; esac
done
log "ok: links $needed"

# 2. Starts, and refuses the GPU it does not find. The stub answers every driver call with
# CUDA_ERROR_STUB_LIBRARY, as a machine with the toolkit but no driver would.
export LD_LIBRARY_PATH="$CUDA_PATH/lib:$CUDA_PATH/lib/stubs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
"$CUDA_BIN" --version >/dev/null || fail "$CUDA_BIN --version failed"
mkdir -p "$WORK/empty"
if "$CUDA_BIN" infer --device cuda:0 --dataset "$WORK/empty" --out "$WORK/never" >"$WORK/cuda.log" 2>&1; then
    fail "--device cuda:0 succeeded without a GPU"
fi
grep -q "cuda:0" "$WORK/cuda.log" || fail "--device cuda:0 refused without naming it: $(cat "$WORK/cuda.log")"
if grep -qi "panicked\|segmentation" "$WORK/cuda.log"; then
    fail "--device cuda:0 crashed: $(cat "$WORK/cuda.log")"
fi
log "ok: --device cuda:0 refused: $(head -n 1 "$WORK/cuda.log")"

# 3. The CPU path of the CUDA build is the CPU build's.
require_shared
infer_cpu() { # infer_cpu NAME BINARY: the video's graph into $WORK/NAME
    local start
    start=$(date +%s)
    "$2" infer --device cpu --dataset "$WORK/dataset" --dinov2 "$DINOV2" --aomsg "$AOMSG" --out "$WORK/$1" \
        >"$WORK/$1.log" 2>&1 || fail "$1 build's infer failed: $(tail -n 20 "$WORK/$1.log")"
    log "$1 build's infer: $(($(date +%s) - start)) s"
}
mkdir -p "$WORK/dataset"
ln -s "$DATA" "$WORK/dataset/$VIDEO"
infer_cpu cuda "$CUDA_BIN"
infer_cpu ref "$BIN"
cmp -s "$WORK/cuda/$VIDEO/results.json" "$WORK/ref/$VIDEO/results.json" ||
    fail "the CUDA build's CPU graph differs from the test build's"
log "PASS: the CUDA build's CPU graph of $VIDEO equals the test build's ($(wc -c <"$WORK/ref/$VIDEO/results.json") bytes)"
