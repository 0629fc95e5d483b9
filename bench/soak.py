#!/usr/bin/env python3
"""Soak test of `msg-server serve`: every kind of client at once for `--minutes`, at 80% of
the throughput a calibration measured first in the same run, with the server's memory, file
descriptors, throughput, latency and errors reported per interval and every acknowledged
frame checked to be in its session exactly once.

Clients (all at once):
  * multipart POST /frames (one frame a request, GT boxes of the real frames as detections);
  * NDJSON POST /stream (chunked upload, deltas read while uploading);
  * WebSocket /ws (minimal RFC 6455 client, tests/pylib/msg_http.py);
  * `--sse` subscribers of /events (default 50), reconnecting now and then with Last-Event-ID;
    each connection's event ids must run 1, 2, ... (or on from the resume point) with no gap
    or repeat, and one that sees its session deleted must have seen every acknowledged frame;
  * a viewer poller (view page, view/lod.json, view/graph.json, the graph in every format,
    thumbnails, /info, /metrics, the session list);
  * session churn: each uploader's session is verified and deleted after `--session-frames`
    frames and a new one created; a separate thread creates, reads and deletes empty ones;
  * with `--detector DIR`: one model-boxes session at a time (the server's GroundingDINO),
    one frame every `--model-boxes-period` seconds, recreated every `--model-boxes-frames`.

Phases: server start (own copy of the binary, fresh data dir), calibration (the same clients
unpaced for `--calibrate-seconds`, throughput over its second half; with `--calibrate
sustained`, the default for runs of 30 minutes or more, then up to `--sustain-steps` paced
steps that set the rate at which the model is busy `--rate-fraction` of the time, from its own
batch time in /metrics), a short settle at the paced rate (with `--steady-window`, until two
windows in a row acknowledge 95% of the target with a median queue wait that does not grow),
then the measured soak of `--minutes`. Per interval (`--interval`, default 300 s,
30 s for runs under 30 minutes): server RSS (/proc/PID/status VmRSS), open fds
(/proc/PID/fd), acknowledged frames/s, p50/p99 latency of acknowledged frames (uploads with
client boxes; model-boxes frames are reported apart), 5xx count; also 429s, SSE events, the CPU
the server, this client and the machine's other processes used (100 = one core), the load
average, and the p99 of each part of a frame's latency as the server reports it (queue wait,
model batch, the rest: store commit, apply, HTTP). To tell a slower model from a longer queue
and a slower machine: the model's own time per frame and its mean batch size (from /metrics),
the CPU time of a fixed SHA-256 probe in this process, and the CPU the hypervisor stole.

Checks (exit status 1 when one fails; the JSON summary goes to --out):
  * RSS growth after the warm-up: under 1% per 10 minutes (runs of 30 minutes or more, warm-up
    `--warmup-minutes`, default 10), or under 5% from the end of the warm-up (the first third
    of the run) to the end for shorter runs (`--rss-growth-pct` overrides the budget);
  * p99 of the last interval within `--p99-ratio` (1.5) x the first interval's (reported
    beside it, not judged: the first and last quarter of the run pooled, `p99_pooled`) (with
    `--p99-extra-intervals N`, a last interval over the limit is followed by up to N more and
    the last of them is judged: for machines whose other load comes in bursts);
  * with `--steady-window`: the queue became steady before the soak (the first interval is
    the p99 reference, so it must not be one of a growing queue);
  * no 5xx (HTTP statuses and in-band error lines of a 5xx kind), no other unexpected answer;
  * no acknowledged frame lost or present twice, nothing present that was not acknowledged;
  * SSE: no gap, repeat or missing delta.

Weights: `--dinov2 DIR --aomsg FILE` (e.g. the fixture's tiny ones), or `--random-weights DIR`:
DINOv2-base + AoMSG-S-4 at the published shapes with random values (N(0, 0.02), norms and layer
scales 1, as `msg-server bench` makes in memory), written once into DIR as safetensors.
"""

import argparse
import base64
import collections
import contextlib
import hashlib
import http.client as httpclient
import json
import math
import os
import random
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from typing import Any, Callable, Iterator, Optional, TypedDict, Union

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.dont_write_bytecode = True  # no __pycache__ left in the source tree
sys.path.insert(0, os.path.join(ROOT, "tests", "pylib"))
from msg_http import (  # noqa: E402 - imported once sys.path names tests/pylib (bytecode off first)
    WebSocket,
    WebSocketError,
    free_port,
    http,
    open_fds,
    rss_mb,
    wait_ready,
)

# error_type values of the 5xx statuses (src/server/error.rs, docs/api.md#errors).
FIVE_XX = {
    "internal",
    "model_error",
    "store_error",
    "not_ready",
    "store_unavailable",
    "session_owned_elsewhere",
    "session_moved",
}
# The published ARKitScenes classes, in the server's default prompt order.
CLASSES = [
    "cabinet",
    "refrigerator",
    "shelf",
    "stove",
    "bed",
    "sink",
    "washer",
    "toilet",
    "bathtub",
    "oven",
    "dishwasher",
    "fireplace",
    "stool",
    "chair",
    "table",
    "tv_monitor",
    "sofa",
]
PLAIN_KINDS = ("multipart", "ndjson", "websocket")
# An NDJSON upload that would send nothing for longer than this ends its body (the server's
# --body-timeout, 30 s by default, would cut it); its answers still come.
BODY_IDLE_S = 10.0


def _pct(xs: list[float], q: float) -> float:
    """The q-quantile of a non-empty list."""
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def percentile(xs: list[float], q: float) -> Optional[float]:
    return _pct(xs, q) if xs else None


def fmt(x: Optional[float], spec: str = ".0f") -> str:
    return "-" if x is None else format(x, spec)


# ---------------------------------------------------------------------------------------
# Random weights of the published shapes, written as safetensors (stdlib only).


def dinov2_base_tensors(
    hidden: int = 768, layers: int = 12, patch: int = 14, image: int = 518
) -> list[tuple[str, list[int]]]:
    g = image // patch
    t = [
        ("embeddings.cls_token", [1, 1, hidden]),
        ("embeddings.position_embeddings", [1, 1 + g * g, hidden]),
        ("embeddings.patch_embeddings.projection.weight", [hidden, 3, patch, patch]),
        ("embeddings.patch_embeddings.projection.bias", [hidden]),
        ("layernorm.weight", [hidden]),
        ("layernorm.bias", [hidden]),
    ]
    for i in range(layers):
        p = f"encoder.layer.{i}"
        for n in ("norm1", "norm2"):
            t += [(f"{p}.{n}.weight", [hidden]), (f"{p}.{n}.bias", [hidden])]
        for n in ("query", "key", "value"):
            t += [
                (f"{p}.attention.attention.{n}.weight", [hidden, hidden]),
                (f"{p}.attention.attention.{n}.bias", [hidden]),
            ]
        t += [
            (f"{p}.attention.output.dense.weight", [hidden, hidden]),
            (f"{p}.attention.output.dense.bias", [hidden]),
            (f"{p}.layer_scale1.lambda1", [hidden]),
            (f"{p}.layer_scale2.lambda1", [hidden]),
            (f"{p}.mlp.fc1.weight", [4 * hidden, hidden]),
            (f"{p}.mlp.fc1.bias", [4 * hidden]),
            (f"{p}.mlp.fc2.weight", [hidden, 4 * hidden]),
            (f"{p}.mlp.fc2.bias", [hidden]),
        ]
    return t


def aomsg_s4_tensors(
    h: int = 384, layers: int = 4, out: int = 1024, feature: int = 768, positions: int = 257
) -> list[tuple[str, list[int]]]:
    t = [
        ("whole_box", [4]),
        ("pos_embed", [1, positions, h]),
        ("box_emb.weight", [h, 4]),
        ("object_proj.weight", [h, feature]),
        ("place_proj.weight", [h, feature]),
        ("object_head.weight", [out, h]),
        ("object_head.bias", [out]),
        ("place_head.weight", [out, h]),
        ("place_head.bias", [out]),
        ("decoder.norm.weight", [h]),
        ("decoder.norm.bias", [h]),
    ]
    for i in range(layers):
        p = f"decoder.layers.{i}"
        for a in ("self_attn", "multihead_attn"):
            t += [
                (f"{p}.{a}.in_proj_weight", [3 * h, h]),
                (f"{p}.{a}.in_proj_bias", [3 * h]),
                (f"{p}.{a}.out_proj.weight", [h, h]),
                (f"{p}.{a}.out_proj.bias", [h]),
            ]
        t += [
            (f"{p}.linear1.weight", [4 * h, h]),
            (f"{p}.linear1.bias", [4 * h]),
            (f"{p}.linear2.weight", [h, 4 * h]),
            (f"{p}.linear2.bias", [h]),
        ]
        for n in (1, 2, 3):
            t += [(f"{p}.norm{n}.weight", [h]), (f"{p}.norm{n}.bias", [h])]
    return t


