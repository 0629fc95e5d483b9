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
# The reference binary defaults to target/debug/msg-server. Needs ../shared (MSG_SHARED_DIR);
# skips without it unless MSG_REQUIRE_SHARED=1 (checks 1 and 2 run either way).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CUDA_BIN="${1:?usage: tests/cuda_build.sh CUDA_BINARY [REFERENCE_BINARY]}"
REF_BIN="${2:-$ROOT/target/debug/msg-server}"
SHARED="${MSG_SHARED_DIR:-$ROOT/../shared}"
VIDEO=41069025
: "${CUDA_PATH:?run eval \"\$(bash build/cuda_toolkit.sh)\" first}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
fail() {
    echo "FAIL [cuda_build.sh]: $*" >&2
    exit 1
}
log() { echo "[cuda_build.sh] $*" >&2; }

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
if [ ! -d "$SHARED/fixtures" ]; then
    [ -z "${MSG_REQUIRE_SHARED:-}" ] || fail "MSG_REQUIRE_SHARED is set but $SHARED has no fixtures/"
    log "skipping the CPU comparison: needs the shared fixtures and data at $SHARED"
    exit 0
fi
[ -x "$REF_BIN" ] || fail "no reference binary at $REF_BIN (cargo build first)"
FIXTURE="$SHARED/fixtures/reference/$VIDEO"
mkdir -p "$WORK/dataset"
ln -s "$SHARED/data/arkitscenes-minival/$VIDEO" "$WORK/dataset/$VIDEO"
for which in cuda ref; do
    bin="$CUDA_BIN"
    [ "$which" = cuda ] || bin="$REF_BIN"
    start=$(date +%s)
    MSG_DETECTOR=off "$bin" infer --device cpu --dataset "$WORK/dataset" --dinov2 "$FIXTURE/dinov2-tiny" \
        --aomsg "$FIXTURE/aomsg-tiny/aomsg-tiny.pth" --out "$WORK/$which" >"$WORK/$which.log" 2>&1 ||
        fail "$which build's infer failed: $(tail -n 20 "$WORK/$which.log")"
    log "$which build's infer: $(($(date +%s) - start)) s"
done
cmp -s "$WORK/cuda/$VIDEO/results.json" "$WORK/ref/$VIDEO/results.json" ||
    fail "the CUDA build's CPU graph differs from the test build's"
log "PASS: the CUDA build's CPU graph of $VIDEO equals the test build's ($(wc -c <"$WORK/ref/$VIDEO/results.json") bytes)"
