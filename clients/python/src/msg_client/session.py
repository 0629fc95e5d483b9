"""One session of the server: upload frames, follow deltas, read the graph."""

from __future__ import annotations

import json
import os
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Optional, Sequence, Union, overload
from urllib.parse import quote

import httpx

from .errors import ApiError, ConnectionLostError, DuplicateFrameError, SessionNotFoundError
from .frames import FrameLike, WireFrame, encode_frame
from .graph import from_node_link, place_frame_ids
from .images import ImageLike, encode_image
from .retry import RETRY_STATUSES
from .types import (
    Ack,
    Detection,
    DetectionLike,
    FrameDelta,
    GraphFormat,
    Json,
    Localization,
    SessionInfo,
    StreamStats,
    Subgraph,
)

if TYPE_CHECKING:
    import networkx as nx

    from .client import Client
    from .stream import EventStream, FrameStream

#: The server's default ``--max-request-frames`` (not reported by ``/info``).
DEFAULT_MAX_REQUEST_FRAMES = 64

# Frame ids that can be multipart part names as they are; others go as JSON.
_MULTIPART_SAFE = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._:-+@")


class _TooManyFrames(Exception):
    pass


class Session:
    """A session on the server (``client.create_session()`` or ``client.session(id)``)."""

    def __init__(self, client: Client, session_id: str) -> None:
        self.client = client
        self.id = session_id
        self.path = f"/v1/sessions/{quote(session_id, safe='')}"

    def __repr__(self) -> str:
        return f"Session({self.id!r} at {self.client.url})"

    # -- the session ------------------------------------------------------------------

    def info(self) -> SessionInfo:
        """``GET /v1/sessions/{id}``: config, counts and timings."""
        return SessionInfo.from_json(self.client.get_json(self.path))

    def delete(self) -> None:
        """``DELETE /v1/sessions/{id}``. A retried delete that finds the session gone is
        done (the first attempt deleted it)."""
        attempts: list[int] = []
        try:
            self.client.send("DELETE", self.path, attempts_out=attempts)
        except SessionNotFoundError:
            if not attempts or attempts[0] <= 1:
                raise

    # -- which frames it has ----------------------------------------------------------

    def frame_ids(self) -> list[str]:
        """The ids of the frames the session has stored, in apply order.

        The server has no route listing a session's frame ids: this reads the place nodes of
        the viewer's level-of-detail page with no edges (``view/lod.json?limit=0``, a few
        dozen bytes a frame), or of the node-link export where that route is missing."""
        resp = self.client.send(
            "GET", f"{self.path}/view/lod.json", params={"offset": 0, "limit": 0}, ok=(400, 404)
        )
        if resp.status_code == 200:
            return place_frame_ids(resp.json())
        try:
            body = resp.json()
        except ValueError:
            body = None
        if isinstance(body, dict) and body.get("error_type") == "session_not_found":
            raise SessionNotFoundError(404, "session_not_found", str(body.get("error", "")), body=body)
        return place_frame_ids(self.node_link())

    def has_frame(self, frame_id: str) -> bool:
        """Whether the session's graph has the frame (a place node), via a 0-hop subgraph."""
        resp = self.client.send(
            "GET", f"{self.path}/subgraph", params={"frame": frame_id, "hops": 0}, ok=(404,)
        )
        if resp.status_code == 200:
            return True
        try:
            body = resp.json()
        except ValueError:
            body = None
        if isinstance(body, dict) and body.get("error_type") == "session_not_found":
            raise SessionNotFoundError(404, "session_not_found", str(body.get("error", "")), body=body)
        return False

    def stored_among(self, frame_ids: Sequence[str]) -> set[str]:
        """Those of ``frame_ids`` the session has stored."""
        if len(frame_ids) <= 8:
            return {f for f in frame_ids if self.has_frame(f)}
        have = set(self.frame_ids())
        return {f for f in frame_ids if f in have}

    def settle(self, frame_ids: Sequence[str]) -> tuple[set[str], list[str]]:
        """After 409 ``duplicate_frame`` on re-sent frames: (stored, missing).

        409 means the id is stored *or still queued*: a frame of a dropped connection can
        be queued when its re-send arrives and then be skipped (the server drops the work of
        a client that went away). So a frame counts as stored only once the graph has it; one
        that is neither stored nor pending any more is missing and must be sent again."""
        state = self.client.retry.start()
        while True:
            stored = self.stored_among(frame_ids)
            missing = [f for f in frame_ids if f not in stored]
            if not missing:
                return stored, []
            pending = self.info().counts.pending_frames
            if pending == 0 or not state.can_retry():
                stored |= self.stored_among(missing)
                return stored, [f for f in frame_ids if f not in stored]
            state.wait()

    # -- uploads ----------------------------------------------------------------------

    def add_frames(
        self,
        frames: Iterable[Union[FrameLike, WireFrame]],
        *,
        image_format: Optional[str] = None,
        quality: int = 90,
        max_side: Optional[int] = None,
        batch_size: Optional[int] = None,
        skip_stored: bool = False,
        stats: Optional[StreamStats] = None,
    ) -> list[Ack]:
        """``POST /frames``: uploads ``frames`` in order, ``batch_size`` per request (default:
        what the server takes in one request), each request all-or-nothing.

        A frame is a :class:`~msg_client.Frame`, a path (id: the file stem), or a tuple
        ``(frame_id, image[, detections])`` where the image is a path, PNG/JPEG bytes, a PIL
        image or a numpy array (encoded as ``image_format``: ``"png"`` or ``"jpeg"``).
        ``max_side`` downscales (boxes with it). Follows the retry rule; a frame whose
        re-sent request is answered 409 ``duplicate_frame`` and which the graph has counts as
        stored (its :class:`Ack` has ``already_stored``). ``skip_stored`` first asks the
        server which frames it has and leaves those out."""
        stats = stats if stats is not None else StreamStats()
        skip = set(self.frame_ids()) if skip_stored else set()
        size = batch_size or self._request_limit()
        out: list[Ack] = []
        remaining: deque[WireFrame] = deque()
        it = iter(frames)
        exhausted = False
        while True:
            while not exhausted and len(remaining) < size:
                try:
                    f = next(it)
                except StopIteration:
                    exhausted = True
                    break
                if isinstance(f, WireFrame):
                    w = f
                else:
                    w = encode_frame(f, image_format=image_format, quality=quality, max_side=max_side)
                if w.frame_id in skip:
                    stats.skipped_stored += 1
                    continue
                remaining.append(w)
            if not remaining:
                return out
            batch = [remaining.popleft() for _ in range(min(size, len(remaining)))]
            try:
                out.extend(self._post_batch(batch, stats))
            except _TooManyFrames:
                if len(batch) == 1:
                    raise
                size = max(1, len(batch) // 2)
                remaining.extendleft(reversed(batch))

    def add_frame(
        self,
        frame_id: str,
        image: ImageLike,
        detections: Optional[Sequence[DetectionLike]] = None,
        **kwargs: Any,
    ) -> Ack:
        """One frame (see :meth:`add_frames`)."""
        return self.add_frames([(frame_id, image, detections)], **kwargs)[0]

    def _request_limit(self) -> int:
        try:
            cap = self.client.info().limits.queue_capacity
        except (ApiError, ConnectionLostError, KeyError):
            return 16
        return max(1, min(DEFAULT_MAX_REQUEST_FRAMES, cap or DEFAULT_MAX_REQUEST_FRAMES))

    def _post_once(self, batch: list[WireFrame]) -> httpx.Response:
        multipart = all(
            w.frame_id != "detections"
            and set(w.frame_id) <= _MULTIPART_SAFE
            and not w.frame_id.endswith("\\")
            for w in batch
        )
        if not multipart:
            return self.client.http.post(f"{self.path}/frames", json={"frames": [w.to_json() for w in batch]})
        files: list[tuple[str, tuple[Optional[str], bytes, str]]] = [
            (w.frame_id, (f"{w.frame_id}.{w.image.format}", w.image.data, w.image.media_type)) for w in batch
        ]
        dets = {w.frame_id: [d.to_json() for d in w.detections] for w in batch if w.detections}
        if dets:
            files.append(("detections", (None, json.dumps(dets).encode(), "application/json")))
        return self.client.http.post(f"{self.path}/frames", files=files)

    def _post_batch(self, batch: list[WireFrame], stats: StreamStats) -> list[Ack]:
        """One request's frames, with the retry rule; the answers in frame order."""
        from .client import error_of

        state = self.client.retry.start()
        pending = list(batch)
        sends = {w.frame_id: 0 for w in batch}
        maybe_stored = False  # an earlier attempt may have reached the store
        acks: dict[str, Ack] = {}
        while pending:
            for w in pending:
                sends[w.frame_id] += 1
            stats.sent += len(pending)
            try:
                resp = self._post_once(pending)
            except httpx.TransportError as e:
                if not isinstance(e, (httpx.ConnectError, httpx.ConnectTimeout)):
                    maybe_stored = True
                if not state.can_retry():
                    raise ConnectionLostError(
                        f"POST {self.path}/frames: {type(e).__name__}: {e}",
                        acknowledged=[a.frame_id for a in acks.values()],
                    ) from e
                stats.reconnects += 1
                stats.retried += len(pending)
                state.wait()
                continue
            if resp.status_code == 200:
                for d in resp.json()["frames"]:
                    delta = FrameDelta.from_json(d)
                    acks[delta.frame_id] = Ack(delta.frame_id, delta, False, sends.get(delta.frame_id, 1))
                    stats.applied += 1
                break
            err = error_of(resp)
            if err.error_type == "too_many_frames" and len(pending) > 1 and not acks:
                raise _TooManyFrames()
            if resp.status_code in RETRY_STATUSES and state.can_retry():
                if resp.status_code >= 500:
                    maybe_stored = True
                stats.overloaded += err.error_type == "overloaded"
                stats.retried += len(pending)
                state.wait(err.retry_after)
                continue
            if isinstance(err, DuplicateFrameError) and maybe_stored:
                stored, missing = self.settle([w.frame_id for w in pending])
                for w in pending:
                    if w.frame_id in stored:
                        acks[w.frame_id] = Ack(w.frame_id, None, True, sends[w.frame_id])
                        stats.already_stored += 1
                pending = [w for w in pending if w.frame_id in missing]
                if pending and not state.can_retry():
                    raise err
                if pending:
                    state.wait()
                continue
            raise err
        return [acks[w.frame_id] for w in batch if w.frame_id in acks]

    def stream(
        self,
        frames: Iterable[FrameLike],
        *,
        window: int = 8,
        image_format: Optional[str] = None,
        quality: int = 90,
        max_side: Optional[int] = None,
        skip_stored: bool = False,
        on_error: str = "raise",
        transport: str = "auto",
        strict_order: bool = False,
    ) -> FrameStream:
        """Uploads ``frames`` over the session's WebSocket (``/ws``), pipelined: at most
        ``window`` frames are in flight (sent, not yet answered), and each answer comes back
        as soon as its frame is applied. Iterate the result for one :class:`Ack` per frame;
        ``.stats`` counts what happened.

        Back-pressure: the window is at most the server's queue capacity (``/info``), and the
        server stops reading while its queue is full. A frame refused as ``overloaded`` (by a
        server that refuses stream frames on a full queue instead of waiting) stops the
        sending; once every frame sent before has been answered the refused ones are
        sent again, first and in order, after a backoff, with one frame in flight (the window
        grows back by one per ``2 * window`` frames applied). A frame that was already in flight
        behind a refused one may have been taken, and so applied before it
        (``stats.out_of_order``); ``strict_order=True`` keeps one frame in flight after the
        first refusal, so that happens at most once. A lost connection is re-opened with
        backoff and the frames in flight are re-sent (a 409 ``duplicate_frame`` then counts
        as stored, once confirmed).
        ``on_error="skip"`` goes on past a frame the server refuses for another reason
        (bad image, bad boxes), recording it in ``.errors``; ``"raise"`` stops there.
        ``transport="http"`` uses sequential ``POST /frames`` requests of ``window`` frames
        instead (``"auto"``: the WebSocket, or requests where it cannot be opened).
        """
        from .stream import FrameStream

        return FrameStream(
            self,
            frames,
            window=window,
            image_format=image_format,
            quality=quality,
            max_side=max_side,
            skip_stored=skip_stored,
            on_error=on_error,
            transport=transport,
            strict_order=strict_order,
        )

    def events(
        self,
        last_event_id: Optional[int] = None,
        *,
        reconnect: bool = True,
        idle_timeout: Optional[float] = None,
    ) -> EventStream:
        """``GET /events``: the session's deltas as :class:`~msg_client.types.DeltaEvent`, from
        after ``last_event_id`` (None: live from now; 0: every event the server keeps), then
        live. A dropped stream is re-opened with ``Last-Event-ID`` set to the last event
        received, so nothing is missed or repeated. Iteration ends when the session is
        deleted, or after ``idle_timeout`` seconds without an event."""
        from .stream import EventStream

        return EventStream(self, last_event_id, reconnect=reconnect, idle_timeout=idle_timeout)

    # -- the graph --------------------------------------------------------------------

    def node_link(self) -> Json:
        """The graph as node-link JSON (the server's ``format=node-link``)."""
        return dict(self.client.get_json(f"{self.path}/graph", params={"format": "node-link"}))

    def graph(self) -> nx.Graph[Any]:
        """The graph as a :class:`networkx.Graph` (from the node-link export): nodes
        ``place:<i>`` and ``object:<id>``, edges ``place-place`` and ``place-object``."""
        return from_node_link(self.node_link())

    @overload
    def export(
        self,
        format: GraphFormat = ...,
        *,
        path: None = None,
        video_id: Optional[str] = ...,
        pp_sim: bool = ...,
    ) -> Union[Json, str]: ...

    @overload
    def export(
        self,
        format: GraphFormat = ...,
        *,
        path: Union[str, os.PathLike[str]],
        video_id: Optional[str] = ...,
        pp_sim: bool = ...,
    ) -> Path: ...

    def export(
        self,
        format: GraphFormat = "node-link",
        *,
        path: Union[str, os.PathLike[str], None] = None,
        video_id: Optional[str] = None,
        pp_sim: bool = False,
    ) -> Union[Json, str, Path]:
        """``GET /graph?format=...``: ``node-link`` and ``results`` (the published
        ``results.json``; ``video_id``, ``pp_sim`` add to it) as parsed JSON, ``graphml`` and
        ``pairs`` as text; with ``path`` the export is streamed to that file instead (for
        graphs of any size) and the path returned."""
        params: dict[str, Any] = {"format": format}
        if video_id is not None:
            params["video_id"] = video_id
        if pp_sim:
            params["pp_sim"] = "true"
        url = f"{self.path}/graph"
        if path is None:
            resp = self.client.send("GET", url, params=params)
            if format in ("node-link", "results"):
                return dict(resp.json())
            return resp.text
        dest = Path(path)
        state = self.client.retry.start()
        tmp = dest.with_name(dest.name + ".part")
        while True:
            try:
                with self.client.http.stream("GET", url, params=params) as resp:
                    if resp.status_code >= 400:
                        resp.read()
                        from .client import error_of

                        err = error_of(resp)
                        if resp.status_code in RETRY_STATUSES and state.can_retry():
                            state.wait(err.retry_after)
                            continue
                        raise err
                    with open(tmp, "wb") as f:
                        for chunk in resp.iter_bytes():
                            f.write(chunk)
                os.replace(tmp, dest)
                return dest
            except httpx.TransportError as e:
                if not state.can_retry():
                    raise ConnectionLostError(f"GET {url}: {e}") from e
                state.wait()

    # -- queries ----------------------------------------------------------------------

    def localize(
        self,
        image: ImageLike,
        detections: Optional[Sequence[DetectionLike]] = None,
        k: int = 5,
        *,
        image_format: Optional[str] = None,
        max_side: Optional[int] = None,
    ) -> Localization:
        """``POST /localize``: the ``k`` places most like ``image`` and, per query box, the
        object it matches. The session is not changed."""
        import base64

        img = encode_image(image, format=image_format, max_side=max_side)
        body: Json = {"image_base64": base64.b64encode(img.data).decode("ascii"), "k": k}
        if detections:
            body["detections"] = [Detection.of(d).scaled(img.scale).to_json() for d in detections]
        return Localization.from_json(self.client.send("POST", f"{self.path}/localize", json=body).json())

    def subgraph(
        self,
        node: Optional[str] = None,
        *,
        frame: Optional[str] = None,
        object: Optional[int] = None,
        hops: int = 1,
    ) -> Subgraph:
        """``GET /subgraph``: places and objects within ``hops`` of one seed: ``node`` (a frame
        id, ``frame:<id>`` or ``object:<n>``), ``frame`` or ``object``; with the image ids a
        reconstruction tool needs."""
        params = self._seed(node, frame, object, hops)
        return Subgraph.from_json(self.client.get_json(f"{self.path}/subgraph", params=params))

    def subgraph_pairs(
        self,
        node: Optional[str] = None,
        *,
        frame: Optional[str] = None,
        object: Optional[int] = None,
        hops: int = 1,
    ) -> str:
        """The subgraph's place-place edges as an hloc / COLMAP ``pairs.txt``."""
        params = self._seed(node, frame, object, hops)
        params["format"] = "pairs"
        return self.client.send("GET", f"{self.path}/subgraph", params=params).text

    @staticmethod
    def _seed(node: Optional[str], frame: Optional[str], object: Optional[int], hops: int) -> dict[str, Any]:
        seeds = [(k, v) for k, v in (("node", node), ("frame", frame), ("object", object)) if v is not None]
        if len(seeds) != 1:
            raise ValueError("subgraph takes exactly one of node, frame or object")
        return {seeds[0][0]: seeds[0][1], "hops": hops}

    def thumbnail(self, frame_id: str) -> bytes:
        """A stored frame's JPEG thumbnail."""
        return self.client.send("GET", f"{self.path}/frames/{quote(frame_id, safe='')}/thumbnail").content

    def view_url(self) -> str:
        """The web viewer's address for this session."""
        return f"{self.client.url}{self.path}/view"
