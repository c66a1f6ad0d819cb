"""Retrying what is safe to retry (tenacity, exponential back-off with jitter, Retry-After honoured),
and failing over to the next service instance when one cannot be reached (``Failover``).

Safe: every GET (reads change nothing) and ``post_readings`` (the service is idempotent by (session,
seq): a batch that did reach the service before the answer was lost comes back as duplicates with the
original result, and nothing is stored twice). Never retried: the other writes (infusions, sessions,
modes, acknowledgements, fine-tunes, tokens), which carry no idempotency key, so a lost answer could
mean the action already happened.

Retried errors: the request never got an answer (connection refused or reset, timeout), 429 (after
the service's Retry-After when it sends one), 502, 503 and 504 (a restarting service or a proxy in
front of it). Not retried: 4xx answers (the same request would fail the same way) and 500 (a bug).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from tenacity import (
    AsyncRetrying,
    RetryCallState,
    Retrying,
    retry_if_exception,
    stop_after_attempt,
    stop_after_delay,
    wait_exponential_jitter,
)

from clients.bedside.errors import ConnectFailed, RateLimited, ServerError, TransportError

T = TypeVar("T")
RETRY_STATUSES = frozenset({502, 503, 504})
SAFE_METHODS = frozenset({"GET", "HEAD"})


def retryable(exc: BaseException) -> bool:
    if isinstance(exc, TransportError | RateLimited):
        return True
    return isinstance(exc, ServerError) and exc.status_code in RETRY_STATUSES


@dataclass(frozen=True)
class RetryPolicy:
    """``attempts`` tries in all (1 = no retry), waits growing from ``initial_s`` up to ``max_wait_s``.

    ``max_total_s`` bounds the whole call including waits; ``on_retry(attempt, error, wait_s)`` is told
    before each wait (the terminal program prints it); ``sleep`` replaces time.sleep (tests).
    """

    attempts: int = 4
    initial_s: float = 0.25
    max_wait_s: float = 5.0
    max_total_s: float = 60.0
    on_retry: Callable[[int, BaseException, float], None] | None = None
    sleep: Callable[[float], Any] = field(default=time.sleep, repr=False)
    async_sleep: Callable[[float], Awaitable[Any]] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"attempts must be >= 1, got {self.attempts}")
        if not 0 < self.initial_s <= self.max_wait_s:
            raise ValueError("need 0 < initial_s <= max_wait_s")
        if self.max_total_s <= 0:
            raise ValueError("max_total_s must be > 0")

    def _wait(self, state: RetryCallState) -> float:
        backoff = wait_exponential_jitter(initial=self.initial_s, max=self.max_wait_s)(state)
        exc = state.outcome.exception() if state.outcome is not None else None
        after = getattr(exc, "retry_after_s", None)
        # The service's Retry-After is the earliest useful moment; never wait past the total budget.
        wait = max(backoff, float(after)) if after is not None else backoff
        return min(wait, self.max_total_s)

    def _before_sleep(self, state: RetryCallState) -> None:
        if self.on_retry is not None and state.outcome is not None:
            exc = state.outcome.exception()
            assert exc is not None
            wait = state.next_action.sleep if state.next_action is not None else 0.0
            self.on_retry(state.attempt_number, exc, float(wait))

    def _common(self) -> dict[str, Any]:
        return {
            "stop": stop_after_attempt(self.attempts) | stop_after_delay(self.max_total_s),
            "wait": self._wait,
            "retry": retry_if_exception(retryable),
            "before_sleep": self._before_sleep,
            "reraise": True,
        }

    def call(self, fn: Callable[[], T]) -> T:
        return Retrying(sleep=self.sleep, **self._common())(fn)

    async def acall(self, fn: Callable[[], Awaitable[T]]) -> T:
        extra: dict[str, Any] = {} if self.async_sleep is None else {"sleep": self.async_sleep}
        return await AsyncRetrying(**extra, **self._common())(fn)


def is_retry_safe(method: str, retry_safe: bool) -> bool:
    return method in SAFE_METHODS or retry_safe


class Failover:
    """Several service instances on one database (any of them serves any session): their base URLs,
    tried in order.

    A call goes to the current server. When no connection can be made (``ConnectFailed``: the request
    was never sent) it moves on to the next URL at once, whatever the call; when the connection broke
    after the request was sent (any other ``TransportError``, a timeout included) only a call that is
    safe to repeat moves on, since another call may already have happened. The server that answers
    becomes the current one, so later calls go there first. A server's answer, even an error (4xx, 5xx),
    is final here: a ``RetryPolicy`` decides about those. When no server could be reached the last error
    is raised, and a ``RetryPolicy`` (if any) waits and runs the round again from the current server.
    """

    def __init__(self, urls: Sequence[str], *, on_switch: Callable[[str, str, BaseException], None] | None = None):
        cleaned = tuple(u.rstrip("/") for u in urls)
        if not cleaned:
            raise ValueError("Failover needs at least one URL")
        for url in cleaned:
            if not url.startswith(("http://", "https://")):
                raise ValueError(f"a server URL must start with http:// or https://, got {url!r}")
        self.urls = cleaned
        self.on_switch = on_switch  # (from_url, to_url, error), told before the call moves on
        self._current = 0
        self._lock = threading.Lock()

    @property
    def current(self) -> str:
        with self._lock:
            return self.urls[self._current]

    def order(self) -> list[str]:
        """The URLs in the order this call tries them: the current one first, then the rest in order."""
        with self._lock:
            start = self._current
        return [self.urls[(start + i) % len(self.urls)] for i in range(len(self.urls))]

    @staticmethod
    def moves_on(exc: TransportError, retry_safe: bool) -> bool:
        return isinstance(exc, ConnectFailed) or retry_safe

    def _answered(self, url: str) -> None:
        with self._lock:
            self._current = self.urls.index(url)

    def _failed(self, url: str, following: str | None, exc: BaseException) -> None:
        if following is not None and self.on_switch is not None:
            self.on_switch(url, following, exc)

    def call(self, send: Callable[[str], T], retry_safe: bool) -> T:
        """``send(base_url)`` on each server in turn until one answers (see the class docstring)."""
        order = self.order()
        for i, url in enumerate(order):
            try:
                result = send(url)
            except TransportError as exc:
                following = order[i + 1] if i + 1 < len(order) else None
                if following is None or not self.moves_on(exc, retry_safe):
                    raise
                self._failed(url, following, exc)
                continue
            self._answered(url)
            return result
        raise AssertionError("unreachable: the last server's error is raised above")

    async def acall(self, send: Callable[[str], Awaitable[T]], retry_safe: bool) -> T:
        order = self.order()
        for i, url in enumerate(order):
            try:
                result = await send(url)
            except TransportError as exc:
                following = order[i + 1] if i + 1 < len(order) else None
                if following is None or not self.moves_on(exc, retry_safe):
                    raise
                self._failed(url, following, exc)
                continue
            self._answered(url)
            return result
        raise AssertionError("unreachable: the last server's error is raised above")