def write_random_safetensors(path: str, tensors: list[tuple[str, list[int]]], rng: random.Random) -> None:
    """Each tensor N(0, 0.02) (norm weights and layer scales 1, as `random_weights` in
    src/cli/bench.rs), drawn from a pool of Gaussian floats at random offsets: the values
    only have to be finite and of the right scale, so a benchmark costs what the real one does."""
    pool_n = 1_000_003  # prime: rows of any width do not repeat in step with the pool
    pool = struct.pack(f"<{pool_n}f", *(rng.gauss(0.0, 0.02) for _ in range(pool_n)))
    one = struct.pack("<f", 1.0)
    header: dict[str, dict[str, Any]] = {}
    offset = 0
    for name, shape in tensors:
        n = 4 * math.prod(shape)
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + n]}
        offset += n
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    tmp = path + ".part"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(head)) + head)
        for name, shape in tensors:
            n = 4 * math.prod(shape)
            if (name.endswith(".weight") and "norm" in name) or name.endswith("lambda1"):
                f.write(one * (n // 4))
                continue
            while n > 0:
                start = 4 * rng.randrange(pool_n)
                piece = pool[start : start + n]
                f.write(piece)
                n -= len(piece)
    os.replace(tmp, path)


def ensure_random_weights(root: str) -> tuple[str, str]:
    """DINOv2-base (`root/dinov2-base/`) and AoMSG-S-4 (`root/aomsg-s-4/aomsg.safetensors`)
    with random values; written once, reused while the stamp matches."""
    stamp = os.path.join(root, "soak-weights.json")
    want = {
        "dinov2": "base 768x12 heads 12 patch 14 image 518",
        "aomsg": "S-4 hidden 384 heads 6 layers 4 out 1024",
        "version": 1,
    }
    dinov2_dir, aomsg = (
        os.path.join(root, "dinov2-base"),
        os.path.join(root, "aomsg-s-4", "aomsg.safetensors"),
    )
    try:
        with open(stamp) as f:
            stamp_ok = json.load(f) == want
        if (
            stamp_ok
            and os.path.isfile(os.path.join(dinov2_dir, "model.safetensors"))
            and os.path.isfile(aomsg)
        ):
            return dinov2_dir, aomsg
    except (OSError, ValueError):
        pass
    print(f"soak: writing random weights of the published shapes into {root} (once)", flush=True)
    t = time.time()
    os.makedirs(dinov2_dir, exist_ok=True)
    os.makedirs(os.path.dirname(aomsg), exist_ok=True)
    rng = random.Random(20241)
    dinov2_config = {
        "architectures": ["Dinov2Model"],
        "model_type": "dinov2",
        "hidden_size": 768,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "patch_size": 14,
        "image_size": 518,
        "num_channels": 3,
        "layer_norm_eps": 1e-6,
        "mlp_ratio": 4,
        "qkv_bias": True,
        "use_swiglu_ffn": False,
        "hidden_act": "gelu",
        "layerscale_value": 1.0,
    }
    with open(os.path.join(dinov2_dir, "config.json"), "w") as f:
        json.dump(dinov2_config, f, indent=1)
    write_random_safetensors(os.path.join(dinov2_dir, "model.safetensors"), dinov2_base_tensors(), rng)
    with open(os.path.join(os.path.dirname(aomsg), "config.json"), "w") as f:
        json.dump({"num_heads": 6}, f)
    write_random_safetensors(aomsg, aomsg_s4_tensors(), rng)
    with open(stamp, "w") as f:
        json.dump(want, f)
    print(f"soak: random weights written in {time.time() - t:.0f} s", flush=True)
    return dinov2_dir, aomsg


# ---------------------------------------------------------------------------------------
# Frames: real images with their ground-truth boxes.


class Frame:
    __slots__ = ("b64", "dets", "dets_json", "name", "png")
    b64: str
    dets: list[dict[str, Any]]
    dets_json: str
    name: str
    png: bytes


def png_size(data: bytes) -> Optional[tuple[int, int]]:
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def load_frames(data_dir: str, video: str, n: int) -> list[Frame]:
    with open(os.path.join(data_dir, "refine_topo_gt.json")) as gt_file:
        gt = json.load(gt_file)
    uid_class = {uid: cls for cls, uids in gt.get("uidmap", {}).items() for uid in uids}
    names = sorted(gt["sampled_frames"])
    step = max(1, len(names) // n)
    frames = []
    for name in names[::step][:n]:
        f = Frame()
        f.name = name
        with open(
            os.path.join(data_dir, f"{video}_frames", "lowres_wide", f"{video}_{name}.png"), "rb"
        ) as img:
            f.png = img.read()
        f.b64 = base64.b64encode(f.png).decode()
        w, h = png_size(f.png) or (1 << 30, 1 << 30)
        dets = []
        for uid, box in gt.get("annotations", {}).get(name, {}).items():
            x1, y1, x2, y2 = (float(v) for v in box)
            x1, x2 = max(0.0, min(x1, w)), max(0.0, min(x2, w))
            y1, y2 = max(0.0, min(y1, h)), max(0.0, min(y2, h))
            if x2 <= x1 or y2 <= y1:
                continue
            cls = uid_class.get(uid, "object")
            d: dict[str, Any] = {"bbox": [x1, y1, x2, y2], "uniq": f"{cls}:{uid}"}
            if cls in CLASSES:
                d["label"] = CLASSES.index(cls)
            dets.append(d)
        f.dets = dets
        f.dets_json = json.dumps(dets)
        frames.append(f)
    return frames


# ---------------------------------------------------------------------------------------
# Bookkeeping.


# One phase bucket's counters (see Stats).
Bucket = TypedDict(
    "Bucket",
    {
        "frames": "collections.Counter[str]",
        "lat": "collections.defaultdict[str, list[float]]",
        "split": "list[tuple[float, float, float]]",
        "5xx": int,
        "429": int,
        "sse_events": int,
        "requests": int,
        "req_lat": "list[float]",
        "errors": int,
    },
)
BucketKey = Union[str, int]


class Stats:
    """Counters and latencies per phase bucket: "cal" (calibration), "settle", then the
    soak's intervals 0, 1, ... by time since its start."""

    def __init__(self, interval: float, n_intervals: int, duration: float) -> None:
        self.lock = threading.Lock()
        self.interval, self.n, self.duration = interval, n_intervals, duration
        # (t, latency ms) of every frame of a client-boxes upload, for the latency bins
        self.acks: list[tuple[float, float]] = []
        self.t0: Optional[float] = None
        self.phase = "cal"
        self.buckets: collections.defaultdict[BucketKey, Bucket] = collections.defaultdict(self._new)
        # unexpected answers / protocol breaks: (t, kind, text)
        self.errors: list[tuple[float, str, str]] = []
        self.counts: collections.Counter[str] = collections.Counter()

    @staticmethod
    def _new() -> Bucket:
        return {
            "frames": collections.Counter(),
            "lat": collections.defaultdict(list),
            "split": [],
            "5xx": 0,
            "429": 0,
            "sse_events": 0,
            "requests": 0,
            "req_lat": [],
            "errors": 0,
        }

    def key(self, t: float) -> BucketKey:
        if self.t0 is None or t < self.t0:
            return self.phase
        if t >= self.t0 + self.duration:
            return "drain"  # answers to what was in flight at the end
        return min(self.n - 1, int((t - self.t0) // self.interval))

    def bucket(self, t: Optional[float] = None) -> Bucket:
        return self.buckets[self.key(time.time() if t is None else t)]

    def ack(self, kind: str, latency_s: float, delta: Optional[dict[str, Any]] = None) -> None:
        """An acknowledged frame; `delta` (its FrameDelta) splits the latency into the
        server's queue wait, model batch and the rest (store commit, apply, HTTP)."""
        ms = latency_s * 1e3
        with self.lock:
            b = self.bucket()
            b["frames"][kind] += 1
            b["lat"][kind].append(ms)
            if kind in PLAIN_KINDS:
                self.acks.append((time.time(), ms))
                if delta is not None:
                    q, m = delta.get("queued_ms") or 0.0, delta.get("model_ms") or 0.0
                    b["split"].append((q, m, ms - q - m))

    def request(self, status: int, latency_s: float) -> None:
        with self.lock:
            b = self.bucket()
            b["requests"] += 1
            b["req_lat"].append(latency_s * 1e3)
            if status >= 500:
                b["5xx"] += 1

    def overloaded(self) -> None:
        with self.lock:
            self.bucket()["429"] += 1
            self.counts["429"] += 1

    def five_xx(self, kind: str, text: str) -> None:
        with self.lock:
            self.bucket()["5xx"] += 1
            self.counts["5xx"] += 1
            self.errors.append((time.time(), kind, "5xx: " + text[:300]))

    def error(self, kind: str, text: str) -> None:
        with self.lock:
            self.bucket()["errors"] += 1
            self.counts["errors"] += 1
            self.errors.append((time.time(), kind, text[:300]))

    def sse(self, n: int = 1) -> None:
        with self.lock:
            self.bucket()["sse_events"] += n

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counts[name] += n


class Session:
    def __init__(self, sid: str, kind: str) -> None:
        self.id, self.kind = sid, kind
        self.lock = threading.Lock()
        self.acked: collections.Counter[str] = collections.Counter()  # frame id -> times acknowledged
        self.applied_on_retry: set[str] = set()  # 409 duplicate_frame on a re-sent frame: applied before
        self.sent: set[str] = set()
        self.failed: set[str] = set()  # refused for good (not applied)
        self.deleted = False
        self.thumbs: list[str] = []

    def ack(self, fid: str) -> None:
        with self.lock:
            self.acked[fid] += 1
            if len(self.thumbs) < 64:
                self.thumbs.append(fid)

    def acknowledged(self) -> set[str]:
        with self.lock:
            return set(self.acked) | self.applied_on_retry


# A frame to send: (frame id, the frame, whether it is a re-send).
Todo = tuple[str, Frame, bool]


class Soak:
    def __init__(
        self, args: argparse.Namespace, base: str, host: str, port: int, frames: list[Frame], stats: Stats
    ) -> None:
        self.args, self.base, self.host, self.port = args, base, host, port
        self.frames, self.stats = frames, stats
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.live: dict[str, Session] = {}
        self.results: list[dict[str, Any]] = []  # per-session verification
        self.rate: Optional[float] = None  # frames/s per uploader; None: unpaced (calibration)
        self.sse_checks: collections.Counter[str] = collections.Counter()
        self.sse_conns: set[RawHTTP] = set()
        # (session id, frame id) -> when it was sent, until answered
        self.inflight: dict[tuple[str, str], float] = {}

    def sent(self, s: Session, fid: str) -> None:
        s.sent.add(fid)
        with self.lock:
            self.inflight[(s.id, fid)] = time.time()

    def answered(self, s: Session, fid: str) -> None:
        with self.lock:
            self.inflight.pop((s.id, fid), None)

    def oldest_inflight(self) -> Optional[float]:
        with self.lock:
            return min(self.inflight.values(), default=None)

    def end_streams(self) -> None:
        """At the end: wakes the SSE readers (their streams only end with a session)."""
        with self.lock:
            conns = list(self.sse_conns)
        for c in conns:
            c.close()

    # -- HTTP -----------------------------------------------------------------------------
    def request(
        self,
        method: str,
        path: str,
        body: Optional[bytes] = None,
        headers: Optional[dict[str, str]] = None,
        timeout: float = 300,
    ) -> tuple[int, dict[str, str], bytes, float]:
        """(status, headers, body bytes); raises OSError when no answer came."""
        t = time.time()
        conn = httpclient.HTTPConnection(self.host, self.port, timeout=timeout)
        try:
            conn.request(method, path, body=body, headers=headers or {})
            r = conn.getresponse()
            data = r.read()
            return r.status, dict((k.lower(), v) for k, v in r.getheaders()), data, time.time() - t
        finally:
            conn.close()

    def json_request(
        self, method: str, path: str, body: Any = None, kind: str = "control"
    ) -> tuple[int, Any]:
        data = None if body is None else json.dumps(body).encode()
        status, _, raw, dt = self.request(
            method, path, data, {"Content-Type": "application/json"} if data is not None else {}
        )
        self.stats.request(status, dt)
        if status >= 500:
            self.stats.five_xx(kind, f"{method} {path}: {status} {raw[:200]!r}")
        try:
            return status, json.loads(raw) if raw else None
        except ValueError:
            return status, raw

    # -- sessions -----------------------------------------------------------------------------
    def create_session(self, kind: str, body: Any) -> Optional[Session]:
        for _ in range(20):
            if self.stop.is_set():
                return None
            status, out = self.json_request("POST", "/v1/sessions", body, kind)
            if status == 201:
                s = Session(out["id"], kind)
                with self.lock:
                    self.live[s.id] = s
                return s
            if status == 429 or status >= 500:
                time.sleep(0.5)
                continue
            self.stats.error(kind, f"create session: {status} {out}")
            return None
        return None

    def random_live(self) -> Optional[Session]:
        with self.lock:
            live = [s for s in self.live.values() if not s.deleted]
        return random.choice(live) if live else None

    def verify(self, s: Session) -> dict[str, Any]:
        """Compares the session's acknowledged frames with its graph: each exactly once."""
        status, g = self.json_request("GET", f"/v1/sessions/{s.id}/graph?format=node-link", kind=s.kind)
        res: dict[str, Any] = {"id": s.id, "kind": s.kind}
        if status != 200:
            self.stats.error(s.kind, f"verify {s.id}: graph answered {status}")
            res.update(error=f"graph {status}", lost=-1, doubled=-1, phantom=-1)
            self.results.append(res)
            return res
        present = collections.Counter(n["frame_id"] for n in g["nodes"] if n.get("type") == "place")
        acked = s.acknowledged()
        lost = sorted(f for f in acked if present[f] == 0)
        doubled = sorted(f for f, c in present.items() if c > 1)
        phantom = sorted(f for f in present if f not in acked)
        double_acked = sorted(f for f, c in s.acked.items() if c > 1)
        st, info = self.json_request("GET", f"/v1/sessions/{s.id}", kind=s.kind)
        places = info["counts"]["places"] if st == 200 else None
        res.update(
            acknowledged=len(acked),
            places=sum(present.values()),
            counts_places=places,
            lost=len(lost),
            doubled=len(doubled) + len(double_acked),
            phantom=len(phantom),
            examples={"lost": lost[:5], "doubled": (doubled + double_acked)[:5], "phantom": phantom[:5]},
        )
        if places != sum(present.values()):
            self.stats.error(
                s.kind,
                f"session {s.id}: counts.places {places} but the graph has {sum(present.values())} "
                "place nodes",
            )
        self.results.append(res)
        return res

    def retire(self, s: Session) -> None:
        """Verifies a session, then deletes it (and checks it is gone)."""
        self.verify(s)
        s.deleted = True
        status, out = self.json_request("DELETE", f"/v1/sessions/{s.id}", kind=s.kind)
        if status != 204:
            self.stats.error(s.kind, f"delete {s.id}: {status} {out}")
        status, _ = self.json_request("GET", f"/v1/sessions/{s.id}", kind=s.kind)
        if status != 404:
            self.stats.error(s.kind, f"deleted session {s.id} answers {status}")
        with self.lock:
            self.live.pop(s.id, None)
        self.stats.count("sessions_deleted")

    # -- pacing ---------------------------------------------------------------------------
    def next_slot(self, last: float) -> float:
        """When an uploader that last sent at `last` may send again (no catching up)."""
        if self.rate is None:
            return time.time()
        return max(time.time(), last + 1.0 / self.rate)

    def sleep_until(self, t: float) -> bool:
        while not self.stop.is_set():
            d = t - time.time()
            if d <= 0:
                return True
            self.stop.wait(min(d, 0.5))
        return False

    # -- uploaders ----------------------------------------------------------------------------
    def session_cap(self, k: int, first: bool) -> int:
        cap: int = self.args.session_frames
        # Stagger the uploaders' first sessions so that churn is spread out from the start.
        return max(4, int(cap * (0.3 + 0.7 * ((k * 0.618) % 1.0)))) if first else cap

    def uploader(self, kind: str, k: int) -> None:
        rng = random.Random(k * 7919 + hash(kind) % 1000)
        first, last = True, 0.0
        while not self.stop.is_set():
            s = self.create_session(kind, {"box_source": "ground_truth"} if k % 2 else {})
            if s is None:
                self.stop.wait(1)
                continue
            cap = self.session_cap(k, first)
            first = False
            if kind == "multipart":
                last = self.multipart_session(s, k, cap, rng, last)
            else:
                last = self.pipelined_session(kind, s, k, cap, rng, last)
            if self.stop.is_set():
                break  # left for the final verification
            self.retire(s)

    def frame_for(self, rng: random.Random) -> Frame:
        return self.frames[rng.randrange(len(self.frames))]

    def multipart_body(self, fid: str, f: Frame, with_dets: bool = True) -> tuple[bytes, str]:
        boundary = "soak" + os.urandom(8).hex()
        parts = [
            f'--{boundary}\r\nContent-Disposition: form-data; name="{fid}"; filename="{f.name}.png"\r\n'
            f"Content-Type: image/png\r\n\r\n".encode(),
            f.png,
            b"\r\n",
        ]
        if with_dets:
            parts += [
                f'--{boundary}\r\nContent-Disposition: form-data; name="detections"\r\n'
                f'Content-Type: application/json\r\n\r\n{{"{fid}": {f.dets_json}}}\r\n'.encode()
            ]
        parts.append(f"--{boundary}--\r\n".encode())
        return b"".join(parts), f"multipart/form-data; boundary={boundary}"

    def post_frame(self, kind: str, s: Session, fid: str, f: Frame, with_dets: bool = True) -> bool:
        """One frame by multipart POST under the retry rule. True when acknowledged."""
        body, ctype = self.multipart_body(fid, f, with_dets)
        self.sent(s, fid)
        try:
            return self._post_frame(kind, s, fid, body, ctype)
        finally:
            self.answered(s, fid)

    def _post_frame(self, kind: str, s: Session, fid: str, body: bytes, ctype: str) -> bool:
        retry = False
        for _ in range(200):
            try:
                status, headers, raw, dt = self.request(
                    "POST", f"/v1/sessions/{s.id}/frames", body, {"Content-Type": ctype}
                )
            except OSError as e:
                self.stats.error(kind, f"POST frame {fid}: no answer ({e}); re-sending")
                retry = True
                self.stop.wait(0.5)
                continue
            self.stats.request(status, dt)
            if status == 200:
                s.ack(fid)
                try:
                    delta = json.loads(raw)["frames"][0]
                except (ValueError, KeyError, IndexError, TypeError):
                    delta = None
                self.stats.ack(kind, dt, delta)
                return True
            try:
                etype = json.loads(raw).get("error_type")
            except (ValueError, AttributeError):
                etype = None
            if status == 409 and etype == "duplicate_frame" and retry:
                with s.lock:
                    s.applied_on_retry.add(fid)
                return True
            if status == 429:
                self.stats.overloaded()
                self.stop.wait(0.05 + 0.1 * random.random())
                continue
            if status >= 500:
                self.stats.five_xx(kind, f"POST frame {fid}: {status} {raw[:200]!r}")
                if status == 503:
                    self.stop.wait(float(headers.get("retry-after", "0.5") or 0.5))
                    continue
                s.failed.add(fid)
                return False
            self.stats.error(kind, f"POST frame {fid}: {status} {raw[:200]!r}")
            s.failed.add(fid)
            return False
        s.failed.add(fid)
        return False

    def multipart_session(self, s: Session, k: int, cap: int, rng: random.Random, last: float) -> float:
        for n in range(cap):
            if not self.sleep_until(self.next_slot(last)):
                break
            last = time.time()
            self.post_frame("multipart", s, f"m{k}-{n:06d}", self.frame_for(rng))
        return last

    def pipelined_session(
        self, kind: str, s: Session, k: int, cap: int, rng: random.Random, last: float
    ) -> float:
        """NDJSON or WebSocket uploads into one session: connections of up to
        `--stream-frames` frames each, `--window` in flight, until `cap` are acknowledged."""
        todo: collections.deque[Todo] = collections.deque(
            (f"{kind[0]}{k}-{n:06d}", self.frame_for(rng), False) for n in range(cap)
        )
        while todo and not self.stop.is_set():
            last = self.pipelined_connection(kind, s, todo, last)
        return last

    def pipelined_connection(
        self, kind: str, s: Session, todo: collections.deque[Todo], last: float
    ) -> float:
        path = f"/v1/sessions/{s.id}/{'stream' if kind == 'ndjson' else 'ws'}"
        conn: Union[NdjsonUpload, WsUpload]
        try:
            conn = (
                NdjsonUpload(self.host, self.port, path)
                if kind == "ndjson"
                else WsUpload(self.host, self.port, path)
            )
        except WebSocketError as e:
            self.connection_refused(kind, s, e.status, e.body)
            return last
        except OSError as e:
            self.stats.error(kind, f"connect {path}: {e}")
            self.stop.wait(1)
            return last
        cv = threading.Condition()
        # frame id -> (sent at, frame, retry)
        pending: collections.OrderedDict[str, tuple[float, Frame, bool]] = collections.OrderedDict()
        state = {"done": False, "failed": False}

        def on_line(raw: bytes) -> None:
            try:
                obj = json.loads(raw)
            except ValueError:
                self.stats.error(kind, f"{path}: not JSON: {raw[:200]!r}")
                return
            fid = obj.get("frame_id")
            with cv:
                entry = pending.pop(fid, None)
                cv.notify_all()
            self.answered(s, fid)
            if entry is None:
                self.stats.error(kind, f"{path}: answer for a frame not in flight: {raw[:200]!r}")
                return
            sent_at, frame, retry = entry
            if "seq" in obj:
                s.ack(fid)
                self.stats.ack(kind, time.time() - sent_at, obj)
                return
            etype = obj.get("error_type")
            if etype == "overloaded":
                self.stats.overloaded()
                with cv:
                    todo.appendleft((fid, frame, retry))
                return
            if etype == "duplicate_frame" and retry:
                with s.lock:
                    s.applied_on_retry.add(fid)
                return
            if etype in FIVE_XX:
                self.stats.five_xx(kind, f"{path}: {raw[:200]!r}")
                if etype in ("not_ready", "store_unavailable", "session_moved", "session_owned_elsewhere"):
                    with cv:
                        todo.appendleft((fid, frame, retry))
                    return
            else:
                self.stats.error(kind, f"{path}: {raw[:200]!r}")
            s.failed.add(fid)

        def reader() -> None:
            try:
                for raw in conn.answers():
                    on_line(raw)
            except Exception as e:  # any break of the answer stream is reported
                if not state["done"]:
                    self.stats.error(kind, f"{path}: answer stream broke: {e!r}")
            finally:
                with cv:
                    state["failed"] = True
                    cv.notify_all()

        try:
            status = conn.start()
        except OSError as e:
            self.stats.error(kind, f"{path}: {e}")
            conn.abort()
            return last
        if status != 200:
            self.connection_refused(kind, s, status, conn.error_body())
            conn.abort()
            return last
        t_reader = threading.Thread(target=reader, daemon=True)
        t_reader.start()
        sent = 0
        try:
            while not self.stop.is_set():
                with cv:
                    # Wait for room in the window; with nothing left to send, wait for the
                    # answers in flight (an `overloaded` one puts its frame back).
                    while (
                        not state["failed"]
                        and not self.stop.is_set()
                        and (len(pending) >= self.args.window or (not todo and pending))
                    ):
                        if sent and time.time() - last > BODY_IDLE_S:
                            break
                        cv.wait(0.5)
                    if state["failed"] or self.stop.is_set() or not todo or len(pending) >= self.args.window:
                        break  # (a full window idle for BODY_IDLE_S: end the body, answers still come)
                if sent >= self.args.stream_frames:
                    break
                slot = self.next_slot(last)
                # The upload must not idle past the server's --body-timeout: end it instead.
                if sent and slot - last > BODY_IDLE_S:
                    break
                if not self.sleep_until(slot):
                    break
                with cv:
                    if not todo:
                        continue
                    fid, frame, retry = todo.popleft()
                    pending[fid] = (time.time(), frame, retry)
                self.sent(s, fid)
                last = time.time()
                conn.send(
                    f'{{"frame_id":"{fid}","image_base64":"{frame.b64}","detections":{frame.dets_json}}}'
                )
                sent += 1
            conn.finish()
            with cv:
                deadline = time.time() + 600
                while pending and not state["failed"] and time.time() < deadline:
                    cv.wait(0.5)
        except OSError as e:
            self.stats.error(kind, f"{path}: send failed: {e}")
        finally:
            state["done"] = True
            with contextlib.suppress(OSError):
                conn.close()  # WebSocket: the close handshake; the reader sees the server's close
            t_reader.join(10)
            conn.abort()
            t_reader.join(10)
        with cv:
            lost = list(pending.items())
            pending.clear()
        for fid, _ in lost:
            self.answered(s, fid)
        if lost:
            self.stats.error(kind, f"{path}: {len(lost)} frames sent without an answer; re-sending them")
            for fid, (_, frame, _) in reversed(lost):
                todo.appendleft((fid, frame, True))
        return last

    def connection_refused(self, kind: str, s: Session, status: Optional[int], body: bytes) -> None:
        if status is not None and status >= 500:
            self.stats.five_xx(kind, f"{kind} on {s.id}: {status} {body[:200]!r}")
        else:
            self.stats.error(kind, f"{kind} on {s.id}: {status} {body[:200]!r}")
        self.stop.wait(1)

    # -- model boxes ------------------------------------------------------------------------
    def model_boxes(self) -> None:
        """One model-boxes session at a time, one frame every `--model-boxes-period` seconds,
        the same images in the same order in every session: its cost (a detector run that
        holds a model thread, the boxes it finds) stays the same through the run."""
        n_sessions = 0
        next_at = time.time()
        while not self.stop.is_set():
            s = self.create_session(
                "model_boxes", {"model_boxes": {"box_threshold": self.args.model_boxes_threshold}}
            )
            if s is None:
                self.stop.wait(1)
                continue
            n_sessions += 1
            for n in range(self.args.model_boxes_frames):
                next_at = max(time.time(), next_at + self.args.model_boxes_period)
                if not self.sleep_until(next_at):
                    break
                frame = self.frames[(n * 7) % len(self.frames)]
                self.post_frame("model_boxes", s, f"d{n_sessions}-{n:05d}", frame, with_dets=False)
            if self.stop.is_set():
                break
            self.retire(s)

    # -- SSE ------------------------------------------------------------------------------------
    def sse_subscriber(self, i: int) -> None:
        rng = random.Random(1000 + i)
        resume: Optional[tuple[Session, int]] = None  # (session, last seq) to reconnect to with Last-Event-ID
        while not self.stop.is_set():
            s: Optional[Session]
            after: Optional[int]
            if resume and not resume[0].deleted and rng.random() < 0.5:
                s, after = resume
            else:
                s, after = self.random_live(), None
            resume = None
            if s is None:
                self.stop.wait(0.5)
                continue
            headers = {"Accept": "text/event-stream"}
            if after is not None:
                headers["Last-Event-ID"] = str(after)
            try:
                conn = RawHTTP(
                    self.host, self.port, "GET", f"/v1/sessions/{s.id}/events", headers, timeout=45
                )
                status = conn.status
            except OSError as e:
                self.stats.error("sse", f"events {s.id}: {e}")
                self.stop.wait(1)
                continue
            if status != 200:
                body = conn.read_all()
                conn.close()
                if status == 404 and s.deleted:
                    continue
                (self.stats.five_xx if status >= 500 else self.stats.error)(
                    "sse", f"events {s.id}: {status} {body[:200]!r}"
                )
                self.stop.wait(1)
                continue
            self.stats.count("sse_connections")
            with self.lock:
                self.sse_conns.add(conn)
            expect = 1 if after is None else after + 1
            leave_at = time.time() + rng.uniform(*self.args.sse_reconnect)
            ended, last = False, after
            try:
                for seq, _data in conn.sse_events():
                    if seq is None:
                        if self.stop.is_set() or time.time() > leave_at:
                            break
                        continue
                    if seq != expect:
                        self.stats.error(
                            "sse", f"events {s.id}: id {seq} where {expect} was due (after {after})"
                        )
                        self.sse_checks["gaps"] += 1
                    expect = seq + 1
                    last = seq
                    self.stats.sse()
                    if self.stop.is_set() or time.time() > leave_at:
                        break
                else:
                    ended = True
            except socket.timeout:
                self.stats.error("sse", f"events {s.id}: no data or keep-alive for 45 s")
            except (OSError, EOFError, ValueError) as e:
                if not self.stop.is_set():
                    self.stats.error("sse", f"events {s.id}: {e!r}")
            finally:
                with self.lock:
                    self.sse_conns.discard(conn)
                conn.close()
            if ended and not self.stop.is_set():
                # The stream ends when its session is deleted (or the server stops).
                if not s.deleted:
                    self.stats.error("sse", f"events {s.id}: ended while the session is live")
                else:
                    n = len(s.acknowledged())
                    self.sse_checks["complete_checked"] += 1
                    if (last or 0) != n:
                        self.sse_checks["incomplete"] += 1
                        self.stats.error(
                            "sse",
                            f"events {s.id}: the stream ended at id {last} but {n} frames were acknowledged",
                        )
            elif last is not None:
                resume = (s, last)

    # -- viewer and control traffic -------------------------------------------------------
    def get(
        self, path: str, s: Optional[Session] = None, accept: tuple[int, ...] = (200,)
    ) -> tuple[Optional[int], Optional[bytes]]:
        try:
            status, _, raw, dt = self.request("GET", path, timeout=120)
        except OSError as e:
            self.stats.error("viewer", f"GET {path}: {e}")
            return None, None
        self.stats.request(status, dt)
        if status in accept:
            return status, raw
        if status == 404 and s is not None and s.deleted:
            return status, None
        (self.stats.five_xx if status >= 500 else self.stats.error)(
            "viewer", f"GET {path}: {status} {raw[:200]!r}"
        )
        return status, None

    def viewer(self) -> None:
        rounds = 0
        while not self.stop.is_set():
            rounds += 1
            s = self.random_live()
            if s is not None:
                p = f"/v1/sessions/{s.id}"
                self.get(f"{p}/view", s)
                st, raw = self.get(f"{p}/view/lod.json", s)
                if st == 200 and raw is not None:
                    lod = json.loads(raw).get("lod") or {}
                    while lod.get("next_offset") is not None and not self.stop.is_set():
                        st, raw = self.get(f"{p}/view/lod.json?offset={lod['next_offset']}", s)
                        lod = (json.loads(raw).get("lod") or {}) if st == 200 and raw is not None else {}
                self.get(f"{p}/view/graph.json", s)
                self.get(f"{p}/graph?format=node-link", s)
                with s.lock:
                    thumbs = list(s.thumbs)
                if thumbs:
                    self.get(f"{p}/frames/{random.choice(thumbs)}/thumbnail", s, accept=(200,))
                if rounds % 5 == 0:
                    for fmt_ in ("results", "graphml", "pairs"):
                        self.get(f"{p}/graph?format={fmt_}", s)
                    self.get("/v1/sessions")
                    self.get("/info")
                    self.get("/metrics")
                    self.get("/health")
                self.stats.count("viewer_rounds")
            self.stop.wait(self.args.viewer_period)

    def churn(self) -> None:
        rng = random.Random(99)
        while not self.stop.is_set():
            body = rng.choice(
                [
                    None,
                    {},
                    {"pp_threshold": round(rng.uniform(0.1, 0.9), 3)},
                    {"object_threshold": round(rng.uniform(0.1, 0.9), 3), "box_source": "ground_truth"},
                ]
            )
            s = self.create_session("churn", body)
            if s is not None:
                st, _ = self.json_request("GET", f"/v1/sessions/{s.id}", kind="churn")
                if st != 200:
                    self.stats.error("churn", f"GET new session {s.id}: {st}")
                self.retire(s)
                self.stats.count("churn_sessions")
            self.stop.wait(self.args.churn_period)


# ---------------------------------------------------------------------------------------
# Raw HTTP/1.1 for the streaming routes (request body and answer at the same time).


class RawHTTP:
    """One HTTP/1.1 exchange on a plain socket: sends the head (and a body when given),
    reads the status and headers; the body is then read with `read_all`, `lines` or
    `sse_events` (chunked or not)."""

    def __init__(
        self,
        host: str,
        port: int,
        method: str,
        path: str,
        headers: dict[str, str],
        body: Optional[bytes] = None,
        timeout: float = 120,
        send_head_only: bool = False,
    ) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.buf = bytearray()
        head = f"{method} {path} HTTP/1.1\r\nHost: {host}:{port}\r\n" + "".join(
            f"{k}: {v}\r\n" for k, v in headers.items()
        )
        if body is not None:
            head += f"Content-Length: {len(body)}\r\n"
        self.sock.sendall((head + "\r\n").encode() + (body or b""))
        self.status = 0  # until the head is read
        self.headers: dict[str, str] = {}
        self.chunked = False
        self.length: Optional[int] = None
        if not send_head_only:
            self.read_head()

    def read_head(self) -> int:
        raw = self._until(b"\r\n\r\n").decode("latin-1")
        line, *rest = raw.split("\r\n")
        self.status = int(line.split()[1])
        self.headers = {k.strip().lower(): v.strip() for k, v in (r.split(":", 1) for r in rest if ":" in r)}
        self.chunked = "chunked" in self.headers.get("transfer-encoding", "").lower()
        self.length = int(self.headers["content-length"]) if "content-length" in self.headers else None
        return self.status

    def _fill(self) -> None:
        chunk = self.sock.recv(262144)
        if not chunk:
            raise EOFError("connection closed")
        self.buf += chunk

    def _until(self, marker: bytes) -> bytes:
        while marker not in self.buf:
            self._fill()
        i = self.buf.index(marker) + len(marker)
        out = bytes(self.buf[:i])
        del self.buf[:i]
        return out

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def chunks(self) -> Iterator[bytes]:
        """The body's pieces as they arrive; ends with the body."""
        if self.chunked:
            while True:
                size = int(self._until(b"\r\n").split(b";")[0].strip(), 16)
                if size == 0:
                    self._until(b"\r\n")
                    return
                yield self._take(size)
                self._take(2)
        elif self.length is not None:
            left = self.length
            while left > 0:
                if not self.buf:
                    self._fill()
                piece = bytes(self.buf[:left])
                del self.buf[: len(piece)]
                left -= len(piece)
                yield piece
        else:
            while True:
                if self.buf:
                    yield bytes(self.buf)
                    self.buf.clear()
                try:
                    self._fill()
                except EOFError:
                    return

    def read_all(self) -> bytes:
        try:
            return b"".join(self.chunks())
        except (OSError, EOFError, ValueError):
            return b""

    def lines(self) -> Iterator[bytes]:
        rest = b""
        for piece in self.chunks():
            rest += piece
            *full, rest = rest.split(b"\n")
            for line in full:
                if line.strip():
                    yield line
        if rest.strip():
            yield rest

    def sse_events(self) -> Iterator[Union[tuple[int, bytes], tuple[None, None]]]:
        """(id, data) of each event, (None, None) for a comment (keep-alive)."""
        eid: Optional[bytes] = None
        data: list[bytes] = []
        for line in self.lines_keep_blank():
            line = line.rstrip(b"\r")
            if not line:
                if data:
                    if eid is None:
                        raise TypeError("an SSE event without an id")
                    yield int(eid), b"\n".join(data)
                eid, data = None, []
            elif line.startswith(b":"):
                yield None, None  # a keep-alive: lets the reader look at the clock
            elif line.startswith(b"id:"):
                eid = line[3:].strip()
            elif line.startswith(b"data:"):
                data.append(line[5:].lstrip(b" ") if line[5:6] == b" " else line[5:])

    def lines_keep_blank(self) -> Iterator[bytes]:
        rest = b""
        for piece in self.chunks():
            rest += piece
            *full, rest = rest.split(b"\n")
            yield from full

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()


class NdjsonUpload:
    """POST /stream with a chunked NDJSON body sent while its answer lines are read."""

    def __init__(self, host: str, port: int, path: str) -> None:
        self.http = RawHTTP(
            host,
            port,
            "POST",
            path,
            {"Content-Type": "application/x-ndjson", "Transfer-Encoding": "chunked"},
            timeout=300,
            send_head_only=True,
        )
        self._body = b""

    def start(self) -> int:
        # The answer's head comes once the server has begun the stream (it does not wait
        # for the body); a first frame is not needed to get it.
        return self.http.read_head()

    def error_body(self) -> bytes:
        return self.http.read_all()

    def send(self, line: str) -> None:
        data = (line + "\n").encode()
        self.http.sock.sendall(f"{len(data):x}\r\n".encode() + data + b"\r\n")

    def finish(self) -> None:
        self.http.sock.sendall(b"0\r\n\r\n")

    def answers(self) -> Iterator[bytes]:
        return self.http.lines()

    def abort(self) -> None:
        self.http.close()

    def close(self) -> None:
        pass  # the answer ends after the last line; abort() closes the socket


class WsUpload:
    """The same over /ws: one FrameIn text message out, one answer message back."""

    def __init__(self, host: str, port: int, path: str) -> None:
        self.ws = WebSocket(host, port, path, timeout=300)

    def start(self) -> int:
        return 200

    def error_body(self) -> bytes:
        return b""

    def send(self, line: str) -> None:
        self.ws.send_text(line)

    def finish(self) -> None:
        pass  # closed once every answer is in (close())

    def answers(self) -> Iterator[bytes]:
        while True:
            op, payload = self.ws.recv()
            if op == 0x8:
                return
            yield payload

    def abort(self) -> None:
        self.ws.abort()

    def close(self) -> None:
        self.ws.send_frame(0x8, struct.pack("!H", 1000))


# ---------------------------------------------------------------------------------------


def main() -> None:
    p = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--bin", required=True, help="msg-server binary (copied before the run)")
    p.add_argument("--dinov2", help="DINOv2 folder (with --aomsg)")
    p.add_argument("--aomsg", help="AoMSG checkpoint (with --dinov2)")
    p.add_argument(
        "--random-weights",
        metavar="DIR",
        help="write (once) and use random weights of the published shapes in DIR",
    )
    p.add_argument(
        "--detector", help="GroundingDINO folder: adds a model-boxes session (default or `off`: none)"
    )
    p.add_argument(
        "--data",
        required=True,
        help="MSG-format video folder (refine_topo_gt.json, <video>_frames/lowres_wide)",
    )
    p.add_argument("--video", default="41069025")
    p.add_argument("--minutes", type=float, default=60)
    p.add_argument(
        "--interval",
        type=float,
        help="seconds per report interval (default 300, or 30 for runs under 30 minutes)",
    )
    p.add_argument(
        "--warmup-minutes", type=float, help="RSS warm-up (default 10, or a third of runs under 30 minutes)"
    )
    p.add_argument(
        "--rss-growth-pct",
        type=float,
        help="RSS growth allowed from the end of the warm-up to the end "
        "(default 1%% per 10 minutes, or 5%% for runs under 30 minutes)",
    )
    p.add_argument(
        "--p99-ratio", type=float, default=1.5, help="last interval's p99 at most this times the first's"
    )
    p.add_argument(
        "--p99-extra-intervals",
        type=int,
        default=0,
        help="when the last interval's p99 is over the limit, run up to this many more intervals and "
        "judge the last of them (for machines whose other load comes in bursts; every interval is reported)",
    )
    p.add_argument(
        "--calibrate-seconds",
        type=float,
        help="unpaced calibration (default 60, or 30 for runs under 30 minutes)",
    )
    p.add_argument(
        "--rate-fraction",
        type=float,
        default=0.8,
        help="target rate as a fraction of the calibrated throughput",
    )
    p.add_argument("--rate", type=float, help="target frames/s of the uploaders (skips the calibration)")
    p.add_argument(
        "--calibrate",
        choices=("unpaced", "sustained"),
        help="unpaced: the target is --rate-fraction of the unpaced throughput; sustained: from there, "
        "paced steps of --sustain-seconds each set the rate at which the model is busy --rate-fraction "
        "of the time, from the model's own time in /metrics (default: sustained for runs of 30 minutes "
        "or more, unpaced for shorter ones)",
    )
    p.add_argument(
        "--sustain-seconds",
        type=float,
        default=120,
        help="one paced calibration step (its last 2/3 measured)",
    )
    p.add_argument("--sustain-steps", type=int, default=3, help="at most this many paced calibration steps")
    p.add_argument(
        "--settle-seconds", type=float, default=15, help="paced, unmeasured, between calibration and soak"
    )
    p.add_argument(
        "--steady-window",
        type=float,
        help="the soak starts once two windows of this many seconds in a row were steady: uploads "
        "acknowledged at >= 95%% of the target and the median queue wait not growing (default 60 for "
        "runs of 30 minutes or more; 0, the default for shorter runs, starts after the settle)",
    )
    p.add_argument(
        "--steady-max-seconds", type=float, default=600, help="give up waiting for a steady queue after this"
    )
    p.add_argument("--multipart", type=int, default=4, help="multipart uploaders")
    p.add_argument("--ndjson", type=int, default=2, help="NDJSON /stream uploaders")
    p.add_argument("--websocket", type=int, default=2, help="WebSocket uploaders")
    p.add_argument("--window", type=int, default=3, help="frames in flight per NDJSON / WebSocket uploader")
    p.add_argument("--stream-frames", type=int, default=25, help="frames per NDJSON / WebSocket connection")
    p.add_argument(
        "--session-frames",
        type=int,
        default=120,
        help="frames per uploader session before it is verified and deleted",
    )
    p.add_argument("--sse", type=int, default=50, help="SSE subscribers")
    p.add_argument(
        "--sse-reconnect",
        type=float,
        nargs=2,
        default=(10, 40),
        metavar=("MIN", "MAX"),
        help="an SSE subscriber leaves after a random time in this range and resumes with Last-Event-ID "
        "(or moves on)",
    )
    p.add_argument("--viewer-period", type=float, default=2)
    p.add_argument("--churn-period", type=float, default=3)
    p.add_argument(
        "--model-boxes-period",
        type=float,
        default=7.5,
        help="seconds between model-boxes frames (7.5: the same number in every 30 s or 300 s interval)",
    )
    p.add_argument("--model-boxes-frames", type=int, default=15, help="frames per model-boxes session")
    p.add_argument(
        "--model-boxes-threshold",
        type=float,
        default=0.9,
        help="its box_threshold (random detector weights find hundreds of boxes at the default)",
    )
    p.add_argument("--distinct-images", type=int, default=40)
    p.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        help="extra `serve` flag (repeatable), e.g. --serve-arg=--workers=2",
    )
    p.add_argument("--out", help="JSON summary")
    p.add_argument(
        "--keep", action="store_true", help="keep the work folder (server log, data) even on success"
    )
    args = p.parse_args()
    if args.detector in ("off", "none", ""):
        args.detector = None

    short = args.minutes < 30
    interval = args.interval or (30.0 if short else 300.0)
    duration = args.minutes * 60
    n_intervals = max(1, math.ceil(duration / interval - 1e-9))
    warmup = (
        (args.warmup_minutes * 60) if args.warmup_minutes is not None else (duration / 3 if short else 600.0)
    )
    warmup = min(warmup, duration * 0.75)
    calibrate = args.calibrate_seconds if args.calibrate_seconds is not None else (30.0 if short else 60.0)
    calibrate_mode = args.calibrate or ("unpaced" if short else "sustained")
    steady_window = args.steady_window if args.steady_window is not None else (0.0 if short else 60.0)
    workers = serve_workers(args.serve_arg)
    if args.rss_growth_pct is not None:
        rss_budget = args.rss_growth_pct
    elif short:
        rss_budget = 5.0
    else:
        rss_budget = 1.0 * (duration - warmup) / 600.0

    if args.random_weights:
        dinov2, aomsg = ensure_random_weights(args.random_weights)
        weights = "random, published shapes (DINOv2-base + AoMSG-S-4)"
    elif args.dinov2 and args.aomsg:
        dinov2, aomsg, weights = args.dinov2, args.aomsg, "given"
    else:
        p.error("give --dinov2 and --aomsg, or --random-weights DIR")
    frames = load_frames(args.data, args.video, args.distinct_images)

    work = tempfile.mkdtemp(prefix="msg-soak-")
    binary = os.path.join(work, "msg-server")
    shutil.copy2(args.bin, binary)
    port = free_port()
    host = "127.0.0.1"
    base = f"http://{host}:{port}"
    log_path = os.path.join(work, "server.log")
    cmd = [
        binary,
        "serve",
        "--host",
        host,
        "--port",
        str(port),
        "--dinov2",
        dinov2,
        "--aomsg",
        aomsg,
        "--data-dir",
        os.path.join(work, "data"),
        "--detector",
        args.detector or "off",
        *args.serve_arg,
    ]
    started = time.time()
    # The server writes the log through its own copy of the descriptor.
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    stats = Stats(interval, n_intervals, duration)
    soak = Soak(args, base, host, port, frames, stats)
    # (t, rss MiB, fds, server CPU s, this process's CPU s, load average, host busy CPU s)
    samples: list[tuple[float, float, int, float, float, float, float]] = []
    db_sizes: list[tuple[float, float]] = []  # (t, MiB of the data dir)
    # (t, CPU ms of the fixed probe, stolen CPU s so far, the model's counters), every 30 s
    # or often enough for four in an interval.
    probes: list[tuple[float, float, float, dict[str, float]]] = []
    probe_every = max(5, min(30, int(interval // 4)))
    summary: dict[str, Any] = {
        "command": "bench/soak.py",
        "minutes": args.minutes,
        "interval_s": interval,
        "weights": weights,
        "dinov2": dinov2,
        "aomsg": aomsg,
        "detector": args.detector,
        "serve_args": args.serve_arg,
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
    }
    failures: list[str] = []
    threads: list[threading.Thread] = []
    extra: list[dict[str, Any]] = []  # intervals added because the last one's p99 was over the limit
    server_died = threading.Event()
    try:
        wait_ready(base, proc, seconds=900)
        ready_s = time.time() - started
        _, info = http("GET", base + "/info")
        summary["server"] = {
            "ready_s": round(ready_s, 1),
            "model": info.get("model"),
            "limits": info.get("limits"),
            "pid": proc.pid,
        }
        if args.detector:
            deadline = time.time() + 600
            while True:
                det = http("GET", base + "/info")[1]["detector"]
                if det["status"] == "ready":
                    break
                if det["status"] == "failed" or time.time() > deadline:
                    raise SystemExit(f"detector not ready: {det}")
                time.sleep(0.5)
        print(f"soak: server ready in {ready_s:.1f} s ({weights}); work folder {work}", flush=True)

        def sampler() -> None:
            while not soak.stop.is_set():
                if proc.poll() is not None:
                    server_died.set()
                    stats.error("server", f"the server exited with {proc.returncode}")
                    soak.stop.set()
                    return
                samples.append(
                    (
                        time.time(),
                        rss_mb(proc.pid),
                        open_fds(proc.pid),
                        cpu_seconds(proc.pid),
                        sum(os.times()[:2]),
                        os.getloadavg()[0],
                        host_busy_seconds(),
                    )
                )
                if len(samples) % 10 == 1:
                    db_sizes.append((time.time(), dir_mib(os.path.join(work, "data"))))
                if len(samples) % probe_every == 1:
                    probes.append((time.time(), cpu_probe_ms(), host_steal_seconds(), model_counters(base)))
                soak.stop.wait(1.0)

        def guarded(target: Callable[..., None], *a: Any) -> None:
            try:
                target(*a)
            except Exception as e:  # a client that dies fails the run
                import traceback

                stats.error(
                    "client", f"{target.__name__}{a}: crashed: {e!r}: {traceback.format_exc()[-600:]}"
                )

        def start(target: Callable[..., None], *a: Any) -> None:
            t = threading.Thread(target=guarded, args=(target, *a), daemon=True)
            t.start()
            threads.append(t)

        start(sampler)
        k = 0
        for kind in PLAIN_KINDS:
            for _ in range(getattr(args, kind)):
                start(soak.uploader, kind, k)
                k += 1
        n_uploaders = k
        time.sleep(1.0)
        for i in range(args.sse):
            start(soak.sse_subscriber, i)
        start(soak.viewer)
        start(soak.churn)
        if args.detector:
            start(soak.model_boxes)

        # Calibration: the same clients unpaced; throughput of the uploaders over the second half.
        if args.rate:
            target = args.rate
            summary["calibration"] = {"skipped": True}
        else:
            print(f"soak: calibrating for {calibrate:.0f} s (every client, uploads unpaced)", flush=True)
            time.sleep(calibrate / 2)
            with stats.lock:
                stats.phase = "cal2"
            time.sleep(calibrate / 2)
            b = stats.buckets["cal2"]
            n_plain = plain_frames(b)
            measured = n_plain / (calibrate / 2)
            lat = plain_latencies(b)
            target = args.rate_fraction * measured
            summary["calibration"] = {
                "seconds": calibrate,
                "frames_per_s": round(measured, 2),
                "frames": n_plain,
                "p50_ms": percentile(lat, 0.5),
                "p99_ms": percentile(lat, 0.99),
                "by_kind": dict(b["frames"]),
            }
            print(
                f"soak: calibrated {measured:.2f} frames/s (p50 {fmt(percentile(lat, 0.5))} ms, "
                f"p99 {fmt(percentile(lat, 0.99))} ms); target {target:.2f} frames/s",
                flush=True,
            )
            if n_plain == 0:
                raise SystemExit("calibration acknowledged no frame")
            summary["calibration"]["mode"] = calibrate_mode
            if calibrate_mode == "sustained":
                target, steps = sustained_rate(soak, stats, base, target, n_uploaders, workers)
                summary["calibration"]["sustained_steps"] = steps
        summary["target_frames_per_s"] = round(target, 3)
        with stats.lock:
            stats.phase = "settle"
        soak.rate = target / n_uploaders
        # Settle: paced, unmeasured, at least --settle-seconds and until every frame sent
        # during the calibration is answered (its queue has drained).
        t_cal = time.time()
        time.sleep(args.settle_seconds)
        while (
            (soak.oldest_inflight() or t_cal) < t_cal and time.time() < t_cal + 600 and not soak.stop.is_set()
        ):
            time.sleep(0.5)
        summary["settle_s"] = round(time.time() - t_cal, 1)
        if steady_window > 0:
            summary["steady"] = wait_steady(soak, stats, target, steady_window, args.steady_max_seconds)

        t0 = time.time()
        with stats.lock:
            stats.t0 = t0
        print(
            f"soak: {args.minutes:g} min at {target:.2f} frames/s ({n_uploaders} uploaders, "
            f"{args.sse} SSE subscribers, viewer, churn{', model boxes' if args.detector else ''}); "
            f"intervals of {interval:g} s",
            flush=True,
        )
        print(header_line(), flush=True)
        i = 0
        while True:
            end = t0 + min(duration, (i + 1) * interval)
            while time.time() < end and not soak.stop.is_set():
                time.sleep(min(1.0, max(0.0, end - time.time())))
            if soak.stop.is_set():
                break
            row = interval_row(stats, samples, i, t0, interval, duration, probes)
            print(row_line(row), flush=True)
            i += 1
            if i < n_intervals:
                continue
            first = interval_row(stats, samples, 0, t0, interval, duration, probes)
            if (
                len(extra) < args.p99_extra_intervals
                and None not in (first["p99_ms"], row["p99_ms"])
                and row["p99_ms"] > args.p99_ratio * first["p99_ms"]
            ):
                # The last interval's p99 is over the limit: run one more and judge that one.
                extra.append(
                    {
                        "after_interval": i - 1,
                        "p99_ms": row["p99_ms"],
                        "first_p99_ms": first["p99_ms"],
                        "others_cpu_pct": row["others_cpu_pct"],
                        "first_others_cpu_pct": first["others_cpu_pct"],
                    }
                )
                print(
                    f"soak: p99 {row['p99_ms']:.0f} ms is over {args.p99_ratio} x the first interval's "
                    f"{first['p99_ms']:.0f} ms (other processes used {fmt(row['others_cpu_pct'], 'd')}% CPU, "
                    f"{fmt(first['others_cpu_pct'], 'd')}% in the first); "
                    f"one more interval ({len(extra)} of at most {args.p99_extra_intervals})",
                    flush=True,
                )
                n_intervals += 1
                duration += interval
                with stats.lock:
                    stats.n, stats.duration = n_intervals, duration
                continue
            break
        t_end = time.time()
    except BaseException:
        soak.stop.set()
        soak.end_streams()
        join_clients(threads, failures)
        stop_server(proc)
        print(f"soak: aborted (server log and data in {work})", file=sys.stderr)
        raise
    soak.stop.set()
    soak.end_streams()
    join_clients(threads, failures)
    try:
        if not server_died.is_set():
            with soak.lock:
                remaining = list(soak.live.values())
            for s in remaining:
                soak.verify(s)
        final_sample = (time.time(), rss_mb(proc.pid), open_fds(proc.pid)) if proc.poll() is None else None
    finally:
        code = stop_server(proc)
    summary["server"]["exit"] = code

    rows = [interval_row(stats, samples, i, t0, interval, duration, probes) for i in range(n_intervals)]
    summary["p99_extra_intervals"] = extra
    for r in rows:
        a, z = t0 + r["start_s"], t0 + r["end_s"]
        inside = [m for t, m in db_sizes if a <= t <= z]
        r["data_dir_mib"] = round(inside[-1], 1) if inside else None
    summary["intervals"] = rows
    summary["rss_series"] = [[round(x[0] - t0), round(x[1], 1), x[2]] for x in samples[::10]]
    summary["phases"] = {
        str(ph): phase_summary(b) for ph, b in list(stats.buckets.items()) if isinstance(ph, str)
    }
    bin_s = max(5.0, interval / 6)
    bins: collections.defaultdict[int, list[float]] = collections.defaultdict(list)
    for t, ms in stats.acks:
        bins[math.floor((t - t0) / bin_s)].append(ms)
    summary["latency_bins"] = {
        "seconds": bin_s,
        "bins": [
            [round(k * bin_s), len(v), round(_pct(v, 0.5)), round(_pct(v, 0.99))]
            for k, v in sorted(bins.items())
        ],
    }

    # --- checks ---------------------------------------------------------------------------
    checks: dict[str, dict[str, Any]] = {}
    soak_samples = [x for x in samples if t0 <= x[0] <= t_end]
    w = min(60.0, interval, (t_end - t0 - warmup) / 2 if t_end - t0 > warmup else 1)
    tw = t0 + warmup
    at_warm = [x[1] for x in soak_samples if tw <= x[0] <= tw + w]
    at_end = [x[1] for x in soak_samples if t_end - w <= x[0] <= t_end]
    if at_warm and at_end:
        r0, r1 = statistics.median(at_warm), statistics.median(at_end)
        growth = 100.0 * (r1 - r0) / r0
        per10 = growth / max(1e-9, (t_end - tw) / 600.0)
        checks["rss"] = {
            "ok": growth < rss_budget,
            "after_warmup_mib": round(r0, 1),
            "end_mib": round(r1, 1),
            "growth_pct": round(growth, 2),
            "growth_pct_per_10min": round(per10, 2),
            "budget_pct": round(rss_budget, 2),
            "warmup_s": round(warmup),
            "window_s": round(w),
            "peak_mib": round(max(x[1] for x in soak_samples), 1),
        }
    else:
        checks["rss"] = {"ok": False, "why": "too few RSS samples"}
    first, last = rows[0], rows[-1]
    if first["p99_ms"] is not None and last["p99_ms"] is not None:
        checks["p99"] = {
            "ok": last["p99_ms"] <= args.p99_ratio * first["p99_ms"],
            "first_ms": first["p99_ms"],
            "last_ms": last["p99_ms"],
            "ratio": round(last["p99_ms"] / max(first["p99_ms"], 1e-9), 3),
            "limit": args.p99_ratio,
        }
    else:
        checks["p99"] = {"ok": False, "why": "an interval acknowledged no frame"}
    # Reported, not judged: the same comparison with a quarter of the run pooled at each end.
    # One interval's p99 is its 10th-slowest frame or so, and moves by 2x between intervals
    # of the same load on a shared machine; pooling more frames says whether the tail drifted.
    quarter = max(interval, (t_end - t0) / 4)
    head = [ms for t, ms in stats.acks if t0 <= t < t0 + quarter]
    tail = [ms for t, ms in stats.acks if t_end - quarter <= t < t_end]
    if head and tail:
        summary["p99_pooled"] = {
            "seconds": round(quarter),
            "first_ms": round(_pct(head, 0.99), 1),
            "last_ms": round(_pct(tail, 0.99), 1),
            "ratio": round(_pct(tail, 0.99) / max(_pct(head, 0.99), 1e-9), 3),
            "frames": [len(head), len(tail)],
        }
    if "steady" in summary:
        # At --rate-fraction of the sustained rate the queue must settle; if it never did,
        # the first interval is no reference and the target was more than the server sustains.
        checks["steady"] = {"ok": summary["steady"]["reached"], "seconds": summary["steady"]["seconds"]}
    checks["5xx"] = {"ok": stats.counts["5xx"] == 0, "count": stats.counts["5xx"]}
    lost = sum(max(0, r.get("lost", 0)) for r in soak.results)
    doubled = sum(max(0, r.get("doubled", 0)) for r in soak.results)
    phantom = sum(max(0, r.get("phantom", 0)) for r in soak.results)
    unverified = sum(1 for r in soak.results if "error" in r)
    acked_total = sum(r.get("acknowledged", 0) for r in soak.results)
    checks["frames"] = {
        "ok": lost == 0 and doubled == 0 and phantom == 0 and unverified == 0 and acked_total > 0,
        "sessions_verified": len(soak.results),
        "acknowledged": acked_total,
        "lost": lost,
        "doubled": doubled,
        "phantom": phantom,
        "unverifiable_sessions": unverified,
        "examples": [r for r in soak.results if r.get("lost") or r.get("doubled") or r.get("phantom")][:5],
    }
    checks["sse"] = {
        "ok": soak.sse_checks["gaps"] == 0 and soak.sse_checks["incomplete"] == 0,
        "connections": stats.counts["sse_connections"],
        "gaps_or_repeats": soak.sse_checks["gaps"],
        "streams_ended_by_delete_checked_complete": soak.sse_checks["complete_checked"],
        "incomplete": soak.sse_checks["incomplete"],
    }
    other = stats.counts["errors"]
    checks["unexpected"] = {
        "ok": other == 0,
        "count": other,
        "examples": [f"{t - started:.0f}s {k}: {e}" for t, k, e in stats.errors[:10]],
    }
    checks["server"] = {"ok": not server_died.is_set(), "exit": code}
    summary["checks"] = checks
    summary["totals"] = {
        "frames_acknowledged": acked_total,
        "429_or_overloaded": stats.counts["429"],
        "sessions_deleted": stats.counts["sessions_deleted"],
        "churn_sessions": stats.counts["churn_sessions"],
        "viewer_rounds": stats.counts["viewer_rounds"],
        "sse_connections": stats.counts["sse_connections"],
        "final_rss_mib": round(final_sample[1], 1) if final_sample else None,
        "final_fds": final_sample[2] if final_sample else None,
        "fds_first_interval": first["fds"],
        "fds_last_interval": last["fds"],
    }
    for name, check in checks.items():
        if not check["ok"]:
            failures.append(name)
    summary["verdict"] = "PASS" if not failures else "FAIL"
    summary["failures"] = failures
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=1)

    print()
    print(header_line())
    for r in rows:
        print(row_line(r))
    c = checks
    print(f"calibration: {summary['calibration']}; target {target:.2f} frames/s")
    if "growth_pct" in c["rss"]:
        print(
            f"RSS: {c['rss']['after_warmup_mib']} MiB after the {c['rss']['warmup_s']} s warm-up -> "
            f"{c['rss']['end_mib']} MiB at the end: {c['rss']['growth_pct']:+.2f}% "
            f"({c['rss']['growth_pct_per_10min']:+.2f}% per 10 min), budget {c['rss']['budget_pct']}%"
            f" -> {'ok' if c['rss']['ok'] else 'FAIL'}"
        )
    if "ratio" in c["p99"]:
        print(
            f"p99: first interval {c['p99']['first_ms']:.0f} ms, last {c['p99']['last_ms']:.0f} ms, "
            f"x{c['p99']['ratio']:.2f} (limit x{args.p99_ratio}) -> {'ok' if c['p99']['ok'] else 'FAIL'}"
        )
    if "p99_pooled" in summary:
        pp = summary["p99_pooled"]
        print(
            f"p99 pooled (reported, not judged): first {pp['seconds']} s {pp['first_ms']:.0f} ms, "
            f"last {pp['seconds']} s {pp['last_ms']:.0f} ms, x{pp['ratio']:.2f} ({pp['frames'][0]} and "
            f"{pp['frames'][1]} frames)"
        )
    if extra:
        print(
            f"p99: {len(extra)} extra interval(s) run because the last one's p99 was over the limit: {extra}"
        )
    print(
        f"5xx: {c['5xx']['count']}; unexpected answers: {other}; "
        f"429/overloaded (backed off, re-sent): {stats.counts['429']}"
    )
    print(
        f"frames: {acked_total} acknowledged in {len(soak.results)} sessions; lost {lost}, "
        f"doubled {doubled}, phantom {phantom}, unverifiable sessions {unverified}"
    )
    print(
        f"SSE: {c['sse']['connections']} connections, gaps/repeats {c['sse']['gaps_or_repeats']}, "
        f"{c['sse']['streams_ended_by_delete_checked_complete']} ended by a delete checked complete "
        f"({c['sse']['incomplete']} incomplete)"
    )
    for e in c["unexpected"]["examples"]:
        print(f"  {e}")
    print(f"fds: {first['fds']} in the first interval, {last['fds']} in the last; server exit {code}")
    if failures:
        print(f"FAIL: {', '.join(failures)} (server log and data in {work})")
        sys.exit(1)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print("PASS")


def join_clients(threads: list[threading.Thread], failures: list[str], seconds: float = 90) -> None:
    """Waits for the client threads to finish; lists the stacks of any that do not."""
    deadline = time.time() + seconds
    for t in threads:
        t.join(max(0.0, deadline - time.time()))
    alive = [t for t in threads if t.is_alive()]
    if alive:
        import traceback

        frames = sys._current_frames()
        print(f"soak: {len(alive)} client threads still running after {seconds} s:", file=sys.stderr)
        for t in alive[:5]:
            frame = frames.get(t.ident) if t.ident is not None else None
            print(f"--- {t.name}\n" + "".join(traceback.format_stack(frame)[-6:]), file=sys.stderr)
        failures.append(f"{len(alive)} client threads did not finish")


def stop_server(proc: subprocess.Popen[bytes]) -> Union[int, str]:
    """SIGTERM, then the exit status (or a note that it had to be killed)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    code: Union[int, str]
    try:
        code = proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        code = "killed after 120 s"
    return code


def dir_mib(path: str) -> float:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            with contextlib.suppress(OSError):
                total += os.path.getsize(os.path.join(dirpath, f))
    return total / 2**20


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, in seconds."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def host_cpu_seconds() -> list[float]:
    """The machine's CPU seconds (all cores) by state, /proc/stat's first line: user, nice,
    system, idle, iowait, irq, softirq, steal (zeros when unreadable)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        v = []
    return [x / os.sysconf("SC_CLK_TCK") for x in (v + [0] * 8)[:8]]


def host_busy_seconds() -> float:
    """CPU seconds the whole machine has spent busy (all cores; not idle or iowait)."""
    user, nice, system, _idle, _iowait, irq, softirq, steal = host_cpu_seconds()
    return user + nice + system + irq + softirq + steal


def host_steal_seconds() -> float:
    """CPU seconds the hypervisor has taken from this machine's cores (0 outside a VM)."""
    return host_cpu_seconds()[7]


_PROBE_DATA = bytes(range(256)) * (4 << 12)  # 4 MiB


def cpu_probe_ms() -> float:
    """CPU time (this thread's, so neither waiting for a core nor stolen time counts) of a
    fixed piece of work: it only grows when the cores themselves got slower (clock, cache
    or memory bandwidth shared with other tenants), which separates a slower machine from a
    server that does more work per frame."""
    best = math.inf
    for _ in range(3):
        t = time.thread_time()
        for _ in range(8):
            hashlib.sha256(_PROBE_DATA).digest()
        best = min(best, 1000 * (time.thread_time() - t))
    return best


def serve_workers(serve_args: list[str]) -> int:
    """The server's model threads (`--workers N` among the serve arguments; 1 by default)."""
    for i, a in enumerate(serve_args):
        if a.startswith("--workers="):
            return max(1, int(a.split("=", 1)[1]))
        if a == "--workers" and i + 1 < len(serve_args):
            return max(1, int(serve_args[i + 1]))
    return 1


def plain_frames(b: Bucket) -> int:
    """Frames acknowledged in the bucket by the uploaders with client boxes."""
    return sum(b["frames"][kind] for kind in PLAIN_KINDS)


def plain_latencies(b: Bucket) -> list[float]:
    """Latencies (ms) of those frames; the model-boxes session's are reported apart."""
    return [x for kind in PLAIN_KINDS for x in b["lat"][kind]]


def sustained_rate(
    soak: "Soak", stats: Stats, base: str, start: float, n_uploaders: int, workers: int
) -> tuple[float, list[dict[str, Any]]]:
    """Paced calibration steps from `start` frames/s. An unpaced minute overstates what the
    server sustains once batches, sessions and the machine settle (one hour at 80% of it did
    not keep up), so each step measures, at a paced rate, how busy the model is (its own
    batch time from /metrics over the wall time) and sets the next rate to the one at which
    it would be busy --rate-fraction of the time (next_rate). The model's cost per frame moves
    with the batch size and so with the rate, hence more than one step; it stops when a step
    moves the rate by under 5%."""
    args = soak.args
    steps: list[dict[str, Any]] = []
    measured: list[tuple[float, float]] = []
    rate = start
    for n in range(max(1, args.sustain_steps)):
        with stats.lock:
            stats.phase = f"sustain{n}"
        soak.rate = rate / n_uploaders
        # The first third lets the last step's queue and batch sizes follow the new rate.
        time.sleep(args.sustain_seconds / 3)
        c0, t_a = model_counters(base), time.time()
        with stats.lock:
            stats.phase = f"sustain{n}m"
        time.sleep(args.sustain_seconds * 2 / 3)
        c1, t_b = model_counters(base), time.time()
        b = stats.buckets[f"sustain{n}m"]
        wall = t_b - t_a
        acked = plain_frames(b) / wall
        busy_s = c1.get("batch_s", 0.0) - c0.get("batch_s", 0.0)
        model_frames = c1.get("frames", 0.0) - c0.get("frames", 0.0)
        busy = busy_s / wall / workers
        if busy <= 0 or acked <= 0:
            raise SystemExit(f"sustained calibration step {n}: no model time or no frame acknowledged")
        measured.append((acked, min(busy, 1.0)))
        nxt = next_rate(measured, args.rate_fraction)
        step = {
            "rate": round(rate, 3),
            "acknowledged_per_s": round(acked, 3),
            "model_busy": round(busy, 3),
            "model_ms_per_frame": round(busy_s * 1e3 / model_frames, 1) if model_frames else None,
            "frames_per_batch": round(model_frames / max(1.0, c1["batches"] - c0["batches"]), 2)
            if "batches" in c1 and "batches" in c0
            else None,
            "p50_ms": percentile(plain_latencies(b), 0.5),
            "next_rate": round(nxt, 3),
        }
        steps.append(step)
        print(
            f"soak: sustained step {n}: paced at {rate:.2f} frames/s, {acked:.2f} acknowledged, model busy "
            f"{100 * busy:.0f}% at {fmt(step['model_ms_per_frame'], '.1f')} ms a frame "
            f"({fmt(step['frames_per_batch'], '.2f')} a batch) -> {nxt:.2f} frames/s",
            flush=True,
        )
        moved = abs(nxt - rate) / rate
        rate = nxt
        if moved < 0.05:
            break
    return rate, steps


def next_rate(measured: list[tuple[float, float]], fraction: float) -> float:
    """The rate at which the model would be busy `fraction` of the time, from the
    (acknowledged frames/s, busy fraction) of the steps so far. Busy grows faster than the
    rate (more frames a batch cost more each), so scaling the last step (rate x fraction /
    busy) overshoots from below and undershoots from above, and steps on either side of the
    fraction went back and forth (3.41 -> 3.86 -> 3.11 -> 3.44 frames/s in one hour's run).
    Once steps lie on both sides, the answer is on the line through the nearest two, which
    on a convex curve errs low: a queue that settles.

    >>> round(next_rate([(3.41, 0.71)], 0.8), 2)
    3.84
    >>> round(next_rate([(3.41, 0.71), (3.85, 0.99), (3.10, 0.72)], 0.8), 2)
    3.32
    """
    below = [m for m in measured if m[1] <= fraction]
    above = [m for m in measured if m[1] > fraction]
    if below and above:
        (r0, b0), (r1, b1) = max(below, key=lambda m: m[1]), min(above, key=lambda m: m[1])
        return r0 + (fraction - b0) * (r1 - r0) / (b1 - b0)
    rate, busy = measured[-1]
    return fraction * rate / busy


def wait_steady(
    soak: "Soak", stats: Stats, target: float, window: float, max_seconds: float
) -> dict[str, Any]:
    """Waits, paced at the target, until two windows in a row are steady: the uploads
    acknowledged at >= 95% of the target and the median queue wait no more than 1.25x (+20 ms)
    the window before's. The soak's first interval is the p99 reference, so it must not start
    on a queue that is still growing or draining."""
    t_start = time.time()
    windows: list[dict[str, Any]] = []
    ok_run = 0
    while not soak.stop.is_set():
        name = f"steady{len(windows)}"
        with stats.lock:
            stats.phase = name
        time.sleep(window)
        b = stats.buckets[name]
        acked = plain_frames(b) / window
        q50 = percentile([x[0] for x in b["split"]], 0.5)
        prev = windows[-1]["queue_p50_ms"] if windows else None
        ok = acked >= 0.95 * target and (prev is None or q50 is None or q50 <= 1.25 * prev + 20)
        windows.append({"acknowledged_per_s": round(acked, 3), "queue_p50_ms": q50, "steady": ok})
        ok_run = ok_run + 1 if ok else 0
        print(
            f"soak: steady? {acked:.2f} of {target:.2f} frames/s acknowledged, median queue wait "
            f"{fmt(q50)} ms -> {'yes' if ok else 'no'}",
            flush=True,
        )
        if ok_run >= 2 or time.time() - t_start >= max_seconds:
            break
    reached = ok_run >= 2
    if not reached:
        print(f"soak: the queue was not steady within {max_seconds:.0f} s; starting anyway", flush=True)
    return {
        "reached": reached,
        "window_s": window,
        "seconds": round(time.time() - t_start, 1),
        "windows": windows,
    }


def model_counters(base: str) -> dict[str, float]:
    """The engine's cumulative batch counters from /metrics ({} when unreadable)."""
    wanted = {
        "msg_batch_duration_seconds_sum": "batch_s",
        "msg_batch_duration_seconds_count": "batches",
        "msg_batch_size_sum": "frames",
    }
    out: dict[str, float] = {}
    try:
        with urllib.request.urlopen(base + "/metrics", timeout=30) as r:
            for line in r.read().decode().splitlines():
                name, _, value = line.partition(" ")
                if name in wanted:
                    out[wanted[name]] = float(value)
    except (OSError, ValueError):
        pass
    return out


def cpu_name() -> Optional[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def phase_summary(b: Bucket) -> dict[str, Any]:
    lat = plain_latencies(b)
    return {
        "frames": dict(b["frames"]),
        "p50_ms": percentile(lat, 0.5),
        "p99_ms": percentile(lat, 0.99),
        "5xx": b["5xx"],
        "429": b["429"],
        "errors": b["errors"],
    }


def interval_row(
    stats: Stats,
    samples: list[tuple[float, float, int, float, float, float, float]],
    i: int,
    t0: float,
    interval: float,
    duration: float,
    probes: list[tuple[float, float, float, dict[str, float]]],
) -> dict[str, Any]:
    a, z = t0 + i * interval, t0 + min(duration, (i + 1) * interval)
    with stats.lock:
        b = stats.buckets.get(i) or Stats._new()
        lat = plain_latencies(b)
        mb = list(b["lat"]["model_boxes"])
        frames = sum(b["frames"].values())
        row: dict[str, Any] = {
            "interval": i,
            "start_s": round(a - t0),
            "end_s": round(z - t0),
            "frames": frames,
            "frames_per_s": round(frames / max(1e-9, z - a), 2),
            "by_kind": dict(b["frames"]),
            "p50_ms": percentile(lat, 0.5),
            "p99_ms": percentile(lat, 0.99),
            "model_boxes_p50_ms": percentile(mb, 0.5),
            "model_boxes_p99_ms": percentile(mb, 0.99),
            "5xx": b["5xx"],
            "429": b["429"],
            "errors": b["errors"],
            "sse_events": b["sse_events"],
            "other_requests": b["requests"],
            "other_p99_ms": percentile(b["req_lat"], 0.99),
            # p99 of each part of a frame's latency: waiting in the server's queue, its
            # model batch, and the rest (store commit and fsync, apply, HTTP, client).
            "p99_queued_ms": percentile([x[0] for x in b["split"]], 0.99),
            "p99_model_ms": percentile([x[1] for x in b["split"]], 0.99),
            "p99_rest_ms": percentile([x[2] for x in b["split"]], 0.99),
        }
    inside = [x for x in samples if a <= x[0] <= z]
    row["rss_mib"] = round(inside[-1][1], 1) if inside else None
    row["rss_max_mib"] = round(max(x[1] for x in inside), 1) if inside else None
    row["fds"] = inside[-1][2] if inside else None
    row["fds_max"] = max(x[2] for x in inside) if inside else None
    if len(inside) >= 2:
        dt = inside[-1][0] - inside[0][0]
        row["server_cpu_pct"] = round(100 * (inside[-1][3] - inside[0][3]) / dt)
        row["client_cpu_pct"] = round(100 * (inside[-1][4] - inside[0][4]) / dt)
        row["loadavg"] = round(statistics.mean(x[5] for x in inside), 1)
        # CPU the machine's other processes took (100 = one core), from /proc/stat.
        host = 100 * (inside[-1][6] - inside[0][6]) / dt
        row["others_cpu_pct"] = max(0, round(host - row["server_cpu_pct"] - row["client_cpu_pct"]))
    else:
        row["server_cpu_pct"] = row["client_cpu_pct"] = row["loadavg"] = row["others_cpu_pct"] = None
    # Whether the model itself got slower per frame (not the queue in front of it), and
    # whether the machine did: the probe's CPU time and the time the hypervisor stole.
    near = [x for x in probes if a <= x[0] <= z]
    row["probe_ms"] = round(statistics.median(x[1] for x in near), 2) if near else None
    if len(near) >= 2:
        dt = near[-1][0] - near[0][0]
        row["steal_pct"] = round(100 * (near[-1][2] - near[0][2]) / dt, 1)
        c0, c1 = near[0][3], near[-1][3]
        if all(k in c0 and k in c1 for k in ("batch_s", "batches", "frames")) and c1["frames"] > c0["frames"]:
            batched = c1["frames"] - c0["frames"]
            row["model_ms_per_frame"] = round(1000 * (c1["batch_s"] - c0["batch_s"]) / batched, 1)
            row["mean_batch"] = round(batched / max(1.0, c1["batches"] - c0["batches"]), 2)
        else:
            row["model_ms_per_frame"] = row["mean_batch"] = None
    else:
        row["steal_pct"] = row["model_ms_per_frame"] = row["mean_batch"] = None
    for k in (
        "p50_ms",
        "p99_ms",
        "model_boxes_p50_ms",
        "model_boxes_p99_ms",
        "other_p99_ms",
        "p99_queued_ms",
        "p99_model_ms",
        "p99_rest_ms",
    ):
        if row[k] is not None:
            row[k] = round(row[k], 1)
    return row


def header_line() -> str:
    return (
        f"{'interval':>9} {'RSS MiB':>8} {'fds':>5} {'frames/s':>9} {'p50 ms':>7} {'p99 ms':>7} {'5xx':>4} "
        f"{'429':>4} {'err':>4} {'SSE ev':>7} {'mbox p50':>9} {'mp/nd/ws/mb frames':>20} "
        f"{'srv/cli/other CPU%':>18} {'load':>5} {'p99 q/model/rest':>17} {'model ms/fr':>11} "
        f"{'batch':>5} {'probe ms':>8} {'steal%':>6}"
    )


def row_line(r: dict[str, Any]) -> str:
    k = r["by_kind"]
    kinds = "/".join(str(k.get(x, 0)) for x in ("multipart", "ndjson", "websocket", "model_boxes"))
    cpu = (
        fmt(r["server_cpu_pct"], "d")
        + "/"
        + fmt(r["client_cpu_pct"], "d")
        + "/"
        + fmt(r["others_cpu_pct"], "d")
    )
    parts = fmt(r["p99_queued_ms"]) + "/" + fmt(r["p99_model_ms"]) + "/" + fmt(r["p99_rest_ms"])
    return (
        f"{r['start_s']:>4}-{r['end_s']:<4} {fmt(r['rss_mib'], '.1f'):>8} {fmt(r['fds'], 'd'):>5} "
        f"{r['frames_per_s']:>9.2f} {fmt(r['p50_ms']):>7} {fmt(r['p99_ms']):>7} {r['5xx']:>4} {r['429']:>4} "
        f"{r['errors']:>4} {r['sse_events']:>7} {fmt(r['model_boxes_p50_ms']):>9} {kinds:>20} "
        f"{cpu:>18} {fmt(r['loadavg'], '.1f'):>5} {parts:>17} {fmt(r['model_ms_per_frame'], '.1f'):>11} "
        f"{fmt(r['mean_batch'], '.2f'):>5} {fmt(r['probe_ms'], '.2f'):>8} {fmt(r['steal_pct'], '.1f'):>6}"
    )


if __name__ == "__main__":
    main()
