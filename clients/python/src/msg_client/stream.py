"""Pipelined uploads over the session WebSocket, and the SSE delta feed.

Why the WebSocket and not ``POST /stream`` (NDJSON): both run the same server code (each
message validated and queued on arrival, answered in order once applied), but reading the
answers of an NDJSON upload while it is still being sent needs a full-duplex HTTP client,
which ``httpx`` is not (it sends the whole body first). On a WebSocket each frame is one
message and each answer one message, so one thread can keep ``window`` frames in flight.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Generator, Iterable, Iterator, Optional, Protocol, Union

import httpx

from .errors import ApiError, ConnectionLostError, DuplicateFrameError, MsgError, OverloadedError, api_error
from .frames import FrameLike, WireFrame, encode_frame
from .retry import RETRY_ERROR_TYPES, RETRY_STATUSES
from .sse import parse_sse
from .types import Ack, DeltaEvent, FrameDelta, StreamStats

if TYPE_CHECKING:
    from .session import Session


class WsConnection(Protocol):
    """What :class:`FrameStream` needs of a WebSocket: text messages in and out. A lost
    connection raises :class:`ConnectionError` (or another :class:`OSError`)."""

    def send(self, message: str) -> None: ...

    def recv(self) -> Union[str, bytes]: ...

    def close(self) -> None: ...


#: Opens a WebSocket: (url, headers, open timeout) -> connection. Raises :class:`ApiError`
#: when the server answers the handshake with an error, :class:`OSError` when it cannot be
#: reached.
WsConnect = Callable[[str, dict[str, str], float], WsConnection]


class _WebsocketsConnection:
    """``websockets``' sync client behind :class:`WsConnection`."""

    def __init__(self, conn: Any) -> None:
        self._conn = conn

    def send(self, message: str) -> None:
        from websockets.exceptions import WebSocketException

        try:
            self._conn.send(message)
        except WebSocketException as e:
            raise ConnectionError(f"websocket: {e}") from e

    def recv(self) -> Union[str, bytes]:
        from websockets.exceptions import WebSocketException

        try:
            msg = self._conn.recv()
        except WebSocketException as e:
            raise ConnectionError(f"websocket: {e}") from e
        return msg if isinstance(msg, (str, bytes)) else bytes(msg)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.close()


def default_ws_connect(url: str, headers: dict[str, str], open_timeout: float) -> WsConnection:
    from websockets.exceptions import InvalidStatus, WebSocketException
    from websockets.sync.client import connect

    try:
        # Entered as a context manager: websockets >= 17.1 warns on a bare connect(); in every
        # version the connection's __enter__ returns the open connection itself.
        conn = connect(
            url,
            additional_headers=headers,
            open_timeout=open_timeout,
            max_size=None,
            compression=None,
            ping_interval=20,
            ping_timeout=60,
            close_timeout=2,
        ).__enter__()
    except InvalidStatus as e:
        r = e.response
        body: Any = None
        try:
            body = json.loads(bytes(r.body or b"").decode("utf-8", "replace"))
        except ValueError:
            body = None
        from .retry import parse_retry_after

        raise api_error(
            r.status_code,
            body,
            retry_after=parse_retry_after(r.headers.get("Retry-After")),
            fallback_message=f"websocket handshake: {r.status_code}",
        ) from e
    except (WebSocketException, TimeoutError) as e:
        raise ConnectionError(f"websocket handshake: {e}") from e
    return _WebsocketsConnection(conn)


@dataclass
class _Item:
    index: int
    wire: WireFrame
    sends: int = 0
    maybe_stored: bool = False  # sent on a connection that was lost before its answer

    @property
    def frame_id(self) -> str:
        return self.wire.frame_id


def _is_error(msg: dict[str, Any]) -> bool:
    return "error_type" in msg and "seq" not in msg


