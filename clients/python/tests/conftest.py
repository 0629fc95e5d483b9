"""Fixtures for the live tests: the msg-server binary, ../shared, servers on loopback.

Environment:
  MSG_SERVER_BIN       the binary (default: <repo>/target/debug/msg-server)
  MSG_SHARED           fixtures and data (default: ../shared beside the repository)
  MSG_REQUIRE_SHARED=1 fail instead of skipping when either is missing
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

REPO = Path(__file__).resolve().parents[3]
VIDEO = "41069025"
CLASSES = [
    "background", "bathtub", "bed", "cabinet", "chair", "dishwasher", "fireplace", "oven",
    "refrigerator", "shelf", "sink", "sofa", "stool", "stove", "table", "toilet",
    "tv_monitor", "washer", "unknown",
]  # fmt: skip


@dataclass
class Live:
    bin: Path
    shared: Path

    @property
    def fixture(self) -> Path:
        return self.shared / "fixtures" / "reference" / VIDEO

    @property
    def data(self) -> Path:
        return self.shared / "data" / "arkitscenes-minival" / VIDEO

    @property
    def frames_dir(self) -> Path:
        return self.data / f"{VIDEO}_frames" / "lowres_wide"

    @property
    def dinov2(self) -> Path:
        return self.fixture / "dinov2-tiny"

    @property
    def aomsg(self) -> Path:
        return self.fixture / "aomsg-tiny" / "aomsg-tiny.pth"

    @property
    def detector(self) -> Path:
        return self.shared / "fixtures" / "grounding-dino" / VIDEO / "gdino-tiny"

    def run_json(self) -> dict[str, Any]:
        return dict(json.loads((self.fixture / "expected" / "run.json").read_text()))

    def gt(self) -> dict[str, Any]:
        return dict(json.loads((self.data / "refine_topo_gt.json").read_text()))

    def frame_ids(self, n: Optional[int] = None) -> list[str]:
        ids = sorted(self.gt()["sampled_frames"])
        return ids if n is None else ids[:n]

    def image(self, frame_id: str) -> Path:
        return self.frames_dir / f"{VIDEO}_{frame_id}.png"

    def gt_detections(self) -> dict[str, list[dict[str, Any]]]:
        """Every frame's ground-truth boxes as the server takes them (graph_parity.sh)."""
        gt = self.gt()
        label_of = {uid: (cls, CLASSES.index(cls)) for cls, uids in gt["uidmap"].items() for uid in uids}
        out: dict[str, list[dict[str, Any]]] = {}
        for f in gt["sampled_frames"]:
            out[f] = [
                {
                    "bbox": box,
                    "label": label_of[uid][1],
                    "uniq": f"{label_of[uid][0]}:{int(gt['obj2col'][uid])}",
                    "score": 1.0,
                }
                for uid, box in gt["annotations"].get(f, {}).items()
            ]
        return out

    def subset_dataset(self, root: Path, frames: list[str], *, boxes: bool = True) -> Path:
        """A dataset folder holding only ``frames`` (refine_topo_gt.json restricted to them,
        the frames folder linked), as graph_parity.sh builds it for ``infer``; ``boxes=False``
        drops the annotations (a places-only graph)."""
        gt = self.gt()
        keep = set(frames)
        rows = [i for i, f in enumerate(gt["sampled_frames"]) if f in keep]
        sub = dict(gt)
        sub["sampled_frames"] = [gt["sampled_frames"][i] for i in rows]
        sub["p-p"] = [[gt["p-p"][i][j] for j in rows] for i in rows]
        if "p-o" in gt:
            sub["p-o"] = [gt["p-o"][i] for i in rows]
        sub["annotations"] = {f: b for f, b in gt["annotations"].items() if f in keep} if boxes else {}
        for key in ("noobj_frames", "allsmall_frames"):
            sub[key] = [f for f in gt.get(key, []) if f in keep]
        vdir = root / VIDEO
        vdir.mkdir(parents=True, exist_ok=True)
        (vdir / "refine_topo_gt.json").write_text(json.dumps(sub))
        link = vdir / f"{VIDEO}_frames"
        if not link.exists():
            link.symlink_to((self.data / f"{VIDEO}_frames").resolve())
        return root

    def infer(self, dataset: Path, out: Path, *extra: str) -> dict[str, Any]:
        """``msg-server infer`` on ``dataset``: its results.json."""
        cmd = [str(self.bin), "infer", "--dataset", str(dataset), "--dinov2", str(self.dinov2)]
        cmd += ["--aomsg", str(self.aomsg), "--out", str(out), *extra]
        r = subprocess.run(cmd, capture_output=True, text=True, env=server_env(), timeout=900)
        assert r.returncode == 0, f"infer failed: {r.stderr[-3000:]}"
        return dict(json.loads((out / VIDEO / "results.json").read_text()))


