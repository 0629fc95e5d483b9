"""A fake msg-server for unit tests: an httpx transport and a WebSocket opener over one
in-memory session, with scripted faults (429s, 503s, dropped connections)."""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Union

import httpx

from msg_client import Client, RetryPolicy

PNG_1x1 = bytes.fromhex(
    "89504e470d0a1a0a0000000d4948445200000001000000010802000000907753de"
    "0000000c4944415408d763f8ffff3f0005fe02fea7d6a4e20000000049454e44ae426082"
)


def delta(seq: int, frame_id: str, place_index: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "frame_id": frame_id,
        "place_index": place_index,
        "place_edges": [],
        "detections": [],
        "assignments": [],
        "objects_created": [],
        "objects_extended": [],
        "queued_ms": 0.0,
        "model_ms": 1.0,
        "batch_frames": 1,
    }


def error(error_type: str, message: str = "x", **extra: Any) -> dict[str, Any]:
    return {"error": message, "error_type": error_type, **extra}


@dataclass
class Sleeps:
    """Records the delays a RetryPolicy would sleep, without sleeping."""

    delays: list[float] = field(default_factory=list)
    now: float = 0.0

    def sleep(self, d: float) -> None:
        self.delays.append(d)
        self.now += d

    def clock(self) -> float:
        return self.now

    def policy(self, **kw: Any) -> RetryPolicy:
        kw.setdefault("jitter", 0.0)
        return RetryPolicy(sleep=self.sleep, clock=self.clock, **kw)


Handler = Callable[[httpx.Request], Union[httpx.Response, Exception]]


