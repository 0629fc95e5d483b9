"""Shared by the Docker tests (tests/docker/*.py): the fixture's frames with their ground-truth
boxes, `msg-server infer` of the same frames inside the image, graph comparison, the
README's client retry rule, and docker commands. Standard library only."""

import base64
import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from typing import Any, Callable, Optional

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


def log(tag: str, msg: str) -> None:
    print(f"[{tag}] {msg}", file=sys.stderr, flush=True)


def http(
    method: str, url: str, body: Any = None, timeout: float = 60, headers: Optional[dict[str, str]] = None
) -> tuple[int, Any, dict[str, str]]:
    """(status, parsed JSON body or None, headers) of one request; HTTP errors are returned.
    A lost connection or a timeout raises OSError."""
    data = None if body is None else json.dumps(body).encode()
    h = {"Content-Type": "application/json"}
    h.update(headers or {})
    req = urllib.request.Request(url, data=data, method=method, headers=h)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            raw = r.read()
            return r.status, _json(raw), dict(r.headers)
    except urllib.error.HTTPError as e:
        raw = e.read()
        return e.code, _json(raw), dict(e.headers)


def _json(raw: bytes) -> Any:
    try:
        return json.loads(raw or b"null")
    except ValueError:
        return {"raw": raw[:500].decode("utf-8", "replace")}


def docker(*args: str, check: bool = True, timeout: float = 120) -> str:
    """Runs `docker ARGS`; returns its stdout."""
    p = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)}: exit {p.returncode}: {p.stderr.strip()}")
    return p.stdout.strip()


def wait_ready(base: str, seconds: float = 120, what: str = "server") -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            if http("GET", base + "/ready", timeout=2)[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"{what} at {base} not ready after {seconds} s")


class Fixture:
    """The first `n` frames of the fixture video in the published (sorted) order."""

    def __init__(self, shared: str, n: int, video: str = "41069025") -> None:
        self.video = video
        self.fixture = os.path.join(shared, "fixtures", "reference", video)
        self.data = os.path.join(shared, "data", "arkitscenes-minival", video)
        self.dinov2 = os.path.join(self.fixture, "dinov2-tiny")
        self.aomsg_dir = os.path.join(self.fixture, "aomsg-tiny")
        with open(os.path.join(self.fixture, "expected", "run.json")) as f:
            run = json.load(f)
        self.pp, self.obj = run["pp_threshold"], run["object_threshold"]
        with open(os.path.join(self.data, "refine_topo_gt.json")) as f:
            self.gt: dict[str, Any] = json.load(f)
        label_of = {uid: (cls, CLASSES.index(cls)) for cls, uids in self.gt["uidmap"].items() for uid in uids}
        self.frames: list[dict[str, Any]] = []
        for name in sorted(self.gt["sampled_frames"])[:n]:
            dets = [
                {
                    "bbox": box,
                    "label": label_of[uid][1],
                    "uniq": f"{label_of[uid][0]}:{int(self.gt['obj2col'][uid])}",
                    "score": 1.0,
                }
                for uid, box in self.gt["annotations"].get(name, {}).items()
            ]
            with open(
                os.path.join(self.data, f"{video}_frames", "lowres_wide", f"{video}_{name}.png"), "rb"
            ) as img:
                png = img.read()
            self.frames.append(
                {"frame_id": name, "image_base64": base64.b64encode(png).decode(), "detections": dets}
            )
        self.ids: list[str] = [f["frame_id"] for f in self.frames]

    def settings(self) -> dict[str, Any]:
        return {"box_source": "ground_truth", "pp_threshold": self.pp, "object_threshold": self.obj}

    def weight_mounts(self) -> list[str]:
        """docker run flags: the fixture weights read-only, as the README mounts them."""
        return [
            "-v",
            f"{self.dinov2}:/weights/dinov2-tiny:ro",
            "-v",
            f"{self.aomsg_dir}:/weights/aomsg-tiny:ro",
        ]

    def weight_flags(self) -> list[str]:
        return ["--dinov2", "/weights/dinov2-tiny", "--aomsg", "/weights/aomsg-tiny/aomsg-tiny.pth"]

    def infer(self, image: str, work: str, label: str) -> Any:
        """`msg-server infer` of these frames inside the image; its results.json."""
        ds = os.path.join(work, "infer-dataset")
        vdir = os.path.join(ds, self.video)
        os.makedirs(os.path.join(vdir, f"{self.video}_frames"), exist_ok=True)
        keep = set(self.ids)
        gt = self.gt
        rows = [i for i, f in enumerate(gt["sampled_frames"]) if f in keep]
        sub = dict(gt)
        sub["sampled_frames"] = [gt["sampled_frames"][i] for i in rows]
        sub["p-p"] = [[gt["p-p"][i][j] for j in rows] for i in rows]
        if gt.get("p-o") is not None:
            sub["p-o"] = [gt["p-o"][i] for i in rows]
        sub["annotations"] = {f: b for f, b in gt["annotations"].items() if f in keep}
        for key in ("noobj_frames", "allsmall_frames"):
            sub[key] = [f for f in gt.get(key, []) if f in keep]
        with open(os.path.join(vdir, "refine_topo_gt.json"), "w") as f:
            json.dump(sub, f)
        out = os.path.join(work, "infer-out")
        os.makedirs(out, exist_ok=True)
        cmd = [
            "run",
            "--rm",
            "--label",
            label,
            "--network",
            "none",
            "--read-only",
            "--tmpfs",
            "/tmp",
            "--user",
            f"{os.getuid()}:{os.getgid()}",
            "-e",
            "HF_HUB_OFFLINE=1",
            *self.weight_mounts(),
            "-v",
            f"{ds}:/in:ro",
            "-v",
            f"{os.path.join(self.data, self.video + '_frames')}:/in/{self.video}/{self.video}_frames:ro",
            "-v",
            f"{out}:/out",
            image,
            "infer",
            "--dataset",
            "/in",
            *self.weight_flags(),
            "--batch",
            "1",
            "--pp-threshold",
            str(self.pp),
            "--object-threshold",
            str(self.obj),
            "--out",
            "/out",
        ]
        docker(*cmd, timeout=600)
        with open(os.path.join(out, self.video, "results.json")) as f:
            return json.load(f)


