#!/usr/bin/env bash
# oneDNN 3.x's matmul primitive against the dnnl_sgemm msg-server runs (issue 30, item 1):
# builds bench/onednn_matmul.c against Debian's oneDNN 2.6 (libdnnl-dev, what build.rs links)
# and against PyPI's CPU-only oneDNN 3.2 (onednn-cpu-gomp + onednn-devel-cpu-gomp 2023.2.0,
# GNU OpenMP, no SYCL device), then runs both at 1 and 2 OpenMP threads. Needs gcc, pip and
# libdnnl-dev; the wheels (39 MB) are checked against the sha256s below and kept in
# target/onednn3.
#
#   bash bench/onednn_matmul.sh [ITERS]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ITERS="${1:-10}"
DIR="$ROOT/target/onednn3"
PY="${PYTHON:-python3}"
# package==version, its wheel, the wheel's sha256 (as PyPI lists it)
WHEELS=(
    "onednn-cpu-gomp==2023.2.0 onednn_cpu_gomp-2023.2.0-py2.py3-none-manylinux1_x86_64.whl 2f22a54d6a890ed14bfa185d42a4be65d8b5b1df85dc1f0f3a9abe31620416fb"
    "onednn-devel-cpu-gomp==2023.2.0 onednn_devel_cpu_gomp-2023.2.0-py2.py3-none-manylinux1_x86_64.whl 9763c69e8c907e119056bd52ad918ca84ac9ba939d130a99dfa95ccca3e5e284"
)
[ -f /usr/include/dnnl.h ] || { echo "FAIL: no /usr/include/dnnl.h (apt-get install libdnnl-dev)" >&2; exit 1; }
mkdir -p "$DIR"
for w in "${WHEELS[@]}"; do
    read -r pkg whl sha <<<"$w"
    [ -f "$DIR/$whl" ] || "$PY" -m pip download --quiet --no-deps --only-binary :all: --dest "$DIR" "$pkg"
    echo "$sha  $DIR/$whl" | sha256sum --check --quiet
    [ -d "$DIR/x/${whl%%-py2*}.data" ] || (cd "$DIR" && "$PY" -m zipfile -e "$whl" x)
done
INC="$DIR/x/onednn_devel_cpu_gomp-2023.2.0.data/data/include"
LIB="$DIR/x/onednn_cpu_gomp-2023.2.0.data/data/lib"
gcc -O2 -fopenmp -o "$DIR/sgemm26" "$ROOT/bench/onednn_matmul.c" -ldnnl
gcc -O2 -fopenmp -DV3 -I"$INC" -o "$DIR/matmul32" "$ROOT/bench/onednn_matmul.c" \
    -L"$LIB" -l:libdnnl.so.3 -Wl,-rpath,"$LIB"
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | xargs), $(nproc) threads"
for t in 1 2; do
    echo "== $t thread(s): Debian oneDNN $(dpkg-query -W -f='${Version}' libdnnl2 2>/dev/null || echo '?') dnnl_sgemm"
    "$DIR/sgemm26" "$t" "$ITERS"
    echo "== $t thread(s): PyPI oneDNN 3.2: dnnl_sgemm, then the matmul primitive"
    "$DIR/matmul32" "$t" "$ITERS"
done
