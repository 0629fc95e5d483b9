#!/usr/bin/env python3
"""The replica stack under failure (tests/docker/replicas.sh starts it with docker compose):
PostgreSQL, replica-1, replica-2, nginx on 127.0.0.1. Frames flow from several clients at once,
each streaming its own session through nginx and keeping the README's retry rule.

1. kill: the owner of the first session is `docker kill -s KILL`ed mid-stream; the sessions
   go on on the other replica (takeover once the 2 s lease expires).
2. partition: the owner of the first session is `docker network disconnect`ed with frames
   flowing. The other replica takes over its sessions; the cut-off owner's queued writes carry
   its stale fencing token and never land (every acknowledged frame once, below). While cut
   off it is probed from inside its container (docker exec curl on its loopback) with frames
   of a probe session it holds, which no client streams into: it must acknowledge none while
   cut off (it can neither renew its lease nor commit). After `docker network connect` it
   rejoins; a probe it still had queued may then be acknowledged (it claims the expired lease
   again, with a new token), and each acknowledged probe must then be stored, once.
   Takeover time: disconnect -> the first frame of that session stored by the other.
3. every session: each acknowledged frame present, in order, none twice;
   graph == `msg-server infer` of the same frames (run inside the image).
The sessions' graphs are written to --save for the `compose down`/`up` check.
"""

import argparse
import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections import Counter
from typing import Any, Collection, Optional, Union

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from msg_docker import Fixture, docker, graph, http, log, post_until_stored, same_graph

TAG = "replicas"
# A stored frame, as a client saw it: (frame_id, outcome, tries, time stored, time first sent).
Acked = tuple[str, str, int, float, float]
# What a replica serves of a session by itself: its places in order, or the error it answers.
View = Union[str, list[str]]


class Client(threading.Thread):
    """Streams `frames` into session `sid` through nginx, one frame a request, by the retry rule."""

    def __init__(
        self, base: str, sid: str, frames: list[dict[str, Any]], name: str, start_at: int = 0
    ) -> None:
        super().__init__(daemon=True)
        self.base, self.sid, self.frames, self.name = base, sid, frames, name
        self.next = start_at
        self.acked: list[Acked] = []
        self.answers: Counter[Union[int, str]] = Counter()
        self.error: Optional[str] = None
        self.hold = threading.Event()  # set: pause before the next frame
        self.held = threading.Event()
        self.lock = threading.Lock()

    def count(self, status: Optional[int], body: Any, headers: dict[str, str]) -> None:
        kind: Union[int, str] = status if status is not None else "no answer"
        if isinstance(body, dict) and body.get("error_type"):
            kind = f"{status} {body['error_type']}"
        with self.lock:
            self.answers[kind] += 1

    def run(self) -> None:
        try:
            while self.next < len(self.frames):
                if self.hold.is_set():
                    self.held.set()
                    time.sleep(0.02)
                    continue
                f = self.frames[self.next]
                sent = time.time()
                outcome, tries = post_until_stored(
                    self.base, self.sid, f, seconds=120, timeout=10, on_answer=self.count
                )
                with self.lock:
                    self.acked.append((f["frame_id"], outcome, tries, time.time(), sent))
                self.next += 1
        except Exception as e:  # reported by the main thread
            self.error = f"{self.name}: {e}"

    def sent_since(self, t: float) -> list[Acked]:
        """The frames stored whose first try was sent after t."""
        with self.lock:
            return [a for a in self.acked if a[4] >= t]


def owner(replicas: dict[str, str], sid: str) -> list[str]:
    """Which replica holds the session: asked as a forwarded request on its loopback, which
    a replica never passes on (200 there = it holds the lease)."""
    holders: list[str] = []
    for name, container in replicas.items():
        code = docker(
            "exec",
            container,
            "curl",
            "-s",
            "-o",
            "/dev/null",
            "-w",
            "%{http_code}",
            "--max-time",
            "10",
            "-H",
            "x-msg-forwarded: 1",
            f"http://127.0.0.1:8080/v1/sessions/{sid}",
            check=False,
        )
        if code == "200":
            holders.append(name)
    return holders


def local_view(container: str, sid: str) -> View:
    """What a replica serves of a session by itself (asked as a forwarded request, which it
    never passes on): its places in order, or the error type it answers."""
    out = docker(
        "exec",
        container,
        "curl",
        "-s",
        "--max-time",
        "10",
        "-w",
        "\n%{http_code}",
        "-H",
        "x-msg-forwarded: 1",
        f"http://127.0.0.1:8080/v1/sessions/{sid}/graph?format=node-link",
        check=False,
    )
    body, _, code = out.rpartition("\n")
    try:
        doc = json.loads(body)
    except ValueError:
        return f"{code or 'no answer'}"
    if code == "200":
        return [n["frame_id"] for n in doc["nodes"] if n["type"] == "place"]
    error_type: str = doc.get("error_type", code)
    return error_type


