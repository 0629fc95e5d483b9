#!/usr/bin/env python3
"""Bounded load test on loopback: many concurrent sessions stream real frames into
`msg-server serve` until N seconds or M frames, whichever comes first. Reports frames/s,
p50/p99 latency of acknowledged frames, 429s (back-pressure: the client backs off and
re-sends), the server's RSS sampled from /proc/<pid>/status, and checks that every
2xx-acknowledged frame is in its session's final graph and nothing else is.

Exit status 1 if a frame was lost, an unexpected status came back, or RSS kept growing
(the last quarter of the run more than --rss-growth above the second quarter's peak).
"""

import argparse
import base64
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "pylib"))
from msg_http import free_port, http, rss_mb, wait_ready


@dataclass
class Stats:
    """What the clients saw, under one lock."""

    sent: int = 0
    ok: int = 0
    too_many: int = 0  # 429s
    other: list[tuple[int, Any]] = field(default_factory=list)
    lat: list[float] = field(default_factory=list)


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def main() -> None:
    p = argparse.ArgumentParser()
    for name in ("bin", "dinov2", "aomsg", "data"):
        p.add_argument(f"--{name}", required=True)
    p.add_argument("--video", default="41069025")
    p.add_argument("--sessions", type=int, default=32)
    p.add_argument("--seconds", type=float, default=30)
    p.add_argument("--max-frames", type=int, default=3000)
    p.add_argument("--queue-capacity", type=int, default=8)
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="passed as --workers when given (builds before it lack the flag)",
    )
    p.add_argument("--distinct-images", type=int, default=20)
    p.add_argument("--rss-growth", type=float, default=0.25)
    args = p.parse_args()

    with open(os.path.join(args.data, "refine_topo_gt.json")) as f:
        gt = json.load(f)
    names = sorted(gt["sampled_frames"])[: args.distinct_images]
    images = []
    for name in names:
        with open(
            os.path.join(args.data, f"{args.video}_frames", "lowres_wide", f"{args.video}_{name}.png"), "rb"
        ) as img:
            images.append(base64.b64encode(img.read()).decode())

    work = tempfile.mkdtemp(prefix="msg-load-")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    # The server writes the log through its own copy of the descriptor.
    with open(os.path.join(work, "server.log"), "w") as log:
        proc = subprocess.Popen(
            [
                args.bin,
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--detector",
                "off",
                "--dinov2",
                args.dinov2,
                "--aomsg",
                args.aomsg,
                "--data-dir",
                os.path.join(work, "data"),
                "--queue-capacity",
                str(args.queue_capacity),
                "--max-batch",
                str(args.max_batch),
            ]
            + (["--workers", str(args.workers)] if args.workers else []),
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_ready(base, proc)
        sids = [http("POST", base + "/v1/sessions", {})[1]["id"] for _ in range(args.sessions)]

        lock = threading.Lock()
        stats = Stats()
        acked: dict[str, list[str]] = {sid: [] for sid in sids}
        stop_at = time.time() + args.seconds
        max_frames: int = args.max_frames
        rss: list[tuple[float, float]] = []

        def budget_left() -> bool:
            with lock:
                return stats.ok < max_frames and time.time() < stop_at

        def client(k: int, sid: str) -> None:
            n = 0
            while budget_left():
                frame: dict[str, Any] = {
                    "frame_id": f"s{k}-{n:05d}",
                    "image_base64": images[(k + n) % len(images)],
                    "detections": [],
                }
                t = time.time()
                status, body = http("POST", f"{base}/v1/sessions/{sid}/frames", {"frames": [frame]})
                dt = time.time() - t
                with lock:
                    stats.sent += 1
                    if status == 200:
                        stats.ok += 1
                        stats.lat.append(dt)
                        acked[sid].append(frame["frame_id"])
                    elif status == 429:
                        stats.too_many += 1
                    else:
                        stats.other.append((status, body))
                if status == 200:
                    n += 1
                elif status == 429:
                    time.sleep(0.05)  # back off, then re-send the same frame
                else:
                    return

        def sampler() -> None:
            while proc.poll() is None and time.time() < stop_at + 5 and budget_left():
                rss.append((time.time(), rss_mb(proc.pid)))
                time.sleep(0.25)

        rss.append((time.time(), rss_mb(proc.pid)))
        started = time.time()
        threads = [threading.Thread(target=client, args=(k, sid)) for k, sid in enumerate(sids)]
        threads.append(threading.Thread(target=sampler))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.time() - started
        rss.append((time.time(), rss_mb(proc.pid)))

        lost, extra = 0, 0
        for sid in sids:
            _, g = http("GET", f"{base}/v1/sessions/{sid}/graph?format=node-link")
            present = [n["frame_id"] for n in g["nodes"] if n["type"] == "place"]
            lost += len(set(acked[sid]) - set(present))
            extra += len(set(present) - set(acked[sid]))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)

    lat_ms = [x * 1e3 for x in stats.lat]
    q = len(rss) // 4
    second_quarter = max(v for _, v in rss[q : 2 * q]) if q else rss[-1][1]
    last_quarter = max(v for _, v in rss[3 * q :]) if q else rss[-1][1]
    print(
        f"load: {args.sessions} sessions, {elapsed:.1f} s, queue capacity {args.queue_capacity}, "
        f"max batch {args.max_batch}, workers {args.workers or 'default'}"
    )
    print(
        f"  acknowledged {stats.ok} frames ({stats.ok / elapsed:.1f} frames/s), sent {stats.sent}, "
        f"429s {stats.too_many}, other errors {len(stats.other)}"
    )
    print(
        f"  latency of acknowledged frames: p50 {percentile(lat_ms, 0.5):.0f} ms, "
        f"p99 {percentile(lat_ms, 0.99):.0f} ms"
    )
    print(
        f"  server RSS: start {rss[0][1]:.0f} MiB, peak {max(v for _, v in rss):.0f} MiB, "
        f"end {rss[-1][1]:.0f} MiB ({len(rss)} samples); 2nd-quarter peak {second_quarter:.0f}, "
        f"last-quarter peak {last_quarter:.0f}"
    )
    print(
        f"  acknowledged frames missing from the graph: {lost}; "
        f"frames in the graph never acknowledged: {extra}"
    )
    failures = []
    if lost or extra:
        failures.append("lost or phantom frames")
    if stats.other:
        failures.append(f"unexpected replies: {stats.other[:3]}")
    if last_quarter > second_quarter * (1 + args.rss_growth):
        failures.append("RSS kept growing")
    if failures:
        print("FAIL: " + "; ".join(failures) + f" (server log in {work})")
        sys.exit(1)
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    print("PASS")


if __name__ == "__main__":
    main()
