"""Python client for msg-server: sessions, uploads with the server's retry rule, the SSE
delta feed, and the scene graph as networkx."""

from .client import DEFAULT_URL, Client
from .errors import (
    ApiError,
    ConnectionLostError,
    DuplicateFrameError,
    MsgError,
    OverloadedError,
    SessionNotFoundError,
)
from .frames import Frame, WireFrame, encode_frame
from .graph import from_node_link
from .images import EncodedImage, encode_image
from .retry import RetryPolicy
from .session import Session
from .stream import EventStream, FrameStream
from .types import (
    Ack,
    Assignment,
    DeltaEvent,
    Detection,
    DetectionOut,
    FrameDelta,
    Localization,
    ModelBoxes,
    ObjectMatch,
    PlaceEdge,
    PlaceMatch,
    ServerInfo,
    SessionConfig,
    SessionCounts,
    SessionInfo,
    SessionList,
    StreamStats,
    Subgraph,
)

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_URL",
    "Ack",
    "ApiError",
    "Assignment",
    "Client",
    "ConnectionLostError",
    "DeltaEvent",
    "Detection",
    "DetectionOut",
    "DuplicateFrameError",
    "EncodedImage",
    "EventStream",
    "Frame",
    "FrameDelta",
    "FrameStream",
    "Localization",
    "ModelBoxes",
    "MsgError",
    "ObjectMatch",
    "OverloadedError",
    "PlaceEdge",
    "PlaceMatch",
    "RetryPolicy",
    "ServerInfo",
    "Session",
    "SessionConfig",
    "SessionCounts",
    "SessionInfo",
    "SessionList",
    "SessionNotFoundError",
    "StreamStats",
    "Subgraph",
    "WireFrame",
    "__version__",
    "encode_frame",
    "encode_image",
    "from_node_link",
]
