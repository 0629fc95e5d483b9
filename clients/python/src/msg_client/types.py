"""Typed views of the server's JSON (``api/openapi.json``). Each result keeps the JSON it
came from in ``raw``, so fields a newer server adds are still reachable."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Optional, Union

if TYPE_CHECKING:
    from .frames import WireFrame

Json = dict[str, Any]

GraphFormat = Literal["node-link", "results", "graphml", "pairs"]
GRAPH_FORMATS: tuple[str, ...] = ("node-link", "results", "graphml", "pairs")
BoxSource = Literal["detector", "ground_truth"]
Mode = Literal["aomsg", "direct"]
ImageFormat = Literal["png", "jpeg"]


def _opt_float(v: Any) -> Optional[float]:
    return None if v is None else float(v)


def _opt_int(v: Any) -> Optional[int]:
    return None if v is None else int(v)


def _opt_str(v: Any) -> Optional[str]:
    return None if v is None else str(v)


@dataclass
class Detection:
    """A box to send with a frame (or a localisation query), in the image's own pixels."""

    bbox: tuple[float, float, float, float]
    label: Optional[int] = None
    score: Optional[float] = None
    uniq: Optional[str] = None

    @classmethod
    def of(cls, value: DetectionLike) -> Detection:
        if isinstance(value, Detection):
            return value
        if isinstance(value, dict):
            b = value["bbox"]
            return cls(
                (float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                _opt_int(value.get("label")),
                _opt_float(value.get("score")),
                _opt_str(value.get("uniq")),
            )
        b = list(value)
        if len(b) != 4:
            raise ValueError(f"a box is [x1, y1, x2, y2], got {value!r}")
        return cls((float(b[0]), float(b[1]), float(b[2]), float(b[3])))

    def scaled(self, s: float) -> Detection:
        if s == 1.0:
            return self
        x0, y0, x1, y1 = self.bbox
        return Detection((x0 * s, y0 * s, x1 * s, y1 * s), self.label, self.score, self.uniq)

    def to_json(self) -> Json:
        out: Json = {"bbox": list(self.bbox)}
        if self.label is not None:
            out["label"] = self.label
        if self.score is not None:
            out["score"] = self.score
        if self.uniq is not None:
            out["uniq"] = self.uniq
        return out


DetectionLike = Union[Detection, dict[str, Any], "list[float]", "tuple[float, float, float, float]"]


@dataclass
class ModelBoxes:
    """Session option: boxes come from the server's GroundingDINO. Unset fields take the
    server's defaults (``/info`` ``detector``)."""

    prompt: Optional[str] = None
    box_threshold: Optional[float] = None
    text_threshold: Optional[float] = None

    def to_json(self) -> Json:
        return {
            k: v
            for k, v in (
                ("prompt", self.prompt),
                ("box_threshold", self.box_threshold),
                ("text_threshold", self.text_threshold),
            )
            if v is not None
        }


@dataclass
class DetectionOut:
    """A detection as the mapper used it (client boxes as sent, detector boxes as found)."""

    bbox: tuple[float, float, float, float]
    label: Optional[int]
    label_name: Optional[str]
    score: Optional[float]

    @classmethod
    def from_json(cls, d: Json) -> DetectionOut:
        b = d["bbox"]
        return cls(
            (float(b[0]), float(b[1]), float(b[2]), float(b[3])),
            _opt_int(d.get("label")),
            _opt_str(d.get("label_name")),
            _opt_float(d.get("score")),
        )


@dataclass
class Assignment:
    detection: int
    object_id: int
    created: bool
    similarity: Optional[float]

    @classmethod
    def from_json(cls, d: Json) -> Assignment:
        return cls(
            int(d["detection"]), int(d["object_id"]), bool(d["created"]), _opt_float(d.get("similarity"))
        )


@dataclass
class PlaceEdge:
    other_index: int
    other_frame_id: str
    similarity: float

    @classmethod
    def from_json(cls, d: Json) -> PlaceEdge:
        return cls(int(d["other_index"]), str(d["other_frame_id"]), float(d["similarity"]))


@dataclass
class FrameDelta:
    """What one frame changed in the graph (the answer to a frame, and each SSE event)."""

    seq: int
    frame_id: str
    place_index: int
    place_edges: list[PlaceEdge]
    detections: list[DetectionOut]
    assignments: list[Assignment]
    objects_created: list[int]
    objects_extended: list[int]
    queued_ms: float
    model_ms: float
    batch_frames: int
    raw: Json = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Json) -> FrameDelta:
        return cls(
            seq=int(d["seq"]),
            frame_id=str(d["frame_id"]),
            place_index=int(d["place_index"]),
            place_edges=[PlaceEdge.from_json(e) for e in d.get("place_edges", [])],
            detections=[DetectionOut.from_json(e) for e in d.get("detections", [])],
            assignments=[Assignment.from_json(e) for e in d.get("assignments", [])],
            objects_created=[int(x) for x in d.get("objects_created", [])],
            objects_extended=[int(x) for x in d.get("objects_extended", [])],
            queued_ms=float(d.get("queued_ms", 0.0)),
            model_ms=float(d.get("model_ms", 0.0)),
            batch_frames=int(d.get("batch_frames", 0)),
            raw=d,
        )


