#!/usr/bin/env python3
"""Sessions of a running msg-server container survive the container (tests/docker/run.sh):

1. `docker restart` (SIGTERM, then start): the session comes back from the sessions volume
   with the same graph;
2. `docker kill -s KILL` with a frame in flight, at random moments of its request, then
   `docker start`: every acknowledged frame is there, in order, none twice; the frame in flight
   is re-sent by the README's rule (200 = applied now, 409 duplicate_frame = it had been stored);
3. the final graph equals `msg-server infer` of the same frames, run inside the image.

Every wait is bounded; the container is started and stopped only through docker.
"""

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import time
from typing import Any, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from msg_docker import Fixture, docker, graph, http, log, post_until_stored, same_graph, wait_ready

TAG = "durability"


def half_upload_then_kill(base: str, sid: str, frame: dict[str, Any], name: str) -> Optional[int]:
    """POSTs the frame with only half of its body sent, SIGKILLs the container, and returns
    the status that came back (None: the connection died unanswered)."""
    host, port = base.split("//")[1].split(":")
    body = json.dumps({"frames": [frame]}).encode()
    s = socket.create_connection((host, int(port)), timeout=30)
    try:
        s.sendall(
            (
                f"POST /v1/sessions/{sid}/frames HTTP/1.1\r\nHost: {host}\r\n"
                "Content-Type: application/json\r\n"
                f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
            ).encode()
            + body[: len(body) // 2]
        )
        time.sleep(0.2)
        docker("kill", "-s", "KILL", name)
        try:
            answer = s.recv(4096)
        except OSError:
            return None
        if not answer:
            return None
        return int(answer.split(b" ", 2)[1])
    finally:
        s.close()


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--base", required=True, help="the container's published URL")
    p.add_argument("--container", required=True)
    p.add_argument("--shared", required=True)
    p.add_argument("--image", default="msg-server")
    p.add_argument("--work", required=True)
    p.add_argument("--label", required=True, help="label for the infer container")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--kills", type=int, default=4)
    p.add_argument("--seed", type=int, default=int(time.time()))
    args = p.parse_args()
    rng = random.Random(args.seed)
    fx = Fixture(args.shared, args.frames)
    log(TAG, f"seed {args.seed}: {args.frames} frames, {args.kills} kills")
    base, name = args.base, args.container

    status, body, _ = http("POST", f"{base}/v1/sessions", fx.settings())
    assert status == 201, (status, body)
    sid = body["id"]
    acked: list[str] = []
    started = time.time()
    first = args.frames // 3
    for f in fx.frames[:first]:
        outcome, _ = post_until_stored(base, sid, f)
        assert outcome == "acked", (f["frame_id"], outcome)
        acked.append(f["frame_id"])
    per_frame = (time.time() - started) / first

    # 1. docker restart: graceful stop, start, the same graph from the volume.
    before, places = graph(base, sid)
    assert places == acked, (places, acked)
    t = time.time()
    docker("restart", "-t", "30", name)
    wait_ready(base, what=name)
    after, places = graph(base, sid)
    assert places == acked and after == before, "the session after docker restart differs"
    log(
        TAG,
        f"ok: docker restart ({time.time() - t:.1f} s to ready): session {sid} back with "
        f"{len(places)} frames, graph unchanged",
    )

    # 2. SIGKILLs with a frame in flight. The first kill lands while the frame's body is half
    #    uploaded (certainly in flight, not stored); the others race a frame sent a random
    #    moment after `docker kill` starts, so the SIGKILL lands before, during or after its
    #    model run and commit.
    t = time.time()
    docker("inspect", "-f", "{{.State.Pid}}", name)
    cli_s = time.time() - t  # about how long `docker kill` takes to land
    rest = list(range(first, args.frames))
    kill_at = sorted(rng.sample(rest[:-1], min(args.kills, len(rest) - 1)))
    outcomes: list[str] = []
    for i in rest:
        f = fx.frames[i]
        if i not in kill_at:
            outcome, tries = post_until_stored(base, sid, f)
            assert outcome == "acked" and tries == 1, (f["frame_id"], outcome, tries)
            acked.append(f["frame_id"])
            continue
        first_status: Optional[int]
        if i == kill_at[0]:
            mode = "half uploaded"
            delay = 0.0
            first_status = half_upload_then_kill(base, sid, f, name)
        else:
            mode = "racing"
            delay = rng.uniform(0, cli_s * 2 + per_frame)
            killer = subprocess.Popen(
                ["docker", "kill", "-s", "KILL", name], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
            )
            time.sleep(delay)
            try:
                first_status, _, _ = http(
                    "POST", f"{base}/v1/sessions/{sid}/frames", {"frames": [f]}, timeout=30
                )
            except OSError:
                first_status = None
            assert killer.stderr is not None  # stderr=PIPE
            assert killer.wait(60) == 0, killer.stderr.read()
        for _ in range(100):  # the container has stopped
            if docker("inspect", "-f", "{{.State.Running}}", name) == "false":
                break
            time.sleep(0.1)
        if first_status == 200:
            acked.append(f["frame_id"])
        t = time.time()
        docker("start", name)
        wait_ready(base, what=name)
        restart_s = time.time() - t
        _, present = graph(base, sid)
        assert len(present) == len(set(present)), f"a frame twice: {present}"
        missing = [x for x in acked if x not in present]
        assert not missing, f"acknowledged frames lost by the kill: {missing}"
        assert present in (acked, [*acked, f["frame_id"]]), f"order: {present} vs acknowledged {acked}"
        if mode == "half uploaded":
            assert first_status is None and present == acked, "a half-uploaded frame was answered or stored"
        if first_status == 200:
            outcomes.append(
                f"frame {i} ({mode}, sent {delay * 1e3:.0f} ms after the kill started): acknowledged "
                f"before the kill landed; ready again in {restart_s:.1f} s"
            )
            continue
        outcome, tries = post_until_stored(base, sid, f)
        assert outcome == ("stored-before" if f["frame_id"] in present else "acked"), (outcome, present)
        acked.append(f["frame_id"])
        sent = "" if mode != "racing" else f", sent {delay * 1e3:.0f} ms after the kill started"
        stored = "stored" if f["frame_id"] in present else "not stored"
        resent = "409 duplicate_frame" if outcome == "stored-before" else "200"
        outcomes.append(
            f"frame {i} ({mode}{sent}): unanswered ({first_status or 'connection closed'}), {stored}; "
            f"re-sent -> {resent}; ready again in {restart_s:.1f} s"
        )
    for o in outcomes:
        log(TAG, o)

    # 3. The final graph is infer's.
    got, places = graph(base, sid)
    assert places == fx.ids, f"places {places} vs frames {fx.ids}"
    expected = fx.infer(args.image, args.work, args.label)
    flips = same_graph(got, expected, fx.pp, "after restart and kills")
    log(
        TAG,
        f"ok: {len(outcomes)} SIGKILLs, {len(places)} frames, each once and in order; graph equal to "
        f"`msg-server infer` in the image ({flips} p-p entries at the threshold)",
    )
    print(f"durability: {len(outcomes) + 1} passed, 0 failed")


if __name__ == "__main__":
    main()
