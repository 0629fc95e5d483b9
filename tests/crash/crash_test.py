#!/usr/bin/env python3
"""Crash test: stream real frames to `msg-server serve`, SIGKILL it at random moments,
restart it on the same --data-dir, finish the stream, and check that the final graph equals
an uninterrupted run's and that every acknowledged frame survived.

Client rule after a restart (the one documented in the README): re-send the frame that was
in flight at the kill. 200 means it was not stored before the kill and is applied now; 409
`duplicate_frame` means it was stored (committed, but the reply was lost): treat it as
applied. A frame is acknowledged only by a 200, which the server sends after the store has
committed it, so an acknowledged frame is never lost.
"""

import argparse
import base64
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Optional

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "pylib"))
from msg_http import free_port, http, wait_ready

CLASSES = [
    "background",
    "bathtub",
    "bed",
    "cabinet",
    "chair",
    "dishwasher",
    "fireplace",
    "oven",
    "refrigerator",
    "shelf",
    "sink",
    "sofa",
    "stool",
    "stove",
    "table",
    "toilet",
    "tv_monitor",
    "washer",
    "unknown",
]


def log(msg: str) -> None:
    print(f"[crash_test] {msg}", file=sys.stderr, flush=True)


class Server:
    def __init__(self, args: argparse.Namespace, data_dir: str, log_path: str) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        cmd = [
            args.bin,
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--detector",
            "off",
            "--dinov2",
            args.dinov2,
            "--aomsg",
            args.aomsg,
            "--data-dir",
            data_dir,
            "--snapshot-every",
            str(args.snapshot_every),
        ]
        # The server writes the log through its own copy of the descriptor.
        with open(log_path, "a") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_ready(self.base, self.proc)
        except SystemExit as e:
            raise SystemExit(f"{e}; see {log_path}") from None

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=60)


def load_frames(data: str, video: str, n: int) -> list[dict[str, Any]]:
    with open(os.path.join(data, "refine_topo_gt.json")) as f:
        gt = json.load(f)
    label_of = {uid: (cls, CLASSES.index(cls)) for cls, uids in gt["uidmap"].items() for uid in uids}
    out = []
    for name in sorted(gt["sampled_frames"])[:n]:
        dets = [
            {
                "bbox": box,
                "label": label_of[uid][1],
                "uniq": f"{label_of[uid][0]}:{int(gt['obj2col'][uid])}",
                "score": 1.0,
            }
            for uid, box in gt["annotations"].get(name, {}).items()
        ]
        with open(os.path.join(data, f"{video}_frames", "lowres_wide", f"{video}_{name}.png"), "rb") as img:
            png = img.read()
        out.append({"frame_id": name, "image_base64": base64.b64encode(png).decode(), "detections": dets})
    return out


def send(base: str, sid: str, frame: dict[str, Any]) -> tuple[int, Any]:
    return http("POST", f"{base}/v1/sessions/{sid}/frames", {"frames": [frame]})


def graph(base: str, sid: str) -> tuple[Any, list[str]]:
    status, results = http("GET", f"{base}/v1/sessions/{sid}/graph?format=results&video_id=crash")
    assert status == 200, (status, results)
    status, nodes = http("GET", f"{base}/v1/sessions/{sid}/graph?format=node-link")
    assert status == 200, (status, nodes)
    return results, [n["frame_id"] for n in nodes["nodes"] if n["type"] == "place"]


