#!/usr/bin/env bash
# Where the backbone's time goes: perf samples of `msg-server bench --what backbone` at one
# batch size, grouped into shares (GEMMs, attention softmax, layer norm, GELU, bf16
# rounding, copies and residuals, the rest). The weights are random and built at start, so
# perf attaches only once the batch-1 timing is logged: the samples are the timed batch's
# warm-up and iterations alone.
#
#   bench/profile.sh [precision f32|bf16] [batch] [msg-server binary] [iters]
# Needs: perf (linux-perf), perf_event_paranoid <= 2.
set -euo pipefail
cd "$(dirname "$0")/.."
prec=${1:-bf16}
batch=${2:-8}
bin=${3:-target/release/msg-server}
iters=${4:-6}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# oneDNN's GEMMs are JIT code: DNNL_JIT_PROFILE=1 has it write perf's map of their names,
# else perf sees them as [unknown] and they would count as thread overhead.
DNNL_JIT_PROFILE=1 RUST_LOG=info "$bin" bench --what backbone --batches "1,$batch" --iters "$iters" --precision "$prec" \
  >"$tmp/bench.json" 2>"$tmp/bench.log" &
pid=$!
until grep -q "timed" "$tmp/bench.log" 2>/dev/null; do
  kill -0 "$pid" 2>/dev/null || { cat "$tmp/bench.log" >&2; exit 1; }
  sleep 0.05
done
perf record -q -F 999 -p "$pid" -o "$tmp/perf.data" >/dev/null 2>&1 || true
wait "$pid"
perf report -i "$tmp/perf.data" --no-children --sort dso,symbol --stdio -q --percent-limit 0 2>/dev/null >"$tmp/report.txt"
python3 - "$tmp/report.txt" "$tmp/bench.json" "$prec" "$batch" <<'PY'
import json, re, sys
report, bench, prec, batch = sys.argv[1:]
# First match wins; the patterns are the kernels' symbol names (MKL's internal ones included).
groups = [
    ("GEMM (MKL, oneDNN)", r"mkl_|libmkl|gemm_|sgemm|cblas|_amx|avx512_mic|xbf16|bf16_gemm|dnnl|jit_|perf-\d+\.map|\[JIT\]"),
    ("attention softmax", r"softmax"),
    ("layer norm", r"LayerNorm|layer_norm|norm.*rows"),
    ("GELU", r"gelu|erf"),
    ("bf16 rounding", r"to_bf16|bf16_bits"),
    ("residual, bias, copies", r"add_scaled|fill_rows|memcpy|memmove|memset|copy_nonoverlapping|attention"),
    ("threads (rayon waits, kernel)", r"rayon|crossbeam|\[kernel|sched_|futex|\[unknown\]"),
]
shares, other, top = {g: 0.0 for g, _ in groups}, {}, []
for line in open(report):
    m = re.match(r"\s*([\d.]+)%\s+(\S+)\s+\[.\]\s+(.*)", line) or re.match(r"\s*([\d.]+)%\s+(\S+)\s+(.*)", line)
    if not m:
        continue
    pct, dso, sym = float(m.group(1)), m.group(2), m.group(3).strip()
    text = f"{dso} {sym}"
    top.append((pct, sym))
    for g, pat in groups:
        if re.search(pat, text):
            shares[g] += pct
            break
    else:
        other[sym] = other.get(sym, 0.0) + pct
rows = json.load(open(bench))["results"]
fps = next(r["frames_per_s"] for r in rows if r["batch"] == int(batch))
print(f"backbone {prec} batch {batch}: {fps:.2f} frames/s")
for g, _ in groups:
    print(f"  {g:<32}{shares[g]:6.1f}%")
print(f"  {'other':<32}{sum(other.values()):6.1f}%")
print("hottest symbols:")
for pct, sym in sorted(top, reverse=True)[:14]:
    print(f"  {pct:5.1f}%  {sym[:100]}")
PY
