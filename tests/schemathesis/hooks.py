"""Schemathesis hooks for the contract run (tests/schemathesis/run.sh).

The document states every rule of a request that JSON Schema can state. What it cannot:
that image bytes decode as PNG or JPEG, that a box lies inside *that* image, and what the
server under test was started with (its mode, no detector). Without help every schema-valid
frame would carry random bytes and be refused (400), so positive_data_acceptance could never
pass on the upload routes and their success path would go untested. So for test cases
generated as schema-valid (positive) only, these hooks put a real image in, move boxes into
it and keep session settings to what this server runs; everything else Schemathesis
generated is sent as generated, and negative cases are not touched at all.

Also: a serializer for `application/x-ndjson` request bodies (one JSON value per line) and a
deserializer for the `/stream` reply, so its lines are checked against the document too.
"""

import base64
import json
import math
import struct
import zlib
from typing import Any, Callable, TypeVar

import schemathesis
from schemathesis.transport import register_serializer
from schemathesis.transport.requests import REQUESTS_TRANSPORT
from schemathesis.transport.serialization import Binary

# Schemathesis is installed by run.sh, not by the lint venv (.ci/python_lint.sh), so mypy sees
# its objects (cases, contexts, responses) as Any; these are the decorators' types as used here.
_F = TypeVar("_F", bound=Callable[..., Any])
_hook: Callable[[_F], _F] = schemathesis.hook
_serializer: Callable[[str], Callable[[_F], _F]] = schemathesis.serializer
_deserializer: Callable[[str], Callable[[_F], _F]] = schemathesis.deserializer

# The server under test: run.sh starts it in aomsg mode with `--detector off` and these
# limits (frames refused over them are 413/422 for reasons the schema leaves to `/info`).
SERVER_MODE = "aomsg"
MAX_BOXES = 16
WIDTH, HEIGHT = 40, 30


def _png(width: int, height: int) -> bytes:
    """An RGB PNG with a gradient, so frames differ from a blank image."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    rows = b"".join(
        b"\x00" + bytes(v for x in range(width) for v in (x * 6 % 256, y * 8 % 256, (x + y) * 3 % 256))
        for y in range(height)
    )
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


PNG = _png(WIDTH, HEIGHT)
PNG_BASE64 = base64.b64encode(PNG).decode()


def _inside(value: float, limit: float) -> float:
    return min(max(float(value), 0.0), float(limit)) if math.isfinite(value) else 0.0


def _box_inside(detection: Any) -> Any:
    """The same detection with its box moved inside the image (corners sorted)."""
    if (
        not isinstance(detection, dict)
        or not isinstance(detection.get("bbox"), list)
        or len(detection["bbox"]) != 4
    ):
        return detection
    x1, y1, x2, y2 = detection["bbox"]
    xs = sorted((_inside(x1, WIDTH), _inside(x2, WIDTH)))
    ys = sorted((_inside(y1, HEIGHT), _inside(y2, HEIGHT)))
    return {**detection, "bbox": [xs[0], ys[0], xs[1], ys[1]]}


def _frame(frame: Any) -> Any:
    """A schema-valid frame (`FrameIn`) the server can decode: a real image, boxes inside it."""
    if not isinstance(frame, dict):
        return frame
    out = {**frame, "image_base64": PNG_BASE64}
    if isinstance(out.get("detections"), list):
        out["detections"] = [_box_inside(d) for d in out["detections"][:MAX_BOXES]]
    return out


def _localize(body: dict[str, Any]) -> dict[str, Any]:
    out = {**body, "image_base64": PNG_BASE64}
    if isinstance(out.get("detections"), list):
        out["detections"] = [_box_inside(d) for d in out["detections"][:MAX_BOXES]]
    return out


def _multipart(body: dict[str, Any]) -> dict[str, Any]:
    """The form's image part gets real bytes; `detections` becomes JSON for that part."""
    out = {name: (Binary(PNG) if name != "detections" else value) for name, value in body.items()}
    if "detections" in out:
        out["detections"] = json.dumps(
            {"frame_id": [{"bbox": [1.0, 2.0, WIDTH - 1.0, HEIGHT - 2.0], "label": 3}]}
        )
    return out


def _session(body: dict[str, Any]) -> dict[str, Any]:
    """Settings this server takes: its own mode, and client boxes (it runs no detector)."""
    out = {key: value for key, value in body.items() if key != "model_boxes"}
    if out.get("mode") is not None:
        out["mode"] = SERVER_MODE
    return out


def _positive(case: Any) -> bool:
    meta = case.meta
    return meta is not None and bool(meta.generation.mode.is_positive)


@_hook
def map_case(context: Any, case: Any) -> Any:
    if not _positive(case) or not isinstance(case.body, dict):
        return case
    route = (case.operation.method.upper(), case.operation.path)
    media = (case.media_type or "").split(";")[0].strip()
    body = case.body
    if route == ("POST", "/v1/sessions"):
        body = _session(body)
    elif route == ("POST", "/v1/sessions/{id}/frames") and media == "application/json":
        if isinstance(body.get("frames"), list):
            body = {**body, "frames": [_frame(f) for f in body["frames"]]}
    elif route == ("POST", "/v1/sessions/{id}/stream"):
        body = _frame(body)
    elif route == ("POST", "/v1/sessions/{id}/localize"):
        body = _localize(body)
    # Only a changed body is assigned: Schemathesis revalidates what a hook assigns.
    if body != case.body:
        case.body = body
    return case


# Multipart bodies hold bytes, which Schemathesis cannot revalidate (a case whose body a hook
# changed would count as schema-violating), so their image goes in as the form is encoded.
_multipart_form = REQUESTS_TRANSPORT.get_first_matching_media_type("multipart/form-data")[1]


def multipart_with_image(ctx: Any, value: Any) -> Any:
    if (
        _positive(ctx.case)
        and isinstance(value, dict)
        and ctx.case.operation.path == "/v1/sessions/{id}/frames"
    ):
        value = _multipart(value)
    return _multipart_form(ctx, value)


# The built-in one returns requests' arguments (files and boundary), which the public
# `schemathesis.serializer` decorator cannot: it takes body bytes only.
register_serializer(multipart_with_image, "multipart/form-data")


@_serializer("application/x-ndjson")
def ndjson(ctx: Any, value: Any) -> bytes:
    """One generated value, one line (the server answers each line with one line)."""
    if isinstance(value, bytes):
        return value
    return (json.dumps(value) + "\n").encode()


@_deserializer("application/x-ndjson")
def ndjson_lines(ctx: Any, response: Any) -> Any:
    """The reply's single line (one line was sent); more lines come back as a list, which the
    line schema then rejects."""
    lines = [json.loads(line) for line in response.content.decode().splitlines() if line.strip()]
    if not lines:
        # No body sent (the stream may be empty): no line came back, so none to check.
        raise NotImplementedError("empty NDJSON reply")
    return lines[0] if len(lines) == 1 else lines