def main() -> None:
    p = argparse.ArgumentParser()
    for name in ("bin", "dinov2", "aomsg", "data"):
        p.add_argument(f"--{name}", required=True)
    p.add_argument("--video", default="41069025")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--kills", type=int, default=6)
    p.add_argument("--snapshot-every", type=int, default=4)
    p.add_argument("--seed", type=int, default=int(time.time()))
    p.add_argument("--settings", default='{"box_source": "ground_truth"}')
    args = p.parse_args()
    rng = random.Random(args.seed)
    log(f"seed {args.seed}: {args.frames} frames, {args.kills} kills")
    frames = load_frames(args.data, args.video, args.frames)
    settings = json.loads(args.settings)
    # Kept on failure, with the server log, for a look.
    work = tempfile.mkdtemp(prefix="msg-crash-")
    log(f"work dir {work}")
    server_log = os.path.join(work, "server.log")

    # 1. The uninterrupted run, and how long a frame takes (to aim the kills).
    srv = Server(args, os.path.join(work, "reference"), server_log)
    status, body = http("POST", srv.base + "/v1/sessions", settings)
    assert status == 201, (status, body)
    ref_id = body["id"]
    started = time.time()
    for f in frames:
        status, body = send(srv.base, ref_id, f)
        assert status == 200, (f["frame_id"], status, body)
    per_frame = (time.time() - started) / len(frames)
    expected, expected_ids = graph(srv.base, ref_id)
    srv.stop()
    log(f"reference run: {per_frame * 1e3:.0f} ms per frame")

    # 2. The same stream with SIGKILLs at random frames, each at a random moment of its
    #    request (before, during or after the model run and the commit).
    data_dir = os.path.join(work, "crashing")
    srv = Server(args, data_dir, server_log)
    status, body = http("POST", srv.base + "/v1/sessions", settings)
    assert status == 201, (status, body)
    sid = body["id"]
    kill_at = set(rng.sample(range(len(frames)), min(args.kills, len(frames))))
    acked: list[str] = []
    outcomes: list[str] = []
    for i, f in enumerate(frames):
        if i in kill_at:
            result: dict[str, tuple[Optional[int], Any]] = {}
            t = threading.Thread(target=_try_send, args=(srv.base, sid, f, result))
            t.start()
            delay = rng.uniform(0, per_frame * 1.5)
            time.sleep(delay)
            srv.kill()
            t.join()
            killed_status = result["r"][0]
            if killed_status == 200:
                acked.append(f["frame_id"])
            srv = Server(args, data_dir, server_log)
            # Every acknowledged frame survived the kill.
            _, present = graph(srv.base, sid)
            missing = [x for x in acked if x not in present]
            assert not missing, f"acknowledged frames lost at kill {len(outcomes)}: {missing}"
            assert present == acked or present == [*acked, f["frame_id"]], (present, acked)
            if killed_status != 200:
                # In flight at the kill: the client retries; 409 means it was stored.
                retry, body = send(srv.base, sid, f)
                assert retry in (200, 409), (retry, body)
                if retry == 409:
                    assert body["error_type"] == "duplicate_frame", body
                acked.append(f["frame_id"])
                outcomes.append(f"frame {i} killed after {delay * 1e3:.0f} ms: in flight, retry -> {retry}")
            else:
                outcomes.append(f"frame {i} killed after {delay * 1e3:.0f} ms: acknowledged before the kill")
        else:
            status, body = send(srv.base, sid, f)
            assert status == 200, (f["frame_id"], status, body)
            acked.append(f["frame_id"])
    got, got_ids = graph(srv.base, sid)
    srv.stop()
    for o in outcomes:
        log(o)
    assert got_ids == expected_ids, "place order differs"
    assert got == expected, "the graph after the kills differs from the uninterrupted run"
    log(f"PASS: {len(outcomes)} kills, {len(acked)} frames, graph identical to the uninterrupted run")
    shutil.rmtree(work, ignore_errors=True)
    print(f"{len(outcomes)} passed, 0 failed")


def _try_send(
    base: str, sid: str, frame: dict[str, Any], result: dict[str, tuple[Optional[int], Any]]
) -> None:
    """result["r"] = the answer to `frame`, or (None, why) when the request failed."""
    try:
        result["r"] = send(base, sid, frame)
    except OSError as e:  # urllib.error.URLError is an OSError
        result["r"] = (None, str(e))


if __name__ == "__main__":
    main()