class FrameStream(Iterator[Ack]):
    """An upload in progress: iterate for one :class:`Ack` per frame (in answer order,
    which is upload order unless a refused frame had to be re-sent after later ones were
    taken: ``stats.out_of_order`` counts those). ``errors`` holds the refusals skipped under
    ``on_error="skip"``. :meth:`run` consumes it all and returns the acks."""

    def __init__(
        self,
        session: Session,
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
    ) -> None:
        if window < 1:
            raise ValueError("window must be at least 1")
        if on_error not in ("raise", "skip"):
            raise ValueError("on_error is 'raise' or 'skip'")
        if transport not in ("auto", "ws", "http"):
            raise ValueError("transport is 'auto', 'ws' or 'http'")
        self.session = session
        self.window = window
        self.strict_order = strict_order
        self.on_error = on_error
        self.transport = transport
        self.stats = StreamStats()
        self.errors: list[ApiError] = []
        self._frames = iter(frames)
        self._encode = {"image_format": image_format, "quality": quality, "max_side": max_side}
        self._skip_stored = skip_stored
        self._skip: set[str] = set()
        self._index = 0
        self._max_applied = -1
        self._gen = self._run()

    def __iter__(self) -> FrameStream:
        return self

    def __next__(self) -> Ack:
        return next(self._gen)

    def close(self) -> None:
        """Stops the upload (closes the connection); frames in flight may or may not be stored."""
        self._gen.close()

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self) -> list[Ack]:
        """Uploads everything; the acks, without the image bytes (``Ack.frame`` is None)."""
        out = []
        for ack in self:
            ack.frame = None
            out.append(ack)
        return out

    # -- internals --------------------------------------------------------------------

    def _next_item(self) -> Optional[_Item]:
        for f in self._frames:
            w = encode_frame(f, **self._encode)  # type: ignore[arg-type]
            if w.frame_id in self._skip:
                self.stats.skipped_stored += 1
                continue
            item = _Item(self._index, w)
            self._index += 1
            return item
        return None

    def _applied(self, item: _Item, delta: Optional[FrameDelta], already: bool) -> Ack:
        if delta is not None:
            self.stats.applied += 1
        else:
            self.stats.already_stored += 1
        if item.index < self._max_applied:
            self.stats.out_of_order += 1
        self._max_applied = max(self._max_applied, item.index)
        return Ack(item.frame_id, delta, already, item.sends, frame=item.wire)

    def _run(self) -> Generator[Ack, None, None]:
        if self._skip_stored:
            self._skip = set(self.session.frame_ids())
        if self.transport == "http":
            yield from self._run_http(deque())
            return
        yield from self._run_ws()

    def _run_http(self, first: deque[_Item]) -> Iterator[Ack]:
        while True:
            batch = [first.popleft().wire for _ in range(min(self.window, len(first)))]
            while len(batch) < self.window:
                item = self._next_item()
                if item is None:
                    break
                batch.append(item.wire)
            if not batch:
                return
            yield from self.session.add_frames(batch, batch_size=self.window, stats=self.stats)

    def _connect(self) -> Optional[WsConnection]:
        """Opens the WebSocket (with the retry rule); None when ``auto`` should fall back."""
        client = self.session.client
        url = client.url.replace("https://", "wss://", 1).replace("http://", "ws://", 1)
        url = f"{url}{self.session.path}/ws"
        headers = {k: v for k, v in client.headers.items() if k.lower() != "user-agent"}
        connect = client.ws_connect or default_ws_connect
        state = client.retry.start()
        while True:
            try:
                return connect(url, headers, min(client.timeout, 30.0))
            except ApiError as e:
                if e.status in RETRY_STATUSES and state.can_retry():
                    state.wait(e.retry_after)
                    continue
                if self.transport == "auto" and e.status in (400, 405, 426, 501):
                    return None
                raise
            except OSError as e:
                if not state.can_retry():
                    raise ConnectionLostError(f"websocket {url}: {e}") from e
                state.wait()

    def _run_ws(self) -> Iterator[Ack]:
        policy = self.session.client.retry
        state = policy.start()  # failures since the last progress (reconnects, overloads)
        queue: deque[_Item] = deque()  # to send before new frames, in upload order
        inflight: deque[_Item] = deque()
        held: list[_Item] = []  # refused for a full queue; re-sent once inflight drains
        hold = False  # stop sending until everything in flight is answered
        # More frames in flight than the queue holds only earns refusals.
        try:
            cap = self.session.client.info().limits.queue_capacity
        except (ApiError, ConnectionLostError, KeyError, ValueError):
            cap = 0
        top = min(self.window, cap) if cap > 0 else self.window
        window = top
        streak = 0
        refused_once = False
        source_done = False
        conn: Optional[WsConnection] = None
        try:
            while True:
                if conn is None:
                    conn = self._connect()
                    if conn is None:  # no WebSocket here: plain requests
                        yield from self._run_http(queue)
                        return
                raw: Union[str, bytes, None] = None
                try:
                    while not hold and len(inflight) < window:
                        item = queue.popleft() if queue else None
                        if item is None and not source_done:
                            item = self._next_item()
                            source_done = item is None
                        if item is None:
                            break
                        item.sends += 1
                        self.stats.sent += 1
                        inflight.append(item)
                        conn.send(item.wire.to_line())
                    if inflight:
                        raw = conn.recv()
                except OSError as e:
                    conn.close()
                    conn = None
                    for it in inflight:
                        it.maybe_stored = True
                    lost = list(inflight) + held
                    inflight.clear()
                    held.clear()
                    hold = False
                    queue = deque(sorted([*queue, *lost], key=lambda x: x.index))
                    self.stats.reconnects += 1
                    self.stats.retried += len(lost)
                    # Slow start: one frame at a time until frames go through again, so a
                    # re-sent frame still queued from the lost connection is not overtaken.
                    window, streak = 1, 0
                    if not state.can_retry():
                        raise ConnectionLostError(
                            f"connection to {self.session.client.url} lost and not regained: {e}",
                        ) from e
                    state.wait()
                    continue

                if raw is None:
                    if not hold and not queue and source_done:
                        return
                else:
                    item = inflight.popleft()
                    ack = self._answer(item, raw, queue, held)
                    if ack is None:
                        if (held or (queue and queue[0] is item)) and not hold:
                            # One frame in flight until frames go through again: a frame sent
                            # behind a refused one may be taken and overtake it.
                            hold, refused_once = True, True
                            window, streak = 1, 0
                    else:
                        if ack.delta is not None:
                            state.reset()
                            streak += 1
                            grow = not (self.strict_order and refused_once)
                            if grow and window < top and streak >= 2 * window:
                                window, streak = window + 1, 0
                        yield ack

                if hold and not inflight:
                    # Everything sent before the refusal is answered: back off, then send the
                    # refused frames again, first and in upload order.
                    if not state.can_retry():
                        first = (held or list(queue))[0]
                        raise OverloadedError(
                            429,
                            "overloaded",
                            f"frame {first.frame_id!r} could not be applied within the retry budget",
                            frame_id=first.frame_id,
                        )
                    state.wait()
                    queue = deque(sorted([*queue, *held], key=lambda x: x.index))
                    held.clear()
                    hold = False
        finally:
            if conn is not None:
                conn.close()

    def _answer(
        self, item: _Item, raw: Union[str, bytes], queue: deque[_Item], held: list[_Item]
    ) -> Optional[Ack]:
        """The answer to ``item``: its Ack, or None when it must be sent again (then it is
        in ``held``, or first in ``queue``) or was skipped."""
        text = raw.decode("utf-8") if isinstance(raw, bytes) else raw
        msg = json.loads(text)
        if not isinstance(msg, dict):
            raise MsgError(f"unexpected stream message: {text[:200]}")
        if not _is_error(msg):
            delta = FrameDelta.from_json(msg)
            if delta.frame_id != item.frame_id:
                raise MsgError(f"answer for frame {delta.frame_id!r} where {item.frame_id!r} was expected")
            return self._applied(item, delta, False)
        err = api_error(None, msg, frame_id=item.frame_id)
        if err.error_type in RETRY_ERROR_TYPES:
            self.stats.overloaded += err.error_type == "overloaded"
            self.stats.retried += 1
            held.append(item)
            return None
        if isinstance(err, DuplicateFrameError) and item.maybe_stored:
            stored, _ = self.session.settle([item.frame_id])
            if item.frame_id in stored:
                return self._applied(item, None, True)
            self.stats.retried += 1
            queue.appendleft(item)
            return None
        self.stats.failed += 1
        if self.on_error == "raise":
            raise err
        self.errors.append(err)
        return None


