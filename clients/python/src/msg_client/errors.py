"""Exceptions. Every error the server answers becomes an :class:`ApiError` (or one of its
subclasses) carrying the server's ``status`` and ``error_type``; a connection that could
not be (re-)established within the retry budget is a :class:`ConnectionLostError`."""

from __future__ import annotations

from typing import Any, Optional

# error_type -> the status the server answers it with, for errors that arrive in-band (an
# NDJSON / WebSocket error line carries no HTTP status).
STATUS_OF_ERROR_TYPE = {
    "malformed_json": 400,
    "invalid_request": 400,
    "malformed_multipart": 400,
    "invalid_image": 400,
    "unauthorized": 401,
    "session_not_found": 404,
    "not_found": 404,
    "viewer_tokens_disabled": 404,
    "method_not_allowed": 405,
    "request_timeout": 408,
    "duplicate_frame": 409,
    "model_mismatch": 409,
    "payload_too_large": 413,
    "image_too_large": 413,
    "too_many_frames": 413,
    "unsupported_media_type": 415,
    "invalid_detections": 422,
    "too_many_boxes": 422,
    "mode_mismatch": 422,
    "invalid_config": 422,
    "detector_unavailable": 422,
    "overloaded": 429,
    "session_limit": 429,
    "internal": 500,
    "store_error": 500,
    "store_unavailable": 503,
    "session_owned_elsewhere": 503,
    "session_moved": 503,
    "not_ready": 503,
}


class MsgError(Exception):
    """Base class of every error this package raises."""


class ApiError(MsgError):
    """The server refused a request: ``{"error": message, "error_type": kind}`` with a status.

    ``status`` is the HTTP status (for an in-band stream error, the status the server gives
    that ``error_type`` on its other routes); ``retry_after`` the ``Retry-After`` seconds
    when the server sent one; ``frame_id`` the frame a stream error line was about.
    """

    def __init__(
        self,
        status: Optional[int],
        error_type: str,
        message: str,
        *,
        retry_after: Optional[float] = None,
        frame_id: Optional[str] = None,
        body: Any = None,
    ) -> None:
        super().__init__(f"{status or '-'} {error_type}: {message}")
        self.status = status
        self.error_type = error_type
        self.message = message
        self.retry_after = retry_after
        self.frame_id = frame_id
        self.body = body


class SessionNotFoundError(ApiError):
    """404 ``session_not_found``."""


class DuplicateFrameError(ApiError):
    """409 ``duplicate_frame`` on a frame sent for the first time: the id is already taken."""


class OverloadedError(ApiError):
    """429 ``overloaded`` (queue full) after the retry budget was spent."""


class ConnectionLostError(MsgError):
    """The server could not be reached (or the connection kept dropping) for longer than the
    retry budget allows. ``acknowledged`` lists the frame ids confirmed so far when it
    happened during an upload."""

    def __init__(self, message: str, *, acknowledged: Optional[list[str]] = None) -> None:
        super().__init__(message)
        self.acknowledged = acknowledged or []


_CLASSES: dict[str, type[ApiError]] = {
    "session_not_found": SessionNotFoundError,
    "duplicate_frame": DuplicateFrameError,
    "overloaded": OverloadedError,
}


def api_error(
    status: Optional[int],
    body: Any,
    *,
    retry_after: Optional[float] = None,
    frame_id: Optional[str] = None,
    fallback_message: str = "",
) -> ApiError:
    """Builds the exception for an error body (``{"error", "error_type"}``), tolerating a
    body that is not one (a proxy's HTML page, an empty 502)."""
    error_type = "unknown"
    message = fallback_message
    if isinstance(body, dict):
        error_type = str(body.get("error_type") or error_type)
        message = str(body.get("error") or message)
        if frame_id is None and isinstance(body.get("frame_id"), str):
            frame_id = body["frame_id"]
    if status is None:
        status = STATUS_OF_ERROR_TYPE.get(error_type)
    cls = _CLASSES.get(error_type, ApiError)
    return cls(status, error_type, message, retry_after=retry_after, frame_id=frame_id, body=body)