def stored_frames(postgres: str, sid: str) -> str:
    """The frame count PostgreSQL holds for a session (msg_frames rows, msg_sessions.frames)."""
    q = (
        f"SELECT (SELECT count(*) FROM msg_frames WHERE session_id = '{sid}'), "
        f"(SELECT frames FROM msg_sessions WHERE id = '{sid}')"
    )
    return docker("exec", postgres, "psql", "-U", "msg", "-d", "msg", "-Atc", q, check=False)


def wait_healthy(container: str, seconds: float = 120) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        if docker("inspect", "-f", "{{.State.Health.Status}}", container, check=False) == "healthy":
            return
        time.sleep(0.5)
    raise AssertionError(f"{container} not healthy after {seconds} s")


def wait_progress(clients: list[Client], n: int, seconds: float = 120) -> None:
    deadline = time.time() + seconds
    while any(len(c.acked) < n for c in clients):
        errors = [c.error for c in clients if c.error]
        assert not errors, errors
        assert time.time() < deadline, f"clients stuck: {[len(c.acked) for c in clients]}"
        time.sleep(0.1)


def pause(clients: list[Client], seconds: float = 60) -> None:
    """Holds every client before its next frame (the owner lookup below takes a while)."""
    for c in clients:
        c.hold.set()
    deadline = time.time() + seconds
    while not all(c.held.is_set() or not c.is_alive() for c in clients):
        assert time.time() < deadline, "clients did not pause"
        time.sleep(0.02)


def resume(clients: list[Client]) -> None:
    for c in clients:
        c.held.clear()
        c.hold.clear()


def finish(clients: list[Client], seconds: float = 400) -> None:
    for c in clients:
        c.hold.clear()
    deadline = time.time() + seconds
    for c in clients:
        c.join(max(1, deadline - time.time()))
        assert not c.is_alive(), f"{c.name} not done within {seconds} s ({len(c.acked)} frames)"
        assert c.error is None, c.error


def check_sessions(
    base: str,
    clients: list[Client],
    expected: Any,
    fx: Fixture,
    what: str,
    probes: Collection[str] = (),
) -> tuple[dict[str, Any], int]:
    """Each acknowledged frame once, in order; no probe frame; graph == infer."""
    graphs: dict[str, Any] = {}
    flips = 0
    for c in clients:
        got, places = graph(base, c.sid)
        assert len(places) == len(set(places)), f"{what}: {c.name}: a frame twice: {places}"
        stray = [p for p in places if p in probes]
        assert not stray, f"{what}: {c.name}: frames the cut-off owner was sent landed: {stray}"
        assert places == [a[0] for a in c.acked] == fx.ids, (
            f"{what}: {c.name}: places {places} vs acknowledged {c.acked}"
        )
        flips += same_graph(got, expected, fx.pp, f"{what}: {c.name}")
        graphs[c.sid] = got
    return graphs, flips


