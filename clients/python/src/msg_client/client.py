"""The HTTP client: one connection pool, the API key, the retry rule."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional, Union

import httpx

from .errors import ApiError, ConnectionLostError, api_error
from .retry import RETRY_STATUSES, RetryPolicy, parse_retry_after
from .types import BoxSource, Json, Mode, ModelBoxes, ServerInfo, SessionInfo, SessionList

if TYPE_CHECKING:
    from .session import Session
    from .stream import WsConnect

DEFAULT_URL = "http://127.0.0.1:8080"


def error_of(resp: httpx.Response) -> ApiError:
    """The exception for an error response."""
    body: Any = None
    try:
        body = resp.json()
    except ValueError:
        body = None
    text = ""
    if body is None:
        try:
            text = resp.text[:500]
        except Exception:
            text = ""
    return api_error(
        resp.status_code,
        body,
        retry_after=parse_retry_after(resp.headers.get("retry-after")),
        fallback_message=text or resp.reason_phrase,
    )


class Client:
    """A client of one msg-server.

    >>> client = Client("http://127.0.0.1:8080", api_key=None)
    >>> session = client.create_session(box_source="detector")
    >>> session.add_frames(["a.png", "b.png"])

    ``timeout`` is the per-request timeout in seconds (connect at most 10 s); ``retry`` the
    :class:`~msg_client.retry.RetryPolicy` used for 429 / 503 / lost connections; ``transport``
    an ``httpx`` transport (tests pass ``httpx.MockTransport``), ``ws_connect`` the WebSocket
    opener used by :meth:`Session.stream` (tests pass a fake).
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        api_key: Optional[str] = None,
        timeout: float = 120.0,
        *,
        retry: Optional[RetryPolicy] = None,
        transport: Optional[httpx.BaseTransport] = None,
        ws_connect: Optional[WsConnect] = None,
        headers: Optional[dict[str, str]] = None,
    ) -> None:
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        self.retry = retry or RetryPolicy()
        self.ws_connect = ws_connect
        h = {"User-Agent": "msg-client/0.1"}
        if api_key:
            h["Authorization"] = f"Bearer {api_key}"
        h.update(headers or {})
        self.headers = h
        self.http = httpx.Client(
            base_url=self.url,
            headers=h,
            timeout=httpx.Timeout(timeout, connect=min(timeout, 10.0)),
            transport=transport,
        )
        self._info: Optional[ServerInfo] = None

    # -- plumbing ---------------------------------------------------------------------

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(
        self,
        method: str,
        path: str,
        *,
        idempotent: bool = True,
        ok: tuple[int, ...] = (),
        attempts_out: Optional[list[int]] = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """One request with the retry rule: 429 / 502 / 503 / 504 are retried (after
        ``Retry-After`` when sent), and so is a lost connection when ``idempotent`` (a
        request that may have reached the server is only re-sent when repeating it is safe;
        a refused connection is always retried). Error statuses raise :class:`ApiError`
        unless listed in ``ok``; ``attempts_out`` receives the number of attempts made."""
        state = self.retry.start()
        while True:
            if attempts_out is not None:
                attempts_out[:] = [state.attempts + 1]
            try:
                resp = self.http.request(method, path, **kwargs)
            except httpx.TransportError as e:
                not_sent = isinstance(e, (httpx.ConnectError, httpx.ConnectTimeout))
                if not (idempotent or not_sent) or not state.can_retry():
                    raise ConnectionLostError(f"{method} {path}: {type(e).__name__}: {e}") from e
                state.wait()
                continue
            if resp.status_code < 400 or resp.status_code in ok:
                return resp
            err = error_of(resp)
            if resp.status_code in RETRY_STATUSES and state.can_retry():
                state.wait(err.retry_after)
                continue
            raise err

    def get_json(self, path: str, **kwargs: Any) -> Any:
        return self.send("GET", path, **kwargs).json()

    # -- system -----------------------------------------------------------------------

    def health(self) -> Json:
        """``GET /health``."""
        return dict(self.get_json("/health"))

    def ready(self) -> bool:
        """Whether ``GET /ready`` is 200 now (no retry)."""
        try:
            return self.http.get("/ready").status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 120.0, interval: float = 0.2) -> None:
        """Waits until ``/ready`` is 200; raises :class:`ConnectionLostError` after ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > deadline:
                raise ConnectionLostError(f"{self.url} not ready after {timeout:.0f} s")
            time.sleep(interval)

    def info(self, *, refresh: bool = False) -> ServerInfo:
        """``GET /info`` (cached; ``refresh`` reads it again)."""
        if self._info is None or refresh:
            self._info = ServerInfo.from_json(self.get_json("/info"))
        return self._info

    def metrics(self) -> str:
        return self.send("GET", "/metrics").text

    def openapi(self) -> Json:
        return dict(self.get_json("/v1/openapi.json"))

    # -- sessions ---------------------------------------------------------------------

    def create_session(
        self,
        *,
        box_source: Optional[BoxSource] = None,
        mode: Optional[Mode] = None,
        pp_threshold: Optional[float] = None,
        object_threshold: Optional[float] = None,
        model_boxes: Union[ModelBoxes, bool, Json, None] = None,
    ) -> Session:
        """``POST /v1/sessions`` with every session option the server has; unset options
        take the server's defaults.

        * ``box_source``: ``"detector"`` (boxes from a detector, the default) or
          ``"ground_truth"`` (annotated boxes, scaled as the published code scales GT);
        * ``mode``: must be the server's (``/info``), else 422 ``mode_mismatch``;
        * ``pp_threshold`` / ``object_threshold``: in [-1, 1];
        * ``model_boxes``: ``True`` or a :class:`ModelBoxes` (prompt, box and text
          thresholds) to have the server's GroundingDINO find the boxes.
        """
        from .session import Session

        body: Json = {}
        if box_source is not None:
            body["box_source"] = box_source
        if mode is not None:
            body["mode"] = mode
        if pp_threshold is not None:
            body["pp_threshold"] = pp_threshold
        if object_threshold is not None:
            body["object_threshold"] = object_threshold
        if model_boxes is True:
            body["model_boxes"] = {}
        elif isinstance(model_boxes, ModelBoxes):
            body["model_boxes"] = model_boxes.to_json()
        elif isinstance(model_boxes, dict):
            body["model_boxes"] = dict(model_boxes)
        # Not idempotent: a lost answer may have created the session, so only a refused
        # connection (and 429 / 503) is retried.
        resp = self.send("POST", "/v1/sessions", json=body, idempotent=False)
        return Session(self, str(resp.json()["id"]))

    def session(self, session_id: str) -> Session:
        """A handle on an existing session (nothing is requested)."""
        from .session import Session

        return Session(self, session_id)

    def get_session(self, session_id: str) -> SessionInfo:
        """``GET /v1/sessions/{id}``: config, counts, timings."""
        return self.session(session_id).info()

    def list_sessions(self) -> SessionList:
        """``GET /v1/sessions``, oldest first, plus stored sessions that cannot be read."""
        return SessionList.from_json(self.get_json("/v1/sessions"))

    def delete_session(self, session_id: str) -> None:
        """``DELETE /v1/sessions/{id}`` (a retry that finds it gone counts as done)."""
        self.session(session_id).delete()

    def viewer_token(self, session_id: Optional[str] = None) -> Json:
        """``POST /v1/viewer-token`` (servers with ``--api-key``)."""
        params = {"session": session_id} if session_id else None
        return dict(self.send("POST", "/v1/viewer-token", params=params).json())
