"""Live view of a session in rerun (``pip install 'msg-client[rerun]'``).

Logged, on the timeline ``frame`` (the place index):

* ``frame/image``: each frame as sent (encoded PNG/JPEG, not decoded here);
* ``frame/image/boxes``: its detections (``Boxes2D``, XYXY), labelled with the class and the
  object id the mapper gave them (``class_ids`` = object ids, so one object keeps one colour);
* ``graph``: the scene graph as ``GraphNodes`` (``place:<i>`` labelled with the frame id,
  ``object:<id>`` labelled with the object's class) and ``GraphEdges`` (undirected:
  place-place edges and place-object links), the whole graph again at each update (rerun
  shows the latest), at most every ``graph_interval`` seconds, and less often when logging it
  takes long (never more than ~5 % of the time: a dense graph of 50,000 edges costs tens of
  milliseconds and a megabyte per update), and once at the end.
"""

from __future__ import annotations

import time
from typing import Any, Optional

from .types import Ack, FrameDelta

#: The published ARKitScenes class list (a client box's ``label`` indexes it).
ARKIT_CLASSES = (
    "background",
    "bathtub",
    "bed",
    "cabinet",
    "chair",
    "dishwasher",
    "fireplace",
    "oven",
    "refrigerator",
    "shelf",
    "sink",
    "sofa",
    "stool",
    "stove",
    "table",
    "toilet",
    "tv_monitor",
    "washer",
    "unknown",
)

PLACE_COLOR = (70, 130, 220)
OBJECT_COLOR = (235, 140, 40)


def _class_name(label: Optional[int], label_name: Optional[str]) -> str:
    if label_name:
        return label_name
    if label is not None and 0 <= label < len(ARKIT_CLASSES):
        return ARKIT_CLASSES[label]
    return "object" if label is None else f"class {label}"


class RerunView:
    """Logs acks (or deltas) of one session to rerun: to a viewer it spawns (``path``
    None) or into an ``.rrd`` file."""

    def __init__(
        self,
        session_id: str,
        path: Optional[str] = None,
        *,
        graph_interval: float = 0.5,
        spawn: bool = True,
    ) -> None:
        try:
            import rerun as rr
        except ImportError as e:  # pragma: no cover - depends on the extra
            raise SystemExit("--rerun needs rerun-sdk: pip install 'msg-client[rerun]'") from e
        self.rr: Any = rr
        self.rec: Any = rr.RecordingStream("msg-client", recording_id=session_id)
        if path:
            self.rec.save(path)
        elif spawn:
            self.rec.spawn()
        self.graph_interval = graph_interval
        self._last_graph = 0.0
        self._graph_cost = 0.0
        self._dirty = False
        self.places: list[str] = []  # frame id per place index
        self.place_edges: set[tuple[int, int]] = set()
        self.object_labels: dict[int, str] = {}
        self.object_links: set[tuple[int, int]] = set()
        self._last_index = 0

    def _time(self, index: int) -> None:
        rec = self.rec
        if hasattr(rec, "set_time"):
            rec.set_time("frame", sequence=index)
        else:  # rerun-sdk < 0.23
            rec.set_time_sequence("frame", index)

    def log_ack(self, ack: Ack) -> None:
        """An uploaded frame's answer (with the image it was sent with)."""
        if ack.delta is None:
            return
        image = ack.frame.image if ack.frame is not None else None
        self.log_delta(ack.delta, image.data if image else None, image.media_type if image else None)

    def log_delta(
        self, delta: FrameDelta, image: Optional[bytes] = None, media_type: Optional[str] = None
    ) -> None:
        rr = self.rr
        i = delta.place_index
        self._last_index = i
        self._time(i)
        if image is not None:
            self.rec.log("frame/image", rr.EncodedImage(contents=image, media_type=media_type))
        obj_of = {a.detection: a.object_id for a in delta.assignments}
        boxes, labels, ids = [], [], []
        for k, d in enumerate(delta.detections):
            oid = obj_of.get(k)
            name = _class_name(d.label, d.label_name)
            boxes.append(list(d.bbox))
            labels.append(f"{name} #{oid}" if oid is not None else name)
            ids.append(oid if oid is not None else 0)
            if oid is not None:
                self.object_labels.setdefault(oid, name)
                self.object_links.add((i, oid))
        if boxes:
            self.rec.log(
                "frame/image/boxes",
                rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=labels, class_ids=ids),
            )
        else:
            self.rec.log("frame/image/boxes", rr.Clear(recursive=False))
        while len(self.places) <= i:
            self.places.append("")
        self.places[i] = delta.frame_id
        for e in delta.place_edges:
            self.place_edges.add((min(e.other_index, i), max(e.other_index, i)))
        self._dirty = True
        if time.monotonic() - self._last_graph >= max(self.graph_interval, 20.0 * self._graph_cost):
            self.log_graph()

    def log_graph(self) -> None:
        """The whole graph as it stands, at the current frame."""
        rr = self.rr
        started = time.monotonic()
        self._dirty = False
        ids = [f"place:{i}" for i in range(len(self.places))]
        labels = list(self.places)
        colors = [PLACE_COLOR] * len(ids)
        for oid in sorted(self.object_labels):
            ids.append(f"object:{oid}")
            labels.append(f"{self.object_labels[oid]} #{oid}")
            colors.append(OBJECT_COLOR)
        edges = [(f"place:{a}", f"place:{b}") for a, b in sorted(self.place_edges)]
        edges += [(f"place:{p}", f"object:{o}") for p, o in sorted(self.object_links)]
        self.rec.log(
            "graph",
            rr.GraphNodes(node_ids=ids, labels=labels, colors=colors),
            rr.GraphEdges(edges=edges, graph_type="undirected"),
        )
        self._last_graph = time.monotonic()
        self._graph_cost = self._last_graph - started

    def close(self) -> None:
        """Logs the final graph and flushes (the ``.rrd`` is complete after this)."""
        if self._dirty:
            self._time(self._last_index)
            self.log_graph()
        self.rec.flush()
        if hasattr(self.rec, "disconnect"):
            self.rec.disconnect()
