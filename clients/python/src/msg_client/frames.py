"""A frame to upload: id, image, optional boxes; and its wire form."""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

from .images import EncodedImage, ImageLike, encode_image
from .types import Detection, DetectionLike, Json


@dataclass
class Frame:
    """One frame: ``frame_id`` (unique in the session: 1-256 bytes, printable, no white
    space), the image (path, bytes, PIL image or numpy array) and, for sessions whose boxes
    come from the client, its detections in the image's pixels."""

    frame_id: str
    image: ImageLike
    detections: Optional[Sequence[DetectionLike]] = None
    #: Where the image came from, when a file (used to name images in ``pairs`` exports).
    file_name: Optional[str] = field(default=None, compare=False)


FrameLike = Union[Frame, str, "os.PathLike[str]", "tuple[str, ImageLike]", "tuple[str, ImageLike, Any]"]


def as_frame(value: FrameLike) -> Frame:
    """A :class:`Frame` from a Frame, a path (frame id: the file stem), or a tuple
    ``(frame_id, image)`` / ``(frame_id, image, detections)``."""
    if isinstance(value, Frame):
        return value
    if isinstance(value, (str, os.PathLike)):
        p = Path(value)
        return Frame(p.stem, p, None, p.name)
    if isinstance(value, tuple) and len(value) in (2, 3):
        dets = value[2] if len(value) == 3 else None
        return Frame(str(value[0]), value[1], dets)
    raise TypeError(f"not a frame: {value!r} (a Frame, a path, or (frame_id, image[, detections]))")


@dataclass
class WireFrame:
    """A frame encoded for the wire, kept until the server has answered it."""

    frame_id: str
    image: EncodedImage
    detections: Optional[list[Detection]]
    file_name: Optional[str] = None

    def to_json(self) -> Json:
        out: Json = {
            "frame_id": self.frame_id,
            "image_base64": base64.b64encode(self.image.data).decode("ascii"),
        }
        if self.detections:
            out["detections"] = [d.to_json() for d in self.detections]
        return out

    def to_line(self) -> str:
        return json.dumps(self.to_json(), separators=(",", ":"))


def encode_frame(
    frame: FrameLike,
    *,
    image_format: Optional[str] = None,
    quality: int = 90,
    max_side: Optional[int] = None,
) -> WireFrame:
    f = as_frame(frame)
    img = encode_image(f.image, format=image_format, quality=quality, max_side=max_side)
    dets = None
    if f.detections is not None:
        dets = [Detection.of(d).scaled(img.scale) for d in f.detections]
    name = f.file_name
    if name is None and isinstance(f.image, (str, os.PathLike)):
        name = Path(f.image).name
    return WireFrame(f.frame_id, img, dets, name)
