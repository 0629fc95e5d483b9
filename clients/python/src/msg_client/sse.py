"""A minimal Server-Sent Events parser (the subset the server writes: ``event``, ``id``,
``data`` fields and ``:`` keep-alive comments)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Optional


@dataclass
class SseMessage:
    event: str
    data: str
    id: Optional[str]


def parse_sse(lines: Iterable[str]) -> Iterator[SseMessage]:
    """Messages from the lines of an event stream (line endings already stripped)."""
    event = ""
    data: list[str] = []
    last_id: Optional[str] = None
    for raw in lines:
        line = raw.rstrip("\r\n")
        if line == "":
            if data:
                yield SseMessage(event or "message", "\n".join(data), last_id)
            event, data = "", []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
        elif name == "id" and "\x00" not in value:
            last_id = value
        # `retry` and unknown fields are ignored.
    if data:
        yield SseMessage(event or "message", "\n".join(data), last_id)
