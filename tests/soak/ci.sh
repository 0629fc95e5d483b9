#!/usr/bin/env bash
# The soak test in 3 minutes (bench/soak.sh, same clients and checks) on the fixture's tiny
# weights at 60% of the calibrated rate: RSS growth under 5% from the end of the 1-minute
# warm-up to the end, p99 of the last 60 s interval within 1.5x of the first's, no 5xx, every
# acknowledged frame in its session exactly once, SSE without gaps. About 4 minutes in all
# (calibration included).
#
#   MSG_SERVER_BIN=target/debug/msg-server bash tests/soak/ci.sh
#
# Needs ../shared (MSG_SHARED_DIR); skips without it unless MSG_REQUIRE_SHARED=1. The JSON
# summary goes to $MSG_SOAK_OUT (default target/soak/ci.json); extra arguments go to soak.py.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
export MSG_SERVER_BIN="${MSG_SERVER_BIN:-$ROOT/target/debug/msg-server}"
# --detector-size 256: the fixture's random detector at the default 800 costs seconds a frame
# on a small CI machine, and every session's frames wait behind it (the applier keeps queue
# order, so --workers does not help): those stalls alone would set every interval's p99.
# --session-frames 60: sessions turn over within the calibration and warm-up, so the memory
# and the per-frame work of a steady state are reached before the first interval.
# --interval 60: a 30 s interval's p99 is its top 30 or so frames, which one scheduling
# hiccup of the ~70 client threads moves by 2x (one CI run: 74, 128, 123, 136, 112, 176 ms at
# the same frame rate); a minute's is steadier, and three of them still fit.
# --p99-extra-intervals 2: on a shared machine another job's burst (a build, a test suite)
# can starve the server for tens of seconds and double one interval's p99 (the table's
# other-CPU and model-ms columns show it); when that hits the last interval, up to two more
# are run and the last of them is judged. A server that really slows down fails them too.
# --rate-fraction 0.6: here the server shares two cores with its ~70 client threads, and the
# unpaced calibration overstates what it sustains once SSE, viewer and churn run beside the
# paced uploaders: at 0.8 it only just kept up (49-50 acknowledged frames/s against 52.9),
# where latency is queueing that wanders by 2x between 30 s intervals whatever the server
# does. With headroom, p99 is the server's own time per frame, which is what a slowdown or a
# leak moves. The hour-long run keeps the issue's 0.8 on real-size weights.
exec bash "$ROOT/bench/soak.sh" --tiny --minutes 3 --interval 60 --calibrate-seconds 30 \
    --serve-arg=--detector-size=256 --session-frames 60 --p99-extra-intervals 2 --rate-fraction 0.6 \
    --out "${MSG_SOAK_OUT:-$ROOT/target/soak/ci.json}" "$@"