@dataclass
class Ack:
    """The outcome of one uploaded frame.

    ``delta`` is the graph change; it is None when ``already_stored``: the frame was re-sent
    after a lost answer and the server had stored it the first time (409 ``duplicate_frame``
    on a re-sent frame, confirmed against the graph). ``attempts`` counts the sends."""

    frame_id: str
    delta: Optional[FrameDelta]
    already_stored: bool = False
    attempts: int = 1
    #: The frame as it was sent (image bytes, boxes, file name).
    frame: Optional[WireFrame] = field(default=None, repr=False, compare=False)


@dataclass
class DeltaEvent:
    """One Server-Sent Event of ``/events``: its id (the delta's ``seq``) and the delta."""

    id: int
    delta: FrameDelta


@dataclass
class SessionModel:
    mode: str
    output_dim: int
    weights_digest: Optional[str]

    @classmethod
    def from_json(cls, d: Json) -> SessionModel:
        return cls(str(d["mode"]), int(d["output_dim"]), _opt_str(d.get("weights_digest")))


@dataclass
class SessionConfig:
    mode: str
    pp_threshold: float
    object_threshold: float
    box_source: str
    model_boxes: Optional[ModelBoxes]
    model: Optional[SessionModel]

    @classmethod
    def from_json(cls, d: Json) -> SessionConfig:
        mb = d.get("model_boxes")
        model = d.get("model")
        return cls(
            mode=str(d["mode"]),
            pp_threshold=float(d["pp_threshold"]),
            object_threshold=float(d["object_threshold"]),
            box_source=str(d["box_source"]),
            model_boxes=None
            if mb is None
            else ModelBoxes(str(mb["prompt"]), float(mb["box_threshold"]), float(mb["text_threshold"])),
            model=None if model is None else SessionModel.from_json(model),
        )


@dataclass
class SessionCounts:
    places: int
    place_edges: int
    objects: int
    detections: int
    pending_frames: int

    @classmethod
    def from_json(cls, d: Json) -> SessionCounts:
        return cls(
            int(d["places"]),
            int(d["place_edges"]),
            int(d["objects"]),
            int(d["detections"]),
            int(d["pending_frames"]),
        )


@dataclass
class SessionTimings:
    created_at_ms: int
    model_ms_total: float
    queued_ms_total: float
    mapper_ms_total: float
    updated_at_ms: Optional[int]

    @classmethod
    def from_json(cls, d: Json) -> SessionTimings:
        return cls(
            int(d["created_at_ms"]),
            float(d["model_ms_total"]),
            float(d["queued_ms_total"]),
            float(d["mapper_ms_total"]),
            _opt_int(d.get("updated_at_ms")),
        )


@dataclass
class SessionInfo:
    id: str
    config: SessionConfig
    counts: SessionCounts
    timings: SessionTimings
    last_event_id: Optional[int]
    raw: Json = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Json) -> SessionInfo:
        return cls(
            id=str(d["id"]),
            config=SessionConfig.from_json(d["config"]),
            counts=SessionCounts.from_json(d["counts"]),
            timings=SessionTimings.from_json(d["timings"]),
            last_event_id=_opt_int(d.get("last_event_id")),
            raw=d,
        )


@dataclass
class UnreadableSession:
    id: str
    error: str


@dataclass
class SessionList:
    sessions: list[SessionInfo]
    unreadable: list[UnreadableSession]

    @classmethod
    def from_json(cls, d: Json) -> SessionList:
        return cls(
            [SessionInfo.from_json(s) for s in d.get("sessions", [])],
            [UnreadableSession(str(u["id"]), str(u["error"])) for u in d.get("unreadable", [])],
        )


