"""Sources, CLI helpers and exports that need no server."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import pytest

from msg_client.cli import _resume_command
from msg_client.frames import Frame, as_frame, encode_frame
from msg_client.graph import from_node_link, pairs_lines, place_frame_ids
from msg_client.sources import FolderSource, open_source

from fakes import PNG_1x1

NODE_LINK = {
    "directed": False,
    "multigraph": False,
    "graph": {},
    "nodes": [
        {"id": "place:0", "type": "place", "index": 0, "frame_id": "a"},
        {"id": "place:1", "type": "place", "index": 1, "frame_id": "b"},
        {
            "id": "object:0",
            "type": "object",
            "object_id": 0,
            "label": 4,
            "uniq": "chair:1",
            "appearances": [],
        },
    ],
    "links": [
        {"source": "place:0", "target": "place:1", "type": "place-place", "similarity": 0.9},
        {"source": "place:1", "target": "object:0", "type": "place-object", "bbox": [0, 0, 1, 1], "label": 4},
    ],
}


def test_node_link_to_networkx_and_pairs() -> None:
    g = from_node_link(NODE_LINK)
    assert g.number_of_nodes() == 3 and g.number_of_edges() == 2
    assert g.nodes["place:1"]["frame_id"] == "b"
    assert g.edges["place:0", "place:1"]["similarity"] == 0.9
    assert place_frame_ids(NODE_LINK) == ["a", "b"]
    assert pairs_lines(NODE_LINK, {}) == ["a b"]
    assert pairs_lines(NODE_LINK, {"a": "img a.png", "b": "b.png"}) == ["img%20a.png b.png"]


def test_folder_source_sorts_by_name_and_ids_are_stems(tmp_path: Path) -> None:
    for name in ["b.png", "a.jpg", "c.txt", "10.png"]:
        (tmp_path / name).write_bytes(PNG_1x1)
    src = open_source(str(tmp_path))
    assert isinstance(src, FolderSource) and src.total == 3
    assert [(f.frame_id, f.file_name) for f in src] == [("10", "10.png"), ("a", "a.jpg"), ("b", "b.png")]
    (tmp_path / "a.png").write_bytes(PNG_1x1)
    with pytest.raises(ValueError, match="both be frame 'a'"):
        FolderSource(tmp_path)


def test_video_source_ids_are_timestamps_and_fps_subsamples(tmp_path: Path) -> None:
    av = pytest.importorskip("av")
    import numpy as np

    path = tmp_path / "v.mkv"
    tb = Fraction(1, 1000)
    with av.open(str(path), "w") as c:
        s = c.add_stream("ffv1", rate=10)
        s.width, s.height, s.pix_fmt = 8, 6, "bgr0"
        s.time_base = tb
        s.codec_context.time_base = tb
        for i in range(10):  # 10 frames at 10 fps from t = 2.5 s
            vf = av.VideoFrame.from_ndarray(np.full((6, 8, 3), i * 20, np.uint8), format="rgb24")
            vf.pts = 2500 + 100 * i
            vf.time_base = tb
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    ids = [f.frame_id for f in open_source(str(path))]
    assert ids == [f"{2.5 + 0.1 * i:.3f}" for i in range(10)]
    assert [f.frame_id for f in open_source(str(path), fps=4)] == ["2.500", "2.800", "3.100", "3.400"]
    first = next(iter(open_source(str(path))))
    assert first.image.shape == (6, 8, 3)  # type: ignore[union-attr]


def test_bad_sources() -> None:
    with pytest.raises(SystemExit, match="no such folder"):
        open_source("/nonexistent/thing")
    with pytest.raises(SystemExit, match="camera:N"):
        open_source("camera:x")


def test_resume_command_swaps_new_for_session() -> None:
    argv = ["stream", "dir with space", "--new", "--url", "http://h:1", "--window", "2"]
    assert (
        _resume_command(argv, "abc")
        == "msg-client stream 'dir with space' --url http://h:1 --window 2 --session abc"
    )
    assert _resume_command(["stream", "d", "--session", "old"], "old") == "msg-client stream d --session old"


def test_frames_from_paths_tuples_and_boxes_scaled_with_the_image(tmp_path: Path) -> None:
    import numpy as np

    p = tmp_path / "x.png"
    p.write_bytes(PNG_1x1)
    f = as_frame(p)
    assert (f.frame_id, f.file_name) == ("x", "x.png")
    w = encode_frame(("id1", np.zeros((100, 200, 3), np.uint8), [[10, 20, 30, 40]]), max_side=100)
    assert w.detections is not None and w.detections[0].bbox == (5.0, 10.0, 15.0, 20.0)
    j = w.to_json()
    assert j["frame_id"] == "id1" and j["detections"] == [{"bbox": [5.0, 10.0, 15.0, 20.0]}]
    assert encode_frame(Frame("z", PNG_1x1)).to_json().get("detections") is None
    with pytest.raises(TypeError):
        as_frame(42)  # type: ignore[arg-type]
