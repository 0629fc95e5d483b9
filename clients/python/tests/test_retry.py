"""The retry rule against a fake transport (no server needed)."""

from __future__ import annotations

import email.utils
import json
import time
from typing import Callable, Optional

import httpx
import pytest

from msg_client import ApiError, ConnectionLostError, DuplicateFrameError, OverloadedError
from msg_client.errors import SessionNotFoundError
from msg_client.retry import RetryPolicy, parse_retry_after
from msg_client.sse import parse_sse

from fakes import FakeServer, FakeWs, PNG_1x1, Sleeps, delta, error, frames


def test_parse_retry_after() -> None:
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after(" 0 ") == 0.0
    assert parse_retry_after(None) is None
    assert parse_retry_after("soon") is None
    when = email.utils.formatdate(time.time() + 30, usegmt=True)
    got = parse_retry_after(when)
    assert got is not None and 25 <= got <= 31


def test_backoff_grows_and_is_capped() -> None:
    p = RetryPolicy(base_delay=0.1, max_delay=1.0, jitter=0.0)
    assert [p.delay(i) for i in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    assert p.delay(0, retry_after=7.0) == 7.0
    assert p.delay(0, retry_after=1000.0) == p.max_retry_after


def test_429_without_retry_after_backs_off_and_503_honours_retry_after() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.script.extend(
        [
            httpx.Response(429, json=error("overloaded", "queue full")),
            httpx.Response(503, json=error("not_ready", "loading"), headers={"Retry-After": "2"}),
        ]
    )
    acks = server.client(sleeps).session("s1").add_frames(frames(2))
    assert [a.frame_id for a in acks] == ["f000", "f001"]
    assert all(a.delta is not None and not a.already_stored for a in acks)
    assert sleeps.delays == [0.1, 2.0]
    assert server.stored == ["f000", "f001"]


def test_connection_refused_is_retried_even_for_create() -> None:
    server, sleeps = FakeServer(), Sleeps()
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if len(calls) == 1:
            raise httpx.ConnectError("refused", request=request)
        return server.handle(request)

    c = server.client(sleeps)
    c.http = httpx.Client(base_url="http://fake", transport=httpx.MockTransport(handler))
    assert c.create_session().id == "s1"
    assert len(calls) == 2


def test_create_session_is_not_resent_after_the_request_may_have_arrived() -> None:
    server, sleeps = FakeServer(), Sleeps()

    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadError("reset", request=request)

    c = server.client(sleeps)
    c.http = httpx.Client(base_url="http://fake", transport=httpx.MockTransport(handler))
    with pytest.raises(ConnectionLostError):
        c.create_session()
    assert sleeps.delays == []


def test_other_errors_raise_at_once_with_status_and_type() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.script.append(httpx.Response(422, json=error("invalid_detections", "box outside the image")))
    with pytest.raises(ApiError) as e:
        server.client(sleeps).session("s1").add_frames(frames(1))
    assert e.value.status == 422 and e.value.error_type == "invalid_detections"
    assert "box outside" in e.value.message
    assert sleeps.delays == []


def test_unknown_session_is_a_typed_error() -> None:
    server, sleeps = FakeServer(), Sleeps()
    with pytest.raises(SessionNotFoundError) as e:
        server.client(sleeps).session("nope").info()
    assert e.value.status == 404


def test_budget_spent_raises_overloaded() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.script.extend([httpx.Response(429, json=error("overloaded"))] * 10)
    with pytest.raises(OverloadedError) as e:
        server.client(sleeps, max_attempts=4).session("s1").add_frames(frames(1))
    assert e.value.status == 429
    assert len(sleeps.delays) == 3


def test_lost_answer_then_409_on_the_resent_frame_counts_as_stored() -> None:
    server, sleeps = FakeServer(), Sleeps()

    def stored_then_reset(request: httpx.Request) -> Exception:
        server.post_frames(request)  # committed ...
        return httpx.ReadError("connection reset", request=request)  # ... answer lost

    server.script.append(stored_then_reset)
    acks = server.client(sleeps).session("s1").add_frames(frames(3))
    assert [(a.frame_id, a.already_stored, a.attempts) for a in acks] == [
        ("f000", True, 2),
        ("f001", True, 2),
        ("f002", True, 2),
    ]
    assert server.stored == ["f000", "f001", "f002"]  # not doubled


def test_409_on_a_first_send_is_an_error() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.stored.append("f000")
    with pytest.raises(DuplicateFrameError) as e:
        server.client(sleeps).session("s1").add_frames(frames(1))
    assert e.value.status == 409


def test_409_while_the_old_copy_is_still_queued_is_not_taken_for_stored() -> None:
    """The dropped connection's frame is still queued when the re-send arrives (409), and
    is then skipped by the server: the client must notice it is not in the graph and send
    it again."""
    server, sleeps = FakeServer(), Sleeps()

    def lost(request: httpx.Request) -> Exception:
        server.pending.add("f000")
        return httpx.ReadError("reset", request=request)

    def settle_then_409(request: httpx.Request) -> httpx.Response:
        out = server.post_frames(request)  # 409: pending
        server.pending.clear()  # the server drops the abandoned job
        return out

    server.script.extend([lost, settle_then_409])
    acks = server.client(sleeps).session("s1").add_frames(frames(1))
    assert [(a.frame_id, a.already_stored, a.delta is not None) for a in acks] == [("f000", False, True)]
    assert server.stored == ["f000"]


def test_too_many_frames_splits_the_request() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.script.append(httpx.Response(413, json=error("too_many_frames", "at most 2")))
    acks = server.client(sleeps).session("s1").add_frames(frames(4), batch_size=4)
    assert [a.frame_id for a in acks] == ["f000", "f001", "f002", "f003"]
    assert server.stored == ["f000", "f001", "f002", "f003"]


def test_skip_stored_leaves_out_what_the_session_has() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.stored.extend(["f000", "f001"])
    session = server.client(sleeps).session("s1")
    acks = session.add_frames(frames(4), skip_stored=True)
    assert [a.frame_id for a in acks] == ["f002", "f003"]
    assert session.frame_ids() == ["f000", "f001", "f002", "f003"]


# -- the WebSocket upload -----------------------------------------------------------


def test_stream_keeps_at_most_window_frames_in_flight() -> None:
    server, sleeps = FakeServer(), Sleeps()
    peak = 0
    sent = 0
    answered = 0

    orig_send, orig_recv = FakeWs.send, FakeWs.recv

    def send(self: FakeWs, message: str) -> None:
        nonlocal sent, peak
        sent += 1
        peak = max(peak, sent - answered)
        orig_send(self, message)

    def recv(self: FakeWs) -> str:
        nonlocal answered
        answered += 1
        return orig_recv(self)

    FakeWs.send, FakeWs.recv = send, recv  # type: ignore[method-assign]
    try:
        stream = server.client(sleeps).session("s1").stream(frames(20), window=3)
        acks = stream.run()
    finally:
        FakeWs.send, FakeWs.recv = orig_send, orig_recv  # type: ignore[method-assign]
    assert [a.frame_id for a in acks] == [f"f{i:03d}" for i in range(20)]
    assert peak == 3
    assert stream.stats.sent == 20 and stream.stats.applied == 20


def test_stream_overload_holds_then_resends_in_order() -> None:
    server, sleeps = FakeServer(), Sleeps()
    refused = {"f003", "f004"}

    def policy(s: FakeServer, frame_id: str, n: int) -> str:
        if frame_id in refused:
            refused.discard(frame_id)
            return "overload"
        return "apply"

    server.ws_policy = policy
    stream = server.client(sleeps).session("s1").stream(frames(10), window=2)
    acks = stream.run()
    assert sorted(a.frame_id for a in acks) == [f"f{i:03d}" for i in range(10)]
    assert len(server.stored) == 10 and len(set(server.stored)) == 10
    assert stream.stats.overloaded == 2
    assert sleeps.delays, "backed off before re-sending"
    # With window 2, f004 was sent while f003 was refused: both refused, so order held.
    assert server.stored == [f"f{i:03d}" for i in range(10)]
    assert stream.stats.out_of_order == 0


def test_stream_reconnects_and_counts_a_stored_resend_as_applied() -> None:
    server, sleeps = FakeServer(), Sleeps()
    dropped: list[str] = []

    def policy(s: FakeServer, frame_id: str, n: int) -> str:
        if frame_id == "f005" and not dropped:
            dropped.append(frame_id)
            return "drop"  # stored, answer lost, connection dies
        return "apply"

    server.ws_policy = policy
    stream = server.client(sleeps).session("s1").stream(frames(12), window=4)
    acks = stream.run()
    assert server.stored == [f"f{i:03d}" for i in range(12)]
    by_id = {a.frame_id: a for a in acks}
    assert len(acks) == 12
    assert by_id["f005"].already_stored and by_id["f005"].delta is None
    assert stream.stats.reconnects == 1 and server.ws_open == 2


def test_stream_resends_unstored_frames_after_a_drop() -> None:
    server, sleeps = FakeServer(), Sleeps()
    dropped: list[str] = []

    def policy(s: FakeServer, frame_id: str, n: int) -> str:
        if frame_id == "f002" and not dropped:
            dropped.append(frame_id)
            return "drop-unstored"
        return "apply"

    server.ws_policy = policy
    acks = server.client(sleeps).session("s1").stream(frames(6), window=3).run()
    assert server.stored == [f"f{i:03d}" for i in range(6)]
    by_id = {a.frame_id: a for a in acks}
    assert len(acks) == 6
    # f002 was lost unstored: applied by its re-send. f001's answer was lost with the
    # connection although it was stored: its re-send finds it stored.
    assert not by_id["f002"].already_stored and by_id["f002"].attempts == 2
    assert by_id["f001"].already_stored


def test_stream_gives_up_when_the_server_stays_away() -> None:
    server, sleeps = FakeServer(), Sleeps()

    def refuse(url: str, headers: dict[str, str], timeout: float) -> FakeWs:
        raise ConnectionRefusedError("refused")

    c = server.client(sleeps, max_elapsed=10.0)
    c.ws_connect = refuse
    with pytest.raises(ConnectionLostError):
        c.session("s1").stream(frames(2)).run()
    assert sum(sleeps.delays) >= 10.0


def test_stream_refusal_raises_or_is_skipped() -> None:
    server, sleeps = FakeServer(), Sleeps()
    server.stored.append("f001")  # a first-send duplicate: refused
    with pytest.raises(DuplicateFrameError):
        server.client(sleeps).session("s1").stream(frames(3)).run()
    server2 = FakeServer()
    server2.stored.append("f001")
    stream = server2.client(sleeps).session("s1").stream(frames(3), on_error="skip")
    assert [a.frame_id for a in stream.run()] == ["f000", "f002"]
    assert [e.error_type for e in stream.errors] == ["duplicate_frame"]


# -- SSE --------------------------------------------------------------------------


def _sse(events: list[dict[str, object]]) -> bytes:
    out = [": keep-alive\n\n"]
    for d in events:
        out.append(f"event: delta\nid: {d['seq']}\ndata: {json.dumps(d)}\n\n")
    return "".join(out).encode()


def test_parse_sse() -> None:
    msgs = list(parse_sse(["event: delta", "id: 7", "data: {}", "", ": ping", "", "data: a", "data: b", ""]))
    assert [(m.event, m.id, m.data) for m in msgs] == [("delta", "7", "{}"), ("message", "7", "a\nb")]


def test_events_resume_with_last_event_id() -> None:
    seen_headers: list[Optional[str]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen_headers.append(request.headers.get("last-event-id"))
        if len(seen_headers) == 1:
            return httpx.Response(200, content=_sse([delta(4, "a", 3), delta(5, "b", 4)]))
        if len(seen_headers) == 2:
            return httpx.Response(200, content=_sse([delta(6, "c", 5)]))
        if len(seen_headers) == 3:  # restarted: the events kept in memory are gone
            return httpx.Response(200, content=_sse([delta(9, "f", 8)]))
        return httpx.Response(404, json=error("session_not_found", "gone"))

    sleeps = Sleeps()
    from msg_client import Client

    c = Client("http://fake", transport=httpx.MockTransport(handler), retry=sleeps.policy())
    stream = c.session("s1").events(last_event_id=3)
    got = [e.id for e in stream]
    assert got == [4, 5, 6, 9]
    assert seen_headers == ["3", "5", "6", "9"]
    assert stream.last_event_id == 9
    assert stream.gaps == [(7, 8)]


def test_image_inputs(tmp_path: object) -> None:
    import numpy as np
    from PIL import Image

    from msg_client.images import decode_rgb, encode_image

    a = (np.arange(4 * 6 * 3) % 255).astype(np.uint8).reshape(4, 6, 3)
    png = encode_image(a)
    assert png.media_type == "image/png" and (decode_rgb(png.data) == a).all()
    jpg = encode_image(Image.fromarray(a), format="jpeg")
    assert jpg.data.startswith(b"\xff\xd8\xff")
    assert encode_image(PNG_1x1).data == PNG_1x1  # sent unchanged
    small = encode_image(np.zeros((100, 50, 3), np.uint8), max_side=20)
    assert small.scale == pytest.approx(0.2) and decode_rgb(small.data).shape == (20, 10, 3)
    with pytest.raises(ValueError):
        encode_image(np.zeros((4, 4, 2), np.uint8))


def _refuse_once(ids: set[str]) -> Callable[[FakeServer, str, int], str]:
    def policy(s: FakeServer, frame_id: str, n: int) -> str:
        if frame_id in ids:
            ids.discard(frame_id)
            return "overload"
        return "apply"

    return policy


def test_stream_window_is_capped_by_the_queue_capacity() -> None:
    server, sleeps = FakeServer(), Sleeps()  # /info says queue_capacity 4
    peak = 0
    orig = FakeWs.send

    def send(self: FakeWs, message: str) -> None:
        nonlocal peak
        orig(self, message)
        peak = max(peak, len(self.answers))

    FakeWs.send = send  # type: ignore[method-assign]
    try:
        server.client(sleeps).session("s1").stream(frames(12), window=10).run()
    finally:
        FakeWs.send = orig  # type: ignore[method-assign]
    assert peak == 4


def test_a_frame_behind_a_refused_one_may_overtake_it_unless_strict() -> None:
    results = {}
    for strict in (False, True):
        server, sleeps = FakeServer(), Sleeps()
        server.ws_policy = _refuse_once({"f003", "f012"})
        stream = server.client(sleeps).session("s1").stream(frames(20), window=2, strict_order=strict)
        acks = stream.run()
        assert sorted(a.frame_id for a in acks) == [f"f{i:03d}" for i in range(20)]
        assert sorted(server.stored) == [f"f{i:03d}" for i in range(20)] and len(server.stored) == 20
        results[strict] = (
            stream.stats.out_of_order,
            server.stored.index("f003") > server.stored.index("f004"),
        )
    # f004 was in flight behind the refused f003 and was taken: applied first, in both modes;
    # after that the strict stream keeps one frame in flight, so f012's refusal reorders nothing.
    assert results[True] == (1, True)
    assert results[False][0] == 2