class EventStream(Iterator[DeltaEvent]):
    """The SSE feed of one session; ``last_event_id`` is the id of the last event received
    (pass it to :meth:`Session.events` to resume later).

    ``gaps`` lists ``(first, last)`` id ranges that were never delivered: the server keeps the
    newest ``event_buffer`` events of a session in memory only, so a resume from further back,
    or across a server restart, skips the older ones (read the graph again to catch up)."""

    def __init__(
        self,
        session: Session,
        last_event_id: Optional[int],
        *,
        reconnect: bool = True,
        idle_timeout: Optional[float] = None,
        keepalive_timeout: float = 45.0,
    ) -> None:
        self.session = session
        self.last_event_id = last_event_id
        self.reconnect = reconnect
        self.idle_timeout = idle_timeout
        self.keepalive_timeout = keepalive_timeout
        self.reconnects = 0
        self.gaps: list[tuple[int, int]] = []
        self._gen = self._run()

    def __iter__(self) -> EventStream:
        return self

    def __next__(self) -> DeltaEvent:
        return next(self._gen)

    def close(self) -> None:
        self._gen.close()

    def __enter__(self) -> EventStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> Generator[DeltaEvent, None, None]:
        from .client import error_of

        client = self.session.client
        state = client.retry.start()
        last_event = time.monotonic()
        connected_once = False
        while True:
            headers = {"Accept": "text/event-stream"}
            if self.last_event_id is not None:
                headers["Last-Event-ID"] = str(self.last_event_id)
            read = self.keepalive_timeout
            if self.idle_timeout is not None:
                read = max(0.05, min(read, self.idle_timeout - (time.monotonic() - last_event)))
            timeout = httpx.Timeout(connect=10.0, read=read, write=10.0, pool=10.0)
            try:
                with client.http.stream(
                    "GET", f"{self.session.path}/events", headers=headers, timeout=timeout
                ) as r:
                    if r.status_code != 200:
                        r.read()
                        err = error_of(r)
                        if err.error_type == "session_not_found" and connected_once:
                            return  # deleted: its stream ended
                        if r.status_code in RETRY_STATUSES and self.reconnect and state.can_retry():
                            state.wait(err.retry_after)
                            continue
                        raise err
                    connected_once = True
                    state.reset()
                    for msg in parse_sse(self._lines(r, last_event)):
                        if msg.event != "delta":
                            continue
                        delta = FrameDelta.from_json(json.loads(msg.data))
                        eid = int(msg.id) if msg.id and msg.id.isdigit() else delta.seq
                        if self.last_event_id is not None and eid > self.last_event_id + 1:
                            self.gaps.append((self.last_event_id + 1, eid - 1))
                        self.last_event_id = eid
                        last_event = time.monotonic()
                        yield DeltaEvent(eid, delta)
            except _Idle:
                return
            except httpx.TransportError as e:
                if self.idle_timeout is not None and time.monotonic() - last_event >= self.idle_timeout:
                    return
                if not self.reconnect or not state.can_retry():
                    raise ConnectionLostError(f"event stream of {self.session.id}: {e}") from e
                self.reconnects += 1
                state.wait()
                continue
            # The server ended the stream (deleted session, shutdown): reconnect to find out.
            if not self.reconnect:
                return
            self.reconnects += 1
            state.wait()

    def _lines(self, r: httpx.Response, last_event: float) -> Iterator[str]:
        for line in r.iter_lines():
            if self.idle_timeout is not None and time.monotonic() - last_event >= self.idle_timeout:
                raise _Idle()
            yield line
            if line.startswith("id:") or line.startswith("data:"):
                last_event = time.monotonic()


class _Idle(Exception):
    pass
