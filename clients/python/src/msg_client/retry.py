"""The server's retry rule, as one policy object.

* **429** (``overloaded``: the model queue is full; ``session_limit``) and **503**
  (``not_ready``, ``store_unavailable``, ``session_moved``, ``session_owned_elsewhere``), and
  **502 / 504** from a balancer in front of replicas, are retried: after ``Retry-After``
  seconds when the server sends it, else after an exponential backoff with jitter.
* A **lost connection** (refused, reset, closed mid-answer, server restarted) is retried the
  same way. Uploads are re-sent whole: the server stores a frame id once.
* **409 ``duplicate_frame``** on a frame that is being *re-sent* means the earlier attempt
  was stored: the frame counts as applied (see :mod:`msg_client.session`, which also checks
  the frame really is in the graph, since a frame still queued from a dropped connection
  answers 409 too).
* Everything else raises at once.

The budget is time (``max_elapsed`` seconds since the first failure of a request) and
attempts (``max_attempts``), whichever ends first.
"""

from __future__ import annotations

import email.utils
import random
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

#: Statuses worth retrying: the request had no effect, or (502/504) might not have.
RETRY_STATUSES = frozenset({429, 502, 503, 504})

#: In-band (NDJSON / WebSocket) error types worth retrying: the frame was not applied.
RETRY_ERROR_TYPES = frozenset(
    {"overloaded", "not_ready", "store_unavailable", "session_moved", "session_owned_elsewhere"}
)


def parse_retry_after(value: Optional[str], *, now: Optional[float] = None) -> Optional[float]:
    """``Retry-After`` as seconds: delta-seconds or an HTTP date; None when absent or bad."""
    if value is None:
        return None
    value = value.strip()
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass
class RetryPolicy:
    """How long and how often to retry; ``sleep`` and ``clock`` are injectable for tests."""

    #: Attempts per request, the first included.
    max_attempts: int = 50
    #: Seconds since a request's first failure after which it is given up.
    max_elapsed: float = 300.0
    #: First backoff delay (seconds) without ``Retry-After``; doubles per attempt.
    base_delay: float = 0.1
    #: Upper bound of the backoff delay (``Retry-After`` is honoured up to ``max_retry_after``).
    max_delay: float = 5.0
    #: A ``Retry-After`` longer than this is cut to it.
    max_retry_after: float = 60.0
    #: Random spread of a backoff delay, as a fraction of it.
    jitter: float = 0.2
    sleep: Callable[[float], None] = field(default=time.sleep, repr=False)
    clock: Callable[[], float] = field(default=time.monotonic, repr=False)

    def delay(self, attempt: int, retry_after: Optional[float] = None) -> float:
        """Seconds to wait before attempt ``attempt + 1`` (``attempt`` counts from 0)."""
        if retry_after is not None:
            return min(retry_after, self.max_retry_after)
        d = min(self.max_delay, self.base_delay * (2.0 ** min(attempt, 30)))
        if self.jitter:
            d *= 1.0 + random.uniform(-self.jitter, self.jitter)
        return max(0.0, d)

    def start(self) -> RetryState:
        return RetryState(self)


class RetryState:
    """The retry bookkeeping of one request (or one upload)."""

    def __init__(self, policy: RetryPolicy) -> None:
        self.policy = policy
        self.attempts = 0
        self.first_failure: Optional[float] = None

    def reset(self) -> None:
        """Progress was made: the next failure starts a fresh budget."""
        self.attempts = 0
        self.first_failure = None

    def can_retry(self) -> bool:
        p = self.policy
        if self.attempts + 1 >= p.max_attempts:
            return False
        return self.first_failure is None or p.clock() - self.first_failure < p.max_elapsed

    def wait(self, retry_after: Optional[float] = None) -> float:
        """Records a failure and sleeps before the next attempt; returns the delay slept."""
        if self.first_failure is None:
            self.first_failure = self.policy.clock()
        d = self.policy.delay(self.attempts, retry_after)
        self.attempts += 1
        if d > 0:
            self.policy.sleep(d)
        return d
