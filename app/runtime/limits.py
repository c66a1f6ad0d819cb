"""Admission limits: keyed token buckets (per token, global, failed authentications per client address).

A bucket holds up to ``burst`` permits and refills at ``rate_per_s``; a request takes one or is told how
long until one is free (the 429's Retry-After). In-process state, like the sessions themselves (one
process serves). Keys are bounded: the least recently used ones are dropped past ``max_keys``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING

from app.errors import RateLimited

if TYPE_CHECKING:
    from app.settings import Settings


class KeyedBuckets:
    def __init__(
        self,
        rate_per_s: float,
        burst: float,
        *,
        max_keys: int = 100_000,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rate_per_s = rate_per_s
        self.burst = max(1.0, burst)
        self.max_keys = max_keys
        self._now = now
        self._state: OrderedDict[str, tuple[float, float]] = OrderedDict()  # key -> (permits, at)
        self._lock = threading.Lock()

    def wait(self, key: str) -> float:
        """Seconds until ``key`` has a permit (0.0: it has one now); takes nothing."""
        with self._lock:
            now = self._now()
            permits, at = self._state.get(key, (self.burst, now))
            permits = min(self.burst, permits + (now - at) * self.rate_per_s)
            return 0.0 if permits >= 1.0 else (1.0 - permits) / self.rate_per_s

    def take(self, key: str) -> float:
        """Take one permit: 0.0 if granted, else the seconds until the next one (nothing is taken)."""
        with self._lock:
            now = self._now()
            permits, at = self._state.pop(key, (self.burst, now))
            permits = min(self.burst, permits + (now - at) * self.rate_per_s)
            wait = 0.0
            if permits >= 1.0:
                permits -= 1.0
            else:
                wait = (1.0 - permits) / self.rate_per_s
            self._state[key] = (permits, now)
            while len(self._state) > self.max_keys:
                self._state.popitem(last=False)
            return wait


def retry_after_header(wait_s: float) -> str:
    """Whole seconds, at least 1 (RFC 9110 delay-seconds)."""
    return str(max(1, math.ceil(wait_s)))


class Admission:
    """The service's admission limits (settings RDSS_RATE_LIMIT_*, RDSS_FAILED_AUTH_PER_MIN, RDSS_SESSIONS_*)."""

    def __init__(self, settings: Settings) -> None:
        self.per_token = KeyedBuckets(settings.rate_limit_token_per_s, settings.rate_limit_token_burst)
        self.global_ = KeyedBuckets(settings.rate_limit_global_per_s, settings.rate_limit_global_burst)
        per_min = settings.failed_auth_per_min
        self.failed_auth = KeyedBuckets(per_min / 60.0, per_min)
        per_min = settings.sessions_per_token_per_min
        self.session_create = KeyedBuckets(per_min / 60.0, per_min)
        self.max_open_sessions_per_token = settings.max_open_sessions_per_token

    def admit(self) -> None:
        wait = self.global_.take("all")
        if wait:
            raise RateLimited("the service is at its request limit; retry later", retry_after_s=wait)

    def admit_token(self, token_id: str) -> None:
        wait = self.per_token.take(token_id)
        if wait:
            raise RateLimited("too many requests for this token; retry later", retry_after_s=wait)

    def refuse_if_blocked(self, client: str) -> None:
        """A client address out of failed-authentication permits is refused before its token is checked."""
        wait = self.failed_auth.wait(client)
        if wait:
            raise RateLimited("too many failed authentications from this address", retry_after_s=wait)

    def failed(self, client: str) -> None:
        self.failed_auth.take(client)

    def admit_session_create(self, token_id: str) -> None:
        wait = self.session_create.take(token_id)
        if wait:
            raise RateLimited("too many sessions created by this token; retry later", retry_after_s=wait)