@dataclass
class Limits:
    max_batch: int
    queue_capacity: int
    max_body_bytes: int
    max_pixels: int
    max_boxes: int
    max_sessions: int
    event_buffer: int

    @classmethod
    def from_json(cls, d: Json) -> Limits:
        return cls(
            int(d["max_batch"]),
            int(d["queue_capacity"]),
            int(d["max_body_bytes"]),
            int(d["max_pixels"]),
            int(d["max_boxes"]),
            int(d["max_sessions"]),
            int(d["event_buffer"]),
        )


@dataclass
class DetectorInfo:
    status: str
    default_prompt: str
    default_box_threshold: float
    default_text_threshold: float
    reason: Optional[str]
    weights: Optional[str]

    @classmethod
    def from_json(cls, d: Json) -> DetectorInfo:
        return cls(
            str(d["status"]),
            str(d["default_prompt"]),
            float(d["default_box_threshold"]),
            float(d["default_text_threshold"]),
            _opt_str(d.get("reason")),
            _opt_str(d.get("weights")),
        )


@dataclass
class ServerInfo:
    """``GET /info``."""

    name: str
    version: str
    api_version: str
    mode: str
    default_pp_threshold: float
    default_object_threshold: float
    limits: Limits
    device: str
    detector: DetectorInfo
    raw: Json = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Json) -> ServerInfo:
        return cls(
            name=str(d["name"]),
            version=str(d["version"]),
            api_version=str(d["api_version"]),
            mode=str(d["mode"]),
            default_pp_threshold=float(d["default_pp_threshold"]),
            default_object_threshold=float(d["default_object_threshold"]),
            limits=Limits.from_json(d["limits"]),
            device=str(d["device"]),
            detector=DetectorInfo.from_json(d["detector"]),
            raw=d,
        )


@dataclass
class PlaceMatch:
    place_index: int
    frame_id: str
    similarity: float


@dataclass
class ObjectMatch:
    query: int
    above_threshold: bool
    object_id: Optional[int]
    similarity: Optional[float]


@dataclass
class Localization:
    """``POST /localize``: the most similar places (best first) and, per query box, the
    object the mapper would match it with."""

    places: list[PlaceMatch]
    objects: list[ObjectMatch]
    raw: Json = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Json) -> Localization:
        return cls(
            [
                PlaceMatch(int(p["place_index"]), str(p["frame_id"]), float(p["similarity"]))
                for p in d["places"]
            ],
            [
                ObjectMatch(
                    int(o["query"]),
                    bool(o["above_threshold"]),
                    _opt_int(o.get("object_id")),
                    _opt_float(o.get("similarity")),
                )
                for o in d["objects"]
            ],
            raw=d,
        )


@dataclass
class SubgraphPlace:
    place_index: int
    frame_id: str
    hops: int


@dataclass
class SubgraphObject:
    object_id: int
    hops: int
    frame_ids: list[str]


@dataclass
class SubgraphEdge:
    source: str
    target: str
    similarity: float


@dataclass
class Subgraph:
    """``GET /subgraph``: places and objects within ``hops`` of the seed, with the image ids
    a reconstruction tool needs."""

    seed: Json
    hops: int
    places: list[SubgraphPlace]
    objects: list[SubgraphObject]
    place_edges: list[SubgraphEdge]
    image_ids: list[str]
    raw: Json = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Json) -> Subgraph:
        return cls(
            seed=dict(d["seed"]),
            hops=int(d["hops"]),
            places=[
                SubgraphPlace(int(p["place_index"]), str(p["frame_id"]), int(p["hops"])) for p in d["places"]
            ],
            objects=[
                SubgraphObject(int(o["object_id"]), int(o["hops"]), [str(f) for f in o["frame_ids"]])
                for o in d["objects"]
            ],
            place_edges=[
                SubgraphEdge(str(e["source"]), str(e["target"]), float(e["similarity"]))
                for e in d["place_edges"]
            ],
            image_ids=[str(i) for i in d["image_ids"]],
            raw=d,
        )


@dataclass
class StreamStats:
    """Counters of one upload (``session.stream(...)`` / ``add_frames``)."""

    sent: int = 0
    applied: int = 0
    already_stored: int = 0
    skipped_stored: int = 0
    overloaded: int = 0
    retried: int = 0
    reconnects: int = 0
    out_of_order: int = 0
    failed: int = 0
