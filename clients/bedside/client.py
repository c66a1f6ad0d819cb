"""Sync and async HTTP clients for the decision-support service.

Both clients expose the same methods with the same arguments and return the dataclasses of
``clients.bedside.types``; errors are raised as described in ``clients.bedside.errors``.
``post_readings`` is safe to retry after a ``TransportError``: the service is idempotent by
(session, seq), a repeated batch returns the original result. With ``retry=RetryPolicy()`` the
clients retry exactly the safe calls themselves (``clients.bedside.retry``); by default they do not.
With ``fallback_urls`` the clients know several service instances on one database and move to the
next one when the current one cannot be reached (``clients.bedside.retry.Failover``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from datetime import datetime
from types import TracebackType
from typing import Any, Self, TypeVar

import httpx

from clients.bedside import calls
from clients.bedside import types as wire
from clients.bedside.calls import Call
from clients.bedside.errors import ConnectFailed, RequestTimeout, TransportError
from clients.bedside.retry import Failover, RetryPolicy, is_retry_safe

T = TypeVar("T")
DEFAULT_TIMEOUT_S = 30.0
USER_AGENT = "rdss-bedside-client/0.1"


def _headers(token: str | None) -> dict[str, str]:
    headers = {"User-Agent": USER_AGENT, "Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


def _failover(base_url: str, fallback_urls: Sequence[str], has_http_client: bool) -> Failover | None:
    if not fallback_urls:
        return None
    if has_http_client:
        raise ValueError("fallback_urls needs the client's own connection pool, not http_client")
    return Failover([base_url, *fallback_urls])


def _transport_error(call: Call[Any], exc: httpx.TransportError) -> TransportError:
    what = f"{call.method} {call.path}"
    if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout | httpx.UnsupportedProtocol):
        return ConnectFailed(f"{what}: no connection ({type(exc).__name__}: {exc})")
    if isinstance(exc, httpx.TimeoutException):
        return RequestTimeout(f"{what}: no answer in time ({type(exc).__name__})")
    return TransportError(f"{what}: {type(exc).__name__}: {exc}")


class BedsideClient:
    """Blocking client. Use as a context manager, or call ``close()``.

    ``transport`` replaces the network (``httpx.MockTransport`` in tests); ``http_client`` uses an
    existing ``httpx.Client`` instead (for example FastAPI's ``TestClient``), whose base URL is kept.
    ``fallback_urls``: further instances of the service (on the same database), tried in order after
    ``base_url`` when a server cannot be reached (``self.failover``, clients.bedside.retry.Failover).
    """

    def __init__(
        self,
        base_url: str = "",
        token: str | None = None,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
        http_client: httpx.Client | None = None,
        retry: RetryPolicy | None = None,
        fallback_urls: Sequence[str] = (),
    ) -> None:
        self.retry = retry
        self.failover = _failover(base_url, fallback_urls, http_client is not None)
        if http_client is not None:
            http_client.headers.update(_headers(token))
            self._http = http_client
        else:
            self._http = httpx.Client(
                base_url=base_url.rstrip("/"), headers=_headers(token), timeout=timeout_s, transport=transport
            )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def run(self, call: Call[T]) -> T:
        """Send one prepared call and read its answer (the methods below are thin wrappers)."""
        if self.retry is not None and is_retry_safe(call.method, call.retry_safe):
            return self.retry.call(lambda: self._send(call))
        return self._send(call)

    def _send(self, call: Call[T]) -> T:
        if self.failover is None:
            return self._send_to("", call)
        return self.failover.call(lambda url: self._send_to(url, call), is_retry_safe(call.method, call.retry_safe))

    def _send_to(self, base_url: str, call: Call[T]) -> T:
        """``base_url`` "": the client's own base URL."""
        try:
            response = self._http.request(
                call.method, base_url + call.path, json=call.json, params=call.params or None
            )
        except httpx.TransportError as exc:
            raise _transport_error(call, exc) from exc
        calls.check(response)
        return call.parse(response)

    # health
    def health(self) -> dict[str, Any]:
        return self.run(calls.health())

    def ready(self) -> dict[str, Any]:
        return self.run(calls.ready())

    # sessions
    def create_session(self, patient_label: str, weight_kg: float, **options: Any) -> wire.Session:
        """Open a session; ``options`` are the optional fields of ``POST /v1/sessions`` (docs/API.md)."""
        return self.run(calls.create_session(patient_label, weight_kg, options))

    def get_session(self, session_id: str) -> wire.Session:
        return self.run(calls.get_session(session_id))

    def list_sessions(
        self, *, limit: int | None = None, offset: int | None = None, status: str | None = None
    ) -> wire.Page[wire.Session]:
        return self.run(calls.list_sessions(limit, offset, status))

    def update_session(self, session_id: str, **changes: Any) -> wire.Session:
        return self.run(calls.update_session(session_id, changes))

    def set_mode(self, session_id: str, mode: str, *, by: str, reason: str | None = None) -> wire.Session:
        return self.run(calls.set_mode(session_id, mode, by, reason))

    def close_session(self, session_id: str) -> wire.Session:
        return self.run(calls.close_session(session_id))

    # readings and recommendations
    def post_readings(self, session_id: str, readings: Iterable[wire.ReadingIn]) -> wire.IngestResult:
        return self.run(calls.post_readings(session_id, readings))

    def list_readings(
        self, session_id: str, *, since_seq: int | None = None, limit: int | None = None
    ) -> wire.SeqPage[wire.Reading]:
        return self.run(calls.list_readings(session_id, since_seq, limit))

    def latest_recommendation(self, session_id: str) -> wire.Recommendation:
        return self.run(calls.latest_recommendation(session_id))

    def list_recommendations(
        self, session_id: str, *, since_seq: int | None = None, limit: int | None = None
    ) -> wire.SeqPage[wire.Recommendation]:
        return self.run(calls.list_recommendations(session_id, since_seq, limit))

    # infusions
    def record_infusion(
        self,
        session_id: str,
        rate_ml_min: float,
        *,
        by: str | None = None,
        recommendation_id: str | None = None,
        started_at: datetime | None = None,
    ) -> wire.Infusion:
        return self.run(calls.record_infusion(session_id, rate_ml_min, by, recommendation_id, started_at))

    def list_infusions(
        self, session_id: str, *, limit: int | None = None, offset: int | None = None
    ) -> wire.Page[wire.Infusion]:
        return self.run(calls.list_infusions(session_id, limit, offset))

    # jobs
    def request_fine_tune(
        self, session_id: str, *, epochs: int | None = None, window_min: float | None = None
    ) -> wire.Job:
        return self.run(calls.request_fine_tune(session_id, epochs, window_min))

    def get_job(self, job_id: str) -> wire.Job:
        return self.run(calls.get_job(job_id))

    def cancel_job(self, job_id: str) -> wire.Job:
        return self.run(calls.cancel_job(job_id))

    def list_jobs(self, session_id: str) -> list[wire.Job]:
        return self.run(calls.list_jobs(session_id))

    def model_versions(self, session_id: str) -> list[wire.ModelVersion]:
        return self.run(calls.model_versions(session_id))

    # alarms, history, audit, tokens
    def list_alarms(
        self,
        session_id: str,
        *,
        active_only: bool = False,
        limit: int | None = None,
        offset: int | None = None,
    ) -> wire.Page[wire.Alarm]:
        return self.run(calls.list_alarms(session_id, active_only, limit, offset))

    def acknowledge_alarm(self, alarm_id: str, *, by: str, silence_min: float | None = None) -> wire.Alarm:
        return self.run(calls.acknowledge_alarm(alarm_id, by, silence_min))

    def history(self, session_id: str) -> wire.History:
        return self.run(calls.history_json(session_id))

    def history_text(self, session_id: str, fmt: str = "csv") -> str:
        """The history export exactly as the service wrote it (``csv`` or ``json``)."""
        return self.run(calls.history_raw(session_id, fmt))

    def audit(
        self, *, session_id: str | None = None, limit: int | None = None, before_id: int | None = None
    ) -> wire.AuditPage:
        return self.run(calls.audit(session_id, limit, before_id))

    def create_token(
        self, role: str, *, label: str | None = None, session_id: str | None = None
    ) -> wire.CreatedToken:
        return self.run(calls.create_token(role, label, session_id))

    def grant_session(self, session_id: str, token_id: str) -> None:
        self.run(calls.grant_session(session_id, token_id))


class AsyncBedsideClient:
    """The same API as ``BedsideClient``, for asyncio (every method is a coroutine); ``fallback_urls``
    as there."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        transport: httpx.AsyncBaseTransport | None = None,
        max_connections: int = 100,
        retry: RetryPolicy | None = None,
        fallback_urls: Sequence[str] = (),
    ) -> None:
        self.retry = retry
        self.failover = _failover(base_url, fallback_urls, False)
        self._http = httpx.AsyncClient(
            base_url=base_url.rstrip("/"),
            headers=_headers(token),
            timeout=timeout_s,
            transport=transport,
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
        )

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def run(self, call: Call[T]) -> T:
        if self.retry is not None and is_retry_safe(call.method, call.retry_safe):

            async def attempt() -> T:  # a coroutine function: tenacity awaits it on every attempt
                return await self._send(call)

            return await self.retry.acall(attempt)
        return await self._send(call)

    async def _send(self, call: Call[T]) -> T:
        if self.failover is None:
            return await self._send_to("", call)

        async def send(url: str) -> T:
            return await self._send_to(url, call)

        return await self.failover.acall(send, is_retry_safe(call.method, call.retry_safe))

    async def _send_to(self, base_url: str, call: Call[T]) -> T:
        try:
            response = await self._http.request(
                call.method, base_url + call.path, json=call.json, params=call.params or None
            )
        except httpx.TransportError as exc:
            raise _transport_error(call, exc) from exc
        calls.check(response)
        return call.parse(response)

    async def health(self) -> dict[str, Any]:
        return await self.run(calls.health())

    async def ready(self) -> dict[str, Any]:
        return await self.run(calls.ready())

    async def create_session(self, patient_label: str, weight_kg: float, **options: Any) -> wire.Session:
        return await self.run(calls.create_session(patient_label, weight_kg, options))

    async def get_session(self, session_id: str) -> wire.Session:
        return await self.run(calls.get_session(session_id))

    async def list_sessions(
        self, *, limit: int | None = None, offset: int | None = None, status: str | None = None
    ) -> wire.Page[wire.Session]:
        return await self.run(calls.list_sessions(limit, offset, status))

    async def update_session(self, session_id: str, **changes: Any) -> wire.Session:
        return await self.run(calls.update_session(session_id, changes))

    async def set_mode(
        self, session_id: str, mode: str, *, by: str, reason: str | None = None
    ) -> wire.Session:
        return await self.run(calls.set_mode(session_id, mode, by, reason))

    async def close_session(self, session_id: str) -> wire.Session:
        return await self.run(calls.close_session(session_id))

    async def post_readings(self, session_id: str, readings: Iterable[wire.ReadingIn]) -> wire.IngestResult:
        return await self.run(calls.post_readings(session_id, readings))

    async def list_readings(
        self, session_id: str, *, since_seq: int | None = None, limit: int | None = None
    ) -> wire.SeqPage[wire.Reading]:
        return await self.run(calls.list_readings(session_id, since_seq, limit))

    async def latest_recommendation(self, session_id: str) -> wire.Recommendation:
        return await self.run(calls.latest_recommendation(session_id))

    async def list_recommendations(
        self, session_id: str, *, since_seq: int | None = None, limit: int | None = None
    ) -> wire.SeqPage[wire.Recommendation]:
        return await self.run(calls.list_recommendations(session_id, since_seq, limit))

    async def record_infusion(
        self,
        session_id: str,
        rate_ml_min: float,
        *,
        by: str | None = None,
        recommendation_id: str | None = None,
        started_at: datetime | None = None,
    ) -> wire.Infusion:
        return await self.run(
            calls.record_infusion(session_id, rate_ml_min, by, recommendation_id, started_at)
        )

    async def list_infusions(
        self, session_id: str, *, limit: int | None = None, offset: int | None = None
    ) -> wire.Page[wire.Infusion]:
        return await self.run(calls.list_infusions(session_id, limit, offset))

    async def request_fine_tune(
        self, session_id: str, *, epochs: int | None = None, window_min: float | None = None
    ) -> wire.Job:
        return await self.run(calls.request_fine_tune(session_id, epochs, window_min))

    async def get_job(self, job_id: str) -> wire.Job:
        return await self.run(calls.get_job(job_id))

    async def cancel_job(self, job_id: str) -> wire.Job:
        return await self.run(calls.cancel_job(job_id))

    async def list_jobs(self, session_id: str) -> list[wire.Job]:
        return await self.run(calls.list_jobs(session_id))

    async def model_versions(self, session_id: str) -> list[wire.ModelVersion]:
        return await self.run(calls.model_versions(session_id))

    async def list_alarms(
        self,
        session_id: str,
        *,
        active_only: bool = False,
        limit: int | None = None,
        offset: int | None = None,
    ) -> wire.Page[wire.Alarm]:
        return await self.run(calls.list_alarms(session_id, active_only, limit, offset))

    async def acknowledge_alarm(
        self, alarm_id: str, *, by: str, silence_min: float | None = None
    ) -> wire.Alarm:
        return await self.run(calls.acknowledge_alarm(alarm_id, by, silence_min))

    async def history(self, session_id: str) -> wire.History:
        return await self.run(calls.history_json(session_id))

    async def history_text(self, session_id: str, fmt: str = "csv") -> str:
        return await self.run(calls.history_raw(session_id, fmt))

    async def audit(
        self, *, session_id: str | None = None, limit: int | None = None, before_id: int | None = None
    ) -> wire.AuditPage:
        return await self.run(calls.audit(session_id, limit, before_id))

    async def create_token(
        self, role: str, *, label: str | None = None, session_id: str | None = None
    ) -> wire.CreatedToken:
        return await self.run(calls.create_token(role, label, session_id))

    async def grant_session(self, session_id: str, token_id: str) -> None:
        await self.run(calls.grant_session(session_id, token_id))