def graph(base: str, sid: str, video: str = "41069025", seconds: float = 60) -> tuple[Any, list[str]]:
    """(results.json with pp-sim, places in order) of a session; 502/503 (between owners) are retried."""

    def get(q: str) -> Any:
        deadline = time.time() + seconds
        while True:
            try:
                status, body, _ = http("GET", f"{base}/v1/sessions/{sid}/graph?{q}", timeout=30)
                if status == 200:
                    return body
                if status not in (502, 503, 504) or time.time() > deadline:
                    raise AssertionError(f"graph {q}: {status} {body}")
            except OSError:
                if time.time() > deadline:
                    raise
            time.sleep(0.2)

    results = get(f"format=results&video_id={video}&pp_sim=true")
    nodes = get("format=node-link")
    return results, [n["frame_id"] for n in nodes["nodes"] if n["type"] == "place"]


def same_graph(ours: Any, ref: Any, threshold: float, what: str) -> int:
    """The served graph equals infer's: object ids, boxes, labels; p-p identical except where the
    similarity sits within 1e-5 of the threshold (batches of other sizes move it by an ulp).
    Returns the number of such flips."""
    od, rd = ours["detections"], ref["detections"]
    assert list(od) == list(rd), f"{what}: frames differ: {list(od)} vs {list(rd)}"
    for frame in rd:
        assert list(od[frame]) == list(rd[frame]), (
            f"{what}: frame {frame}: object ids {list(od[frame])} vs {list(rd[frame])}"
        )
        for oid, r in rd[frame].items():
            o = od[frame][oid]
            assert (
                o["bbox"] == r["bbox"] and o["uniq"] == r["uniq"] and float(o["label"]) == float(r["label"])
            ), (what, frame, oid, o, r)
    sim = ours["pp-sim"]
    flips = 0
    for i, (orow, rrow) in enumerate(zip(ours["p-p"], ref["p-p"])):
        assert len(orow) == len(rrow), what
        for j, (a, b) in enumerate(zip(orow, rrow)):
            if a != b:
                assert abs(sim[i][j] - threshold) <= 1e-5, (
                    f"{what}: p-p[{i}][{j}] differs at similarity {sim[i][j]}"
                )
                flips += 1
    if "p-o" in ref:
        assert ours.get("p-o") == ref["p-o"], f"{what}: p-o differs"
    return flips


def post_until_stored(
    base: str,
    sid: str,
    frame: dict[str, Any],
    seconds: float = 90,
    timeout: float = 20,
    on_answer: Optional[Callable[[Optional[int], Any, dict[str, str]], None]] = None,
) -> tuple[str, int]:
    """The README's retry rule: re-send on a lost answer, 502/503/504; 200 = applied now,
    409 duplicate_frame = stored before. Returns ("acked" | "stored-before", tries)."""
    deadline = time.time() + seconds
    tries = 0
    while True:
        tries += 1
        status: Optional[int]
        body: Any
        headers: dict[str, str]
        try:
            status, body, headers = http(
                "POST", f"{base}/v1/sessions/{sid}/frames", {"frames": [frame]}, timeout=timeout
            )
        except OSError as e:
            status, body, headers = None, str(e), {}
        if on_answer:
            on_answer(status, body, headers)
        if status == 200:
            return "acked", tries
        if status == 409:
            assert body["error_type"] == "duplicate_frame", body
            return "stored-before", tries
        if status not in (None, 502, 503, 504):
            raise AssertionError(f"frame {frame['frame_id']}: unexpected {status} {body}")
        if time.time() > deadline:
            raise AssertionError(
                f"frame {frame['frame_id']} not stored within {seconds} s: last {status} {body}"
            )
        retry_after = headers.get("Retry-After") or headers.get("retry-after")
        time.sleep(min(float(retry_after), 0.25) if retry_after else 0.1)
