"""Uploads that survive the server: killed and restarted mid-stream, the library's stream
goes on by itself; the CLI stopped with Ctrl-C resumes with --session. No frame is lost or
doubled, and the graph is the uninterrupted one."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from msg_client import Client, Frame, RetryPolicy

from conftest import VIDEO, Live, Server, compare_results, link_frames

N = 48
N_CLI = 100
# The interrupted CLI run takes SIGINT as a terminal's Ctrl-C gives it, and reads its folder
# at most 20 frames a second, so it is still streaming when the signal comes however fast the
# machine. SIGINT's default is restored first: a non-interactive shell starts background jobs
# with SIGINT ignored, children inherit that, and Python then never raises KeyboardInterrupt
# (a CI run started in the background streamed all 100 frames and exited 0). Only the signal
# disposition and the source's pace are set here; the CLI, its stream and its Ctrl-C
# handling are the real ones.
PACED_CLI = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from msg_client import sources
from msg_client.cli import main

unpaced = sources.FolderSource.__iter__

def paced(self):
    for frame in unpaced(self):
        time.sleep(0.05)
        yield frame

sources.FolderSource.__iter__ = paced
sys.argv[0] = "msg-client"
raise SystemExit(main())
"""


def test_stream_survives_a_server_restart(
    live: Live,
    start_server: Callable[..., Server],
    infer_gt: Callable[[int], dict[str, Any]],
) -> None:
    run = live.run_json()
    server = start_server("--snapshot-every", "8")
    client = Client(server.url, retry=RetryPolicy(max_elapsed=120.0, max_delay=1.0))
    session = client.create_session(
        box_source="ground_truth", pp_threshold=run["pp_threshold"], object_threshold=run["object_threshold"]
    )
    dets = live.gt_detections()
    frames = [Frame(f, live.image(f), dets[f]) for f in live.frame_ids(N)]

    restarted = threading.Event()

    def restart() -> None:
        time.sleep(0.5)
        server.start()
        restarted.set()

    stream = session.stream(frames, window=6)
    acks = []
    for ack in stream:
        acks.append(ack)
        if len(acks) == N // 3:
            server.kill()  # mid-stream: frames are in flight
            threading.Thread(target=restart, daemon=True).start()
    assert restarted.is_set()
    assert stream.stats.reconnects >= 1
    ids = [a.frame_id for a in acks]
    assert sorted(ids) == live.frame_ids(N) and len(set(ids)) == N, "every frame acknowledged once"
    assert session.frame_ids() == live.frame_ids(N), "stored once each, in order"
    ours = session.export("results", pp_sim=True)
    assert isinstance(ours, dict)
    compare_results(ours, infer_gt(N), run["pp_threshold"])


def test_cli_interrupted_resumes_with_session(
    live: Live, start_server: Callable[..., Server], tmp_path: Path
) -> None:
    run = live.run_json()
    frames = live.frame_ids(N_CLI)
    folder = link_frames(live, tmp_path / "images", frames)
    server = start_server()
    client = Client(server.url)
    args = [
        "stream", str(folder), "--url", server.url, "--pp-threshold", str(run["pp_threshold"]),
        "--object-threshold", str(run["object_threshold"]), "--window", "2", "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-c", PACED_CLI, *args], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 120
    while True:
        listing = client.list_sessions().sessions
        if listing and listing[0].counts.places >= 6:
            break
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "resume with" in err
    cmd = re.search(r"resume with:\n\s+(.+)", err)
    assert cmd is not None
    sid = listing[0].id
    assert f"--session {sid}" in cmd.group(1)
    stored_before = Client(server.url).session(sid).frame_ids()
    assert 6 <= len(stored_before) < N_CLI

    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "msg_client", *args, "--session", sid, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert f"{len(stored_before)} frames already stored are skipped" in r.stderr
    session = client.session(sid)
    stems = [f"{VIDEO}_{f}" for f in frames]
    assert session.frame_ids() == stems, "no frame lost or doubled, in order"

    # Places only (no boxes): the p-p graph equals infer's on the same frames.
    ds = live.subset_dataset(tmp_path / "dataset", frames, boxes=False)
    ref = live.infer(
        ds, tmp_path / "infer", "--pp-threshold", str(run["pp_threshold"]),
        "--object-threshold", str(run["object_threshold"]),
    )  # fmt: skip
    ours = session.export("results", pp_sim=True)
    assert isinstance(ours, dict)
    compare_results(ours, ref, run["pp_threshold"], rename=lambda k: k.removeprefix(f"{VIDEO}_"))
    # The pairs file names the image files.
    pairs = (out / "pairs.txt").read_text().splitlines()
    names = {p.name for p in folder.iterdir()}
    assert pairs and all(a in names and b in names for a, b in (p.split() for p in pairs))
