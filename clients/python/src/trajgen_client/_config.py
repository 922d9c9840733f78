"""Every default of the client, stated once (httpx `_config.py` pattern): time, retries, sizes."""

from __future__ import annotations

import random
from dataclasses import dataclass

VERSION = "0.1.0"


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff with jitter, for Overloaded (429 / RESOURCE_EXHAUSTED) and Unavailable
    (503 / UNAVAILABLE, or the service unreachable) only.

    Attempt k + 1 waits `min(max_backoff_s, initial_backoff_s * multiplier**(k - 1))`, spread by
    +-`jitter` of itself, and never less than the server's Retry-After / retry-after-ms. The
    caller's deadline bounds the total: a wait that would end past it is not started, and the last
    error is raised at once.

    Attributes:
      max_attempts: attempts in all, the first included (1 = never retry).
      initial_backoff_s: wait after the first failure, seconds.
      max_backoff_s: cap of the exponential wait (a server's Retry-After may exceed it).
      multiplier: growth of the wait per attempt.
      jitter: fraction in [0, 1) by which each wait is spread, so that clients turned away together
        do not come back together.
    """

    max_attempts: int = 4
    initial_backoff_s: float = 0.1
    max_backoff_s: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2

    def __post_init__(self) -> None:
        if not (isinstance(self.max_attempts, int) and self.max_attempts >= 1):
            raise ValueError("max_attempts must be an integer >= 1")
        if not 0 <= self.initial_backoff_s <= self.max_backoff_s:
            raise ValueError("backoffs must satisfy 0 <= initial_backoff_s <= max_backoff_s")
        if self.multiplier < 1:
            raise ValueError("multiplier must be at least 1")
        if not 0 <= self.jitter < 1:
            raise ValueError("jitter must be in [0, 1)")

    def backoff_s(self, failures: int, *, retry_after_s: float | None = None) -> float:
        """Seconds to wait after the `failures`-th failed attempt (1, 2, ...)."""
        base = min(self.max_backoff_s, self.initial_backoff_s * self.multiplier ** (failures - 1))
        delay = base * (1 + self.jitter * (2 * random.random() - 1))
        if retry_after_s is not None:  # the server's floor, spread upwards only
            delay = max(delay, retry_after_s * (1 + self.jitter * random.random()))
        return delay


DEFAULT_TIMEOUT_S = 30.0  # a call's whole deadline, retries included, when it gives no timeout_ms
MAX_TIMEOUT_MS = 60_000.0  # the server's limit on the timeout_ms field (trajgen.limits)
# The server sends messages up to 512 MiB; gRPC's default receive limit (4 MiB) is far smaller.
GRPC_MAX_RECEIVE_MESSAGE_BYTES = 512 * 2**20
DEFAULT_RETRY = RetryPolicy()
