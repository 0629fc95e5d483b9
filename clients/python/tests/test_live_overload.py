"""A server with a queue of one frame and batches of one refuses most pipelined frames
(429 / `overloaded`); the client waits, re-sends, and loses or doubles nothing."""

from __future__ import annotations

import threading
from typing import Any, Callable

from msg_client import Ack, Client, Frame, RetryPolicy, StreamStats

from conftest import Live, Server

N = 20


def test_tiny_queue_makes_the_client_wait_and_retry(live: Live, start_server: Callable[..., Server]) -> None:
    server = start_server("--queue-capacity", "1", "--max-batch", "1")
    client = Client(server.url, retry=RetryPolicy(max_elapsed=120.0, base_delay=0.02, max_delay=0.5))
    assert client.info().limits.queue_capacity == 1
    dets = live.gt_detections()
    frames = [Frame(f, live.image(f), dets[f]) for f in live.frame_ids(N)]
    sessions = [client.create_session(box_source="ground_truth") for _ in range(3)]
    results: dict[int, Any] = {}

    def ws_upload(i: int) -> None:
        stream = sessions[i].stream(frames, window=4)
        results[i] = (stream.run(), stream.stats)

    def http_upload(i: int) -> None:
        stats = StreamStats()
        acks = sessions[i].add_frames(frames, batch_size=1, stats=stats)
        results[i] = (acks, stats)

    threads = [
        threading.Thread(target=ws_upload, args=(0,)),
        threading.Thread(target=ws_upload, args=(1,)),
        threading.Thread(target=http_upload, args=(2,)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert len(results) == 3, "an upload failed"
    refused = 0
    for i, (acks, stats) in results.items():
        acks_: list[Ack] = acks
        ids = [a.frame_id for a in acks_]
        assert sorted(ids) == sorted(live.frame_ids(N)) and len(ids) == N, f"session {i}: {ids}"
        stored = sessions[i].frame_ids()
        assert sorted(stored) == sorted(live.frame_ids(N)) and len(stored) == N, (
            f"session {i} stored {stored}"
        )
        assert stats.failed == 0
        refused += stats.overloaded
        if i == 2:  # sequential requests keep the order
            assert stored == live.frame_ids(N)
    assert refused > 0, "the tiny queue refused nothing: the test did not test back-pressure"
