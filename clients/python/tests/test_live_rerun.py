"""`msg-client stream --rerun FILE.rrd` writes the frames, their boxes and the graph; read
back with rerun's own reader."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import pytest

from conftest import Live, Server, cli, link_frames

rr = pytest.importorskip("rerun")
N = 8


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Rows per entity path, each a {column: value} dict."""
    out: dict[str, list[dict[str, Any]]] = {}
    try:
        from rerun.chunk import RrdReader
    except ImportError:  # rerun-sdk before the chunk API: the dataframe API
        recording = rr.dataframe.load_recording(str(path))
        for entity in ("/frame/image", "/frame/image/boxes", "/graph"):
            table = recording.view(index="frame", contents=entity).select().read_all()
            out[entity] = table.to_pylist()
        return out
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        # Component columns only (the log_time column holds nanosecond timestamps that
        # pyarrow cannot turn into datetimes without pandas).
        names = [n for n in batch.schema.names if ":" in n]
        cols = {n: batch.column(n).to_pylist() for n in names}
        rows = [{n: cols[n][i] for n in names} for i in range(batch.num_rows)]
        out.setdefault(chunk.entity_path, []).extend(rows)
    return out


def column(rows: list[dict[str, Any]], suffix: str) -> list[Any]:
    vals = []
    for r in rows:
        for k, v in r.items():
            if k.endswith(suffix) and v is not None:
                vals.append(v)
    return vals


def test_rerun_file_holds_frames_boxes_and_graph(
    live: Live, start_server: Callable[..., Server], tmp_path: Path
) -> None:
    frames = live.frame_ids(N)
    folder = link_frames(live, tmp_path / "images", frames)
    server = start_server("--detector", str(live.detector), "--detector-size", "192")
    server.wait_detector()
    rrd = tmp_path / "view.rrd"
    out = tmp_path / "out"
    r = cli(
        "stream", str(folder), "--url", server.url, "--model-boxes", "--box-threshold", "0.9",
        "--rerun", str(rrd), "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    nl = json.loads((out / "node-link.json").read_text())
    places = [n for n in nl["nodes"] if n["type"] == "place"]
    objects = [n for n in nl["nodes"] if n["type"] == "object"]
    links = nl["links"]
    assert objects, "the detector found objects"

    data = read_rrd(rrd)
    images = data["/frame/image"]
    assert len(column(images, "EncodedImage:blob")) == N
    boxes = data["/frame/image/boxes"]
    labels = [label for row in column(boxes, "Boxes2D:labels") for label in row]
    detections = sum(1 for link in links if link["type"] == "place-object")
    assert len(labels) == detections
    assert all("#" in label for label in labels), labels
    graph = data["/graph"]
    node_ids = column(graph, "GraphNodes:node_ids")[-1]
    assert sorted(node_ids) == sorted(n["id"] for n in nl["nodes"])
    edges = column(graph, "GraphEdges:edges")[-1]
    assert len(edges) == len(links)
    assert len(places) == N
