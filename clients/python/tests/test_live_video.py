"""A video file made in the test from the real frames streams end to end through the CLI.

The comparison is exact because nothing in between changes a pixel or an id: the frames are
encoded with FFV1 (lossless; RGB -> GBR planes and back is a permutation), each at the
timestamp of its frame id (time base 1/1000 s, so frame 589.877 is pts 589877), the CLI
decodes them with PyAV, names each by its timestamp (%.3f: "589.877" again) and sends it as
PNG (lossless). So the server sees the same pixels under the same ids as `msg-server infer`
reading the PNG files. Both run the model one frame at a time (`--max-batch 1` / `--batch 1`:
the batch a frame runs in moves its vectors by rounding), and the detector keeps only its
surest boxes (`--box-threshold 0.9`; the fixture's random detector scores hundreds of boxes
a frame above the default 0.35, among which rounding-level near-ties then decide the object
matching) at its native size (`--detector-size 192`, the frames' short side)."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import Callable

import pytest

from msg_client import Client

from conftest import Live, Server, cli, compare_results

av = pytest.importorskip("av")
N = 24
DETECTOR = ["--detector-size", "192"]
BOX_THRESHOLD = "0.9"


def encode_video(live: Live, frames: list[str], path: Path) -> None:
    import numpy as np
    from PIL import Image

    tb = Fraction(1, 1000)
    with av.open(str(path), "w") as c:
        s = c.add_stream("ffv1", rate=2)
        first = np.asarray(Image.open(live.image(frames[0])).convert("RGB"))
        s.height, s.width = first.shape[:2]
        s.pix_fmt = "bgr0"
        s.time_base = tb
        s.codec_context.time_base = tb
        for f in frames:
            rgb = np.asarray(Image.open(live.image(f)).convert("RGB"))
            vf = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            vf.pts = round(float(f) * 1000)
            vf.time_base = tb
            for packet in s.encode(vf):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


def test_video_streams_end_to_end(live: Live, start_server: Callable[..., Server], tmp_path: Path) -> None:
    run = live.run_json()
    frames = live.frame_ids(N)
    video = tmp_path / "clip.mkv"
    encode_video(live, frames, video)

    server = start_server("--detector", str(live.detector), *DETECTOR, "--max-batch", "1")
    server.wait_detector()
    out = tmp_path / "out"
    r = cli(
        "stream", str(video), "--url", server.url, "--new", "--format", "png", "--model-boxes",
        "--box-threshold", BOX_THRESHOLD,
        "--pp-threshold", str(run["pp_threshold"]), "--object-threshold", str(run["object_threshold"]),
        "--window", "4", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    ours = json.loads((out / "results.json").read_text())
    nl = json.loads((out / "node-link.json").read_text())
    assert [n["frame_id"] for n in nl["nodes"] if n["type"] == "place"] == frames
    assert (out / "graph.graphml").read_text().startswith("<?xml")
    pairs = (out / "pairs.txt").read_text().splitlines()
    assert len(pairs) == sum(1 for link in nl["links"] if link["type"] == "place-place")
    assert all(a in frames and b in frames for a, b in (p.split() for p in pairs))  # no files: ids

    # The same frames, as PNG files, through `msg-server infer` with the same detector.
    ds = live.subset_dataset(tmp_path / "dataset", frames, boxes=False)
    ref = live.infer(
        ds, tmp_path / "infer", "--detector", str(live.detector), *DETECTOR, "--box-threshold", BOX_THRESHOLD,
        "--batch", "1",
        "--pp-threshold", str(run["pp_threshold"]), "--object-threshold", str(run["object_threshold"]),
    )  # fmt: skip
    session_id = r.stderr.split("session ", 1)[1].split()[0]
    full = Client(server.url).session(session_id).export("results", pp_sim=True)
    assert isinstance(full, dict)
    compare_results(full, ref, run["pp_threshold"])
    assert sum(len(v) for v in ref["detections"].values()) > 0, "the detector found boxes"
    assert ours["detections"] == full["detections"]