class FakeServer:
    """One session ``s1``. ``store(frame_id)`` applies a frame; ``pending`` holds ids queued
    but not applied (answer 409 too); ``script`` is a queue of canned answers / exceptions
    for POST /frames that take precedence over the normal behaviour."""

    def __init__(self) -> None:
        self.stored: list[str] = []
        self.pending: set[str] = set()
        self.script: deque[Union[httpx.Response, Exception, Callable[[httpx.Request], Any]]] = deque()
        self.requests: list[httpx.Request] = []
        self.ws_open = 0
        #: Per WebSocket message: (server, frame_id, message number on its connection) ->
        #: "apply" | "overload" | "drop" (stored, then the connection dies before the
        #: answer) | "drop-unstored" (dies without storing).
        self.ws_policy: Callable[[FakeServer, str, int], str] = lambda s, f, n: "apply"

    # -- the session ----------------------------------------------------------------

    def store(self, frame_id: str) -> dict[str, Any]:
        self.stored.append(frame_id)
        return delta(len(self.stored), frame_id, len(self.stored) - 1)

    def node_link(self) -> dict[str, Any]:
        nodes = [
            {"id": f"place:{i}", "type": "place", "index": i, "frame_id": f}
            for i, f in enumerate(self.stored)
        ]
        return {"directed": False, "multigraph": False, "graph": {}, "nodes": nodes, "links": []}

    def info(self) -> dict[str, Any]:
        return {
            "id": "s1",
            "config": {
                "mode": "aomsg",
                "pp_threshold": 0.3,
                "object_threshold": 0.2,
                "box_source": "detector",
            },
            "counts": {
                "places": len(self.stored),
                "place_edges": 0,
                "objects": 0,
                "detections": 0,
                "pending_frames": len(self.pending),
            },
            "timings": {"created_at_ms": 0, "model_ms_total": 0, "queued_ms_total": 0, "mapper_ms_total": 0},
        }

    # -- HTTP -----------------------------------------------------------------------

    def frame_ids_of(self, request: httpx.Request) -> list[str]:
        ctype = request.headers.get("content-type", "")
        body = request.content
        if ctype.startswith("application/json"):
            return [f["frame_id"] for f in json.loads(body)["frames"]]
        ids = []
        for part in body.split(b"Content-Disposition: form-data; name=")[1:]:
            name = part.split(b'"')[1].decode()
            if name != "detections":
                ids.append(name)
        return ids

    def post_frames(self, request: httpx.Request) -> httpx.Response:
        ids = self.frame_ids_of(request)
        for f in ids:
            if f in self.stored or f in self.pending:
                return httpx.Response(409, json=error("duplicate_frame", f"frame {f} already in session"))
        return httpx.Response(200, json={"session_id": "s1", "frames": [self.store(f) for f in ids]})

    def handle(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        path = request.url.path
        if path == "/info":
            return httpx.Response(200, json=INFO)
        if path == "/v1/sessions" and request.method == "POST":
            return httpx.Response(201, json={"id": "s1"})
        if path == "/v1/sessions/s1" and request.method == "GET":
            return httpx.Response(200, json=self.info())
        if path in ("/v1/sessions/s1/graph", "/v1/sessions/s1/view/lod.json"):
            return httpx.Response(200, json=self.node_link())
        if path == "/v1/sessions/s1/subgraph":
            f = request.url.params.get("frame")
            if f in self.stored:
                return httpx.Response(200, json={"seed": {"type": "place", "frame_id": f}})
            return httpx.Response(404, json=error("not_found", "no such node"))
        if path == "/v1/sessions/s1/frames" and request.method == "POST":
            if self.script:
                step = self.script.popleft()
                if isinstance(step, Exception):
                    raise step
                if isinstance(step, httpx.Response):
                    return step
                out = step(request)
                if isinstance(out, Exception):
                    raise out
                assert isinstance(out, httpx.Response)
                return out
            return self.post_frames(request)
        if path.startswith("/v1/sessions/"):
            return httpx.Response(404, json=error("session_not_found", path))
        return httpx.Response(404, json=error("not_found", path))

    def client(self, sleeps: Sleeps, **policy: Any) -> Client:
        return Client(
            "http://fake",
            transport=httpx.MockTransport(self.handle),
            retry=sleeps.policy(**policy),
            ws_connect=self.ws_connect,
        )

    # -- WebSocket ------------------------------------------------------------------

    def ws_connect(self, url: str, headers: dict[str, str], timeout: float) -> FakeWs:
        self.ws_open += 1
        return FakeWs(self)


class FakeWs:
    def __init__(self, server: FakeServer) -> None:
        self.server = server
        self.answers: deque[str] = deque()
        self.dead = False
        self.n = 0

    def send(self, message: str) -> None:
        if self.dead:
            raise ConnectionError("closed")
        self.n += 1
        frame_id = json.loads(message)["frame_id"]
        s = self.server
        what = s.ws_policy(s, frame_id, self.n)
        if what == "drop":
            if frame_id not in s.stored:
                s.store(frame_id)
            self.dead = True
            return
        if what == "drop-unstored":
            self.dead = True
            return
        if what == "overload":
            self.answers.append(json.dumps(error("overloaded", "queue full", line=self.n, frame_id=frame_id)))
            return
        if frame_id in s.stored or frame_id in s.pending:
            self.answers.append(json.dumps(error("duplicate_frame", "dup", line=self.n, frame_id=frame_id)))
            return
        self.answers.append(json.dumps(s.store(frame_id)))

    def recv(self) -> str:
        if self.answers:
            return self.answers.popleft()
        raise ConnectionError("connection lost")

    def close(self) -> None:
        self.dead = True


INFO: dict[str, Any] = {
    "name": "msg-server",
    "version": "0.1.0",
    "api_version": "v1",
    "mode": "aomsg",
    "default_pp_threshold": 0.3,
    "default_object_threshold": 0.2,
    "limits": {
        "max_batch": 8,
        "queue_capacity": 4,
        "max_body_bytes": 1 << 26,
        "max_pixels": 1 << 26,
        "max_boxes": 256,
        "max_sessions": 100,
        "event_buffer": 1024,
    },
    "device": "cpu",
    "detector": {
        "status": "off",
        "default_prompt": "chair .",
        "default_box_threshold": 0.35,
        "default_text_threshold": 0.25,
    },
}


def frames(n: int, prefix: str = "f") -> list[tuple[str, bytes]]:
    return [(f"{prefix}{i:03d}", PNG_1x1) for i in range(n)]