def server_env() -> dict[str, str]:
    """The environment without MSG_* settings meant for the client (e.g. MSG_API_KEY)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MSG_")}
    env["MSG_DETECTOR"] = "off"
    env.setdefault("RUST_LOG", "warn")
    return env


def _require(reason: str) -> None:
    if os.environ.get("MSG_REQUIRE_SHARED") == "1":
        pytest.fail(f"MSG_REQUIRE_SHARED=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def live() -> Live:
    shared = Path(os.environ.get("MSG_SHARED") or REPO.parent / "shared")
    binary = Path(os.environ.get("MSG_SERVER_BIN") or REPO / "target" / "debug" / "msg-server")
    if not (shared / "fixtures").is_dir():
        _require(f"needs the shared fixtures and data at {shared} (set MSG_SHARED)")
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        _require(f"needs the msg-server binary at {binary} (cargo build, or set MSG_SERVER_BIN)")
    env = Live(binary.resolve(), shared.resolve())
    if not env.frames_dir.is_dir():
        _require(f"no frames at {env.frames_dir}")
    return env


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class Server:
    """``msg-server serve`` on loopback with the fixture weights; restartable on the same
    port and data dir."""

    def __init__(self, live: Live, data_dir: Path, log: Path, extra: list[str]) -> None:
        self.live = live
        self.data_dir = data_dir
        self.log_path = log
        self.extra = extra
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: Optional[subprocess.Popen[bytes]] = None

    def start(self, timeout: float = 180.0) -> Server:
        cmd = [str(self.live.bin), "serve", "--host", "127.0.0.1", "--port", str(self.port)]
        cmd += ["--dinov2", str(self.live.dinov2), "--aomsg", str(self.live.aomsg)]
        cmd += ["--data-dir", str(self.data_dir), *self.extra]
        if "--detector" not in self.extra:
            cmd += ["--detector", "off"]
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=server_env())
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.tail()}")
            try:
                # A probe: no API key needed, even under --api-key.
                if httpx.get(f"{self.url}/ready", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server not ready after {timeout} s: {self.tail()}")
            time.sleep(0.1)

    def wait_detector(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            status = httpx.get(f"{self.url}/info", timeout=5).json()["detector"]["status"]
            if status == "ready":
                return
            assert status == "loading", f"detector {status}: {self.tail()}"
            assert time.monotonic() < deadline, "detector not ready"
            time.sleep(0.2)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()

    def tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


@pytest.fixture
def start_server(live: Live, tmp_path: Path) -> Iterator[Callable[..., Server]]:
    """``start_server(*flags)``: a fresh server with its own data dir; stopped at the end."""
    servers: list[Server] = []

    def start(*extra: str) -> Server:
        n = len(servers)
        s = Server(live, tmp_path / f"data{n}", tmp_path / f"server{n}.log", list(extra))
        servers.append(s)
        return s.start()

    yield start
    for s in servers:
        s.stop()


@pytest.fixture(scope="session")
def shared_server(live: Live, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for the tests that need nothing special (in-memory store)."""
    root = tmp_path_factory.mktemp("shared-server")
    s = Server(live, root / "data", root / "server.log", ["--in-memory"]).start()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def infer_gt(live: Live, tmp_path_factory: pytest.TempPathFactory) -> Callable[[int], dict[str, Any]]:
    """``infer_gt(n)``: ``msg-server infer`` on the first n frames with GT boxes and the
    fixture thresholds (cached)."""
    cache: dict[int, dict[str, Any]] = {}
    run = live.run_json()

    def get(n: int) -> dict[str, Any]:
        if n not in cache:
            root = tmp_path_factory.mktemp(f"infer{n}")
            ds = live.subset_dataset(root / "dataset", live.frame_ids(n))
            cache[n] = live.infer(
                ds,
                root / "out",
                "--pp-threshold",
                str(run["pp_threshold"]),
                "--object-threshold",
                str(run["object_threshold"]),
            )
        return cache[n]

    return get


def compare_results(ours: dict[str, Any], ref: dict[str, Any], threshold: float, rename: Any = None) -> int:
    """graph_parity.sh's comparison of two results.json: same frames, per frame the same
    object ids with the same boxes, uniq and label; p-p identical except where the
    similarity is within 1e-5 of the threshold. ``ours`` needs ``pp-sim``. ``rename`` maps
    our frame ids to the reference's. Returns the number of p-p entries at the threshold."""
    od = {(rename(k) if rename else k): v for k, v in ours["detections"].items()}
    rd = ref["detections"]
    assert list(od) == list(rd), "frames differ"
    for frame in rd:
        assert list(od[frame]) == list(rd[frame]), (
            f"frame {frame}: objects {list(od[frame])} vs {list(rd[frame])}"
        )
        for oid, r in rd[frame].items():
            o = od[frame][oid]
            assert o["bbox"] == r["bbox"], (frame, oid, o, r)
            assert o["uniq"] == r["uniq"], (frame, oid, o, r)
            assert float(o["label"]) == float(r["label"]), (frame, oid, o, r)
    sim = ours["pp-sim"]
    flips = 0
    assert len(ours["p-p"]) == len(ref["p-p"])
    for i, (orow, rrow) in enumerate(zip(ours["p-p"], ref["p-p"])):
        assert len(orow) == len(rrow)
        for j, (a, b) in enumerate(zip(orow, rrow)):
            if a != b:
                assert abs(sim[i][j] - threshold) <= 1e-5, f"p-p[{i}][{j}] differs at similarity {sim[i][j]}"
                flips += 1
    return flips


def link_frames(live: Live, folder: Path, frames: list[str]) -> Path:
    """A folder of the named frames' PNGs (symlinks), as a user's image folder."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in frames:
        src = live.image(f)
        dst = folder / src.name
        if not dst.exists():
            try:
                dst.symlink_to(src)
            except OSError:
                shutil.copy(src, dst)
    return folder


def cli(*args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    """Runs ``msg-client`` (this interpreter's installed entry point)."""
    cmd = [sys.executable, "-m", "msg_client.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=kw.pop("timeout", 600), **kw)