def on_network(network: str, template: str) -> str:
    """A `docker inspect -f` template with NET standing for the container's endpoint on `network`."""
    return template.replace("NET", f'(index .NetworkSettings.Networks "{network}")')


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--base", required=True, help="nginx on 127.0.0.1")
    p.add_argument("--replica-1", required=True, help="container id")
    p.add_argument("--replica-2", required=True)
    p.add_argument("--network", required=True, help="the compose network")
    p.add_argument("--postgres", required=True, help="container id")
    p.add_argument("--shared", required=True)
    p.add_argument("--image", default="msg-server")
    p.add_argument("--work", required=True)
    p.add_argument("--label", required=True)
    p.add_argument("--clients", type=int, default=3)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--save", required=True, help="JSON file: session id -> results graph")
    args = p.parse_args()
    fx = Fixture(args.shared, args.frames)
    replicas = {"replica-1": args.replica_1, "replica-2": args.replica_2}
    base = args.base
    expected = fx.infer(args.image, args.work, args.label)
    log(TAG, f"`msg-server infer` of {len(fx.ids)} frames in the image: reference graph ready")
    saved: dict[str, Any] = {}
    report: dict[str, Any] = {}

    def sessions(n: int, tag: str) -> list[Client]:
        out = []
        for i in range(n):
            status, body, _ = http("POST", f"{base}/v1/sessions", fx.settings())
            assert status == 201, (status, body)
            out.append(Client(base, body["id"], fx.frames, f"{tag}-client-{i}"))
        return out

    # 1. SIGKILL of the owner with frames flowing.
    clients = sessions(args.clients, "kill")
    for c in clients:
        c.start()
    wait_progress(clients, args.frames // 3)
    pause(clients)
    holders = owner(replicas, clients[0].sid)
    assert len(holders) == 1, f"owner of {clients[0].sid}: {holders}"
    victim = holders[0]
    owned = [c for c in clients if owner(replicas, c.sid) == [victim]]
    resume(clients)
    time.sleep(0.1)  # frames in flight
    docker("kill", "-s", "KILL", replicas[victim])
    killed_at = time.time()
    log(
        TAG,
        f"kill: {victim} (owner of {len(owned)} of {len(clients)} sessions) SIGKILLed with frames in flight",
    )
    finish(clients)
    takeovers: list[float] = []
    for c in owned:
        after = c.sent_since(killed_at)
        takeovers.append(after[0][3] - killed_at)
    for c in clients:
        assert len(owner(replicas, c.sid)) == 1, f"{c.name}: not one owner after the kill"
    graphs, flips = check_sessions(base, clients, expected, fx, "after the kill")
    saved.update(graphs)
    answers = sum((c.answers for c in clients), Counter())
    retried = sum(a[2] - 1 for c in clients for a in c.acked)
    dup = sum(1 for c in clients for a in c.acked if a[1] == "stored-before")
    report["kill"] = {
        "at_utc": time.strftime("%H:%M:%S", time.gmtime(killed_at)) + f".{int(killed_at % 1 * 1000):03d}",
        "takeover_s": [round(t, 2) for t in takeovers],
        "frames": len(clients) * args.frames,
        "retries": retried,
        "stored_before_409": dup,
        "answers": dict(answers),
        "pp_flips": flips,
    }
    log(
        TAG,
        f"ok: kill: {len(clients)} sessions x {args.frames} frames, each once and in order, graph == infer; "
        f"takeover {', '.join(f'{t:.2f}' for t in takeovers)} s after the kill; {retried} re-sends "
        f"({dup} answered 409 duplicate_frame); answers {dict(answers)}",
    )
    # The killed replica back (restart policy or by hand), healthy again.
    if docker("inspect", "-f", "{{.State.Running}}", replicas[victim]) != "true":
        docker("start", replicas[victim])
    wait_healthy(replicas[victim])

    # 2. Partition the owner of the first session from everything, frames flowing.
    clients = sessions(args.clients, "partition")
    for c in clients:
        c.start()
    wait_progress(clients, args.frames // 3)
    pause(clients)
    holders = owner(replicas, clients[0].sid)
    assert len(holders) == 1, f"owner of {clients[0].sid}: {holders}"
    cut = holders[0]
    owned = [c for c in clients if owner(replicas, c.sid) == [cut]]
    ip_before = docker("inspect", "-f", on_network(args.network, "{{NET.IPAddress}}"), replicas[cut])
    # Reconnected with the same names (the compose service name is an alias on the network;
    # a plain `docker network connect` would drop it, and the other replica could not reach
    # this one at its advertised http://replica-N:8080).
    aliases = (
        json.loads(
            docker(
                "inspect",
                "-f",
                on_network(args.network, "{{json NET.Aliases}}"),
                replicas[cut],
            )
            or "null"
        )
        or []
    )
    # The probe session: made on the owner itself, so that it holds its lease at the cut.
    made = docker(
        "exec",
        "-i",
        replicas[cut],
        "curl",
        "-s",
        "--max-time",
        "30",
        "-w",
        "\n%{http_code}",
        "-H",
        "Content-Type: application/json",
        "--data-binary",
        json.dumps(fx.settings()),
        "http://127.0.0.1:8080/v1/sessions",
    )
    made_body, _, made_code = made.rpartition("\n")
    assert made_code == "201", f"probe session on {cut}: {made}"
    probe_sid = json.loads(made_body)["id"]
    assert owner(replicas, probe_sid) == [cut], f"probe session {probe_sid}: {owner(replicas, probe_sid)}"
    resume(clients)
    time.sleep(0.1)  # frames in flight
    docker("network", "disconnect", args.network, replicas[cut])
    cut_at = time.time()
    log(
        TAG,
        f"partition: {cut} ({ip_before}, owner of {len(owned)} of {len(clients)} sessions) disconnected "
        f"from {args.network}",
    )

    # Probes: frames of the probe session sent straight to the cut-off owner, one every 1.5 s
    # while it is cut off; curl gives up after 45 s, the server may still hold them queued.
    probes: list[str] = []
    probe_answers: list[str] = []
    probe_procs: list[tuple[str, float, subprocess.Popen[str]]] = []
    # fid -> (HTTP status or "none", error type, seconds after the cut it was answered)
    probe_done: dict[str, tuple[str, str, float]] = {}
    probe_dir = os.path.join(args.work, "probes")
    os.makedirs(probe_dir, exist_ok=True)

    def probe(k: int) -> None:
        fid = f"probe-{k}"
        body = dict(fx.frames[0])
        body["frame_id"] = fid
        path = os.path.join(probe_dir, f"{fid}.json")
        with open(path, "w") as f:
            json.dump({"frames": [body]}, f)
        # The body on curl's stdin: the container's root file system is read-only.
        with open(path) as stdin:
            proc = subprocess.Popen(
                [
                    "docker",
                    "exec",
                    "-i",
                    replicas[cut],
                    "curl",
                    "-s",
                    "-o",
                    "/dev/stdout",
                    "-w",
                    "\n%{http_code}",
                    "--max-time",
                    "45",
                    "-H",
                    "Content-Type: application/json",
                    "--data-binary",
                    "@-",
                    f"http://127.0.0.1:8080/v1/sessions/{probe_sid}/frames",
                ],
                stdin=stdin,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        probes.append(fid)
        probe_procs.append((fid, time.time(), proc))

    def probe_answered(fid: str, out: str) -> None:
        lines = out.strip().rsplit("\n", 1)
        code = lines[-1] if lines else ""
        body = lines[0] if len(lines) > 1 else ""
        etype = ""
        with contextlib.suppress(ValueError):
            etype = json.loads(body).get("error_type", "")
        probe_done[fid] = (code or "none", etype, time.time() - cut_at)

    def poll_probes() -> None:
        for fid, _, proc in probe_procs:
            if fid not in probe_done and proc.poll() is not None:
                out, _ = proc.communicate()
                probe_answered(fid, out)

    # The partition lasts until the other replica has stored frames of every session the cut-off
    # one held, and at least the lease's renewal has failed a few times (10 s).
    k = 0
    took_over: dict[str, float] = {}
    deadline = time.time() + 120
    while time.time() < deadline:
        if k < 8 and time.time() >= cut_at + k * 1.5:
            probe(k)
            k += 1
        for c in owned:
            if c.sid not in took_over:
                after = c.sent_since(cut_at)
                if after:
                    took_over[c.sid] = after[0][3] - cut_at
        if len(took_over) == len(owned) and time.time() > cut_at + 12 and k >= 8:
            break
        errors = [c.error for c in clients if c.error]
        assert not errors, errors
        poll_probes()
        time.sleep(0.05)
    assert len(took_over) == len(owned), (
        f"no takeover within 120 s of the partition: {took_over}; "
        f"clients at {[len(c.acked) for c in clients]}, answers {[dict(c.answers) for c in clients]}"
    )
    poll_probes()
    cut_off_acks = [f"{fid} at +{t:.1f} s" for fid, (code, _, t) in probe_done.items() if code == "200"]
    assert not cut_off_acks, f"the cut-off owner acknowledged probes while cut off: {cut_off_acks}"
    reconnect_at = time.time()
    docker("network", "connect", *[x for a in aliases for x in ("--alias", a)], args.network, replicas[cut])
    ip_after = docker("inspect", "-f", on_network(args.network, "{{NET.IPAddress}}"), replicas[cut])
    log(
        TAG,
        f"partition: {cut} reconnected after {reconnect_at - cut_at:.1f} s "
        f"(address {ip_before} -> {ip_after})",
    )
    for fid, t0, proc in probe_procs:
        if fid in probe_done:
            continue
        try:
            out, _ = proc.communicate(timeout=max(5, 60 - (time.time() - t0)))
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        probe_answered(fid, out)
    for fid in probes:
        code, etype, t = probe_done[fid]
        probe_answers.append(f"{fid}: {code} {etype} +{t:.1f} s".replace("  ", " "))
    acked_probes = [fid for fid in probes if probe_done[fid][0] == "200"]
    # Refusals while cut off, and of a copy dropped meanwhile, are 503s with the retry rule's
    # meaning (re-send), never a 500 (a copy loaded before the session's lease was claimed
    # again once wrote under the new token and failed the next copy's frames that way).
    faults = [
        a
        for fid, a in zip(probes, probe_answers)
        if probe_done[fid][0].startswith("5") and probe_done[fid][0] != "503"
    ]
    assert not faults, f"probes answered with a server fault: {faults}"
    # Frames flow on; the old owner's queued writes of the clients' sessions must fail their
    # fence, and the rejoined owner serves again (or passes requests on).
    finish(clients)
    done_at = time.time()
    # Until the replicas agree (one serves each session, with every acknowledged frame), what
    # each serves by itself: the rejoined owner may still hold its copy from before the cut.
    views: list[tuple[float, dict[str, dict[str, View]]]] = []
    stale_until: Optional[float] = None
    deadline = time.time() + 90
    while True:
        row = {c.name: {r: local_view(replicas[r], c.sid) for r in replicas} for c in clients}
        views.append((round(time.time() - reconnect_at, 1), row))
        stale = [
            (c.name, r, v)
            for c in clients
            for r, v in row[c.name].items()
            if isinstance(v, list) and v != [a[0] for a in c.acked]
        ]
        settled = not stale and all(
            sum(isinstance(v, list) for v in row[c.name].values()) == 1 for c in clients
        )
        if stale:
            stale_until = time.time()
        if settled or time.time() > deadline:
            break
        time.sleep(0.5)
    for t, row in views[:3] + views[-1:]:
        log(
            TAG,
            f"  {t:+.1f} s after reconnect: "
            + "; ".join(
                f"{name}: "
                + ", ".join(f"{r} {len(v) if isinstance(v, list) else v}" for r, v in row[name].items())
                for name in row
            ),
        )
    if not settled:
        for c in clients:
            acked = [a[0] for a in c.acked]
            for r, v in views[-1][1][c.name].items():
                if isinstance(v, list) and v != acked:
                    log(
                        TAG,
                        f"  {c.name} ({c.sid}) on {r}: missing {[x for x in acked if x not in v]}, "
                        f"extra {[x for x in v if x not in acked]}; "
                        f"acknowledged {[(a[0], a[1], a[2]) for a in c.acked]}; answers {dict(c.answers)}; "
                        f"PostgreSQL holds {stored_frames(args.postgres, c.sid)} (rows, count)",
                    )
    stale_s = None if stale_until is None else round(stale_until - reconnect_at, 1)
    if stale_s is not None:
        log(
            TAG,
            f"WARNING: a replica served a session with fewer frames than were acknowledged until "
            f"{stale_s} s after the reconnect (clients done {done_at - reconnect_at:.1f} s after it)",
        )
    assert settled, f"the replicas did not agree within 90 s of the clients finishing: {views[-1]}"
    # Let the old owner's queued writes reach the database (they fail) before checking.
    time.sleep(2)
    graphs, flips = check_sessions(base, clients, expected, fx, "after the partition", probes=set(probes))
    _, probe_places = graph(base, probe_sid)
    assert len(probe_places) == len(set(probe_places)), f"a probe stored twice: {probe_places}"
    assert set(probe_places) <= set(probes), f"probe session holds frames never sent: {probe_places}"
    unstored = [fid for fid in acked_probes if fid not in probe_places]
    assert not unstored, f"probes acknowledged after the reconnect, not stored: {unstored} ({probe_places})"
    saved.update(graphs)
    holders = owner(replicas, clients[0].sid)
    answers = sum((c.answers for c in clients), Counter())
    retried = sum(a[2] - 1 for c in clients for a in c.acked)
    dup = sum(1 for c in clients for a in c.acked if a[1] == "stored-before")
    report["partition"] = {
        "at_utc": time.strftime("%H:%M:%S", time.gmtime(cut_at)) + f".{int(cut_at % 1 * 1000):03d}",
        "takeover_s": {c.name: round(took_over[c.sid], 2) for c in owned},
        "partition_s": round(reconnect_at - cut_at, 1),
        "frames": len(clients) * args.frames,
        "retries": retried,
        "stored_before_409": dup,
        "answers": dict(answers),
        "probes": probe_answers,
        "probes_stored": probe_places,
        "address": [ip_before, ip_after],
        "owner_after": holders,
        "stale_reads_until_s_after_reconnect": stale_s,
        "pp_flips": flips,
    }
    log(
        TAG,
        f"ok: partition: takeover {', '.join(f'{t:.2f}' for t in took_over.values())} s after the "
        f"disconnect; probes to the cut-off owner: {probe_answers}; none acknowledged while cut off, "
        f"{len(acked_probes)} after the reconnect, stored once ({len(probe_places)} stored); "
        f"{len(clients)} sessions x {args.frames} frames each once and in order, graph == infer; "
        f"{retried} re-sends ({dup} 409 duplicate_frame); answers {dict(answers)}",
    )
    with open(args.save, "w") as f:
        json.dump(saved, f)
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
