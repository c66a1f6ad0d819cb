"""The bedside client without a server: error mapping, request shapes and protocol checks (httpx.MockTransport)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import httpx
import pytest

from clients.bedside import (
    AsyncBedsideClient,
    AuthenticationFailed,
    BedsideClient,
    BedsideError,
    Conflict,
    InvalidRequest,
    NotFound,
    PermissionDenied,
    ProtocolError,
    RateLimited,
    ReadingIn,
    RequestTimeout,
    ServerError,
    ServiceError,
    TransportError,
)

URL = "http://rdss.test"


def _client(handler: Callable[[httpx.Request], httpx.Response], token: str = "tok") -> BedsideClient:
    return BedsideClient(URL, token, transport=httpx.MockTransport(handler))


def _error(status: int, error: str, detail: str = "why", field: str | None = None, **headers: str) -> Any:
    body = {"error": error, "detail": detail, "field": field}
    return lambda request: httpx.Response(status, json=body, headers=headers)


@pytest.mark.parametrize(
    ("status", "code", "cls"),
    [
        (400, "bad_request", InvalidRequest),
        (401, "unauthorized", AuthenticationFailed),
        (403, "forbidden", PermissionDenied),
        (404, "not_found", NotFound),
        (409, "seq_conflict", Conflict),
        (413, "payload_too_large", InvalidRequest),
        (422, "validation_error", InvalidRequest),
        (429, "job_queue_full", RateLimited),
        (500, "internal_error", ServerError),
        (503, "not_ready", ServerError),
    ],
)
def test_each_documented_status_maps_to_its_exception(
    status: int, code: str, cls: type[ServiceError]
) -> None:
    with (
        _client(_error(status, code, "the detail", "readings.0.map_mmhg")) as client,
        pytest.raises(cls) as info,
    ):
        client.get_session("ses_1")
    exc = info.value
    assert isinstance(exc, ServiceError) and isinstance(exc, BedsideError)
    assert (exc.status_code, exc.error, exc.detail, exc.field) == (
        status,
        code,
        "the detail",
        "readings.0.map_mmhg",
    )
    assert code in str(exc) and "readings.0.map_mmhg" in str(exc)


def test_rate_limited_carries_retry_after() -> None:
    with (
        _client(_error(429, "job_queue_full", **{"Retry-After": "7"})) as client,
        pytest.raises(RateLimited) as info,
    ):
        client.request_fine_tune("ses_1")
    assert info.value.retry_after_s == 7.0


def test_error_body_that_is_not_the_documented_shape_still_maps_by_status() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(502, text="<html>bad gateway</html>")

    with _client(handler) as client, pytest.raises(ServerError) as info:
        client.health()
    assert info.value.error == "http_error" and "bad gateway" in info.value.detail


def test_success_that_is_not_json_is_a_protocol_error() -> None:
    with (
        _client(lambda r: httpx.Response(200, text="hello")) as client,
        pytest.raises(ProtocolError, match="not JSON"),
    ):
        client.get_session("ses_1")


def test_success_missing_a_documented_field_names_it() -> None:
    body = {"id": "ses_1", "patient_label": "x"}
    with (
        _client(lambda r: httpx.Response(200, json=body)) as client,
        pytest.raises(ProtocolError, match="weight_kg"),
    ):
        client.get_session("ses_1")


def test_connection_failure_and_timeout_are_transport_errors() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    def slow(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("timed out", request=request)

    with _client(refuse) as client, pytest.raises(TransportError, match="connection refused") as info:
        client.health()
    assert not isinstance(info.value, RequestTimeout)
    with _client(slow) as client, pytest.raises(RequestTimeout):
        client.health()


def test_readings_request_has_bearer_token_and_documented_body() -> None:
    seen: list[httpx.Request] = []
    answer = {
        "accepted": 1, "duplicates": 0, "last_seq": 7, "status": "warming_up", "readings_needed": 12,
        "readings": [{"seq": 7, "duplicate": False, "quality_flags": ["implausible"]}], "recommendation": None,
    }  # fmt: skip

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=answer)

    reading = ReadingIn(7, datetime(2026, 12, 13, 9, 0, 42, 500000, tzinfo=UTC), 212.0, None)
    with _client(handler, token="s3cret") as client:
        result = client.post_readings("ses_9", [reading])
    (request,) = seen
    assert request.method == "POST" and request.url.path == "/v1/sessions/ses_9/readings"
    assert request.headers["authorization"] == "Bearer s3cret"
    assert json.loads(request.content) == {
        "readings": [
            {
                "seq": 7,
                "time": "2026-12-13T09:00:42.500000Z",
                "map_mmhg": 212.0,
                "delivered_rate_ml_min": None,
            }
        ]
    }
    assert result.warming_up and result.readings_needed == 12 and result.recommendation is None
    assert result.readings[0].quality_flags == ["implausible"]


def test_reading_validation_happens_before_sending() -> None:
    with pytest.raises(ValueError, match="finite"):
        ReadingIn(0, datetime(2026, 1, 1, tzinfo=UTC), float("nan"))
    with pytest.raises(ValueError, match="timezone"):
        ReadingIn(0, datetime(2026, 1, 1), 70.0)
    with pytest.raises(ValueError, match=">= 0"):
        ReadingIn(-1, datetime(2026, 1, 1, tzinfo=UTC), 70.0)


def test_unknown_session_option_is_refused_locally() -> None:
    with _client(lambda r: httpx.Response(500)) as client, pytest.raises(TypeError, match="colour"):
        client.create_session("bed", 40.0, colour="red")


def test_async_client_maps_errors_the_same_way() -> None:
    async def body() -> None:
        transport = httpx.MockTransport(_error(409, "session_closed", "closed", None))
        async with AsyncBedsideClient(URL, "tok", transport=transport) as client:
            with pytest.raises(Conflict) as info:
                await client.post_readings("ses_1", [ReadingIn(0, datetime.now(UTC), 70.0, 0.0)])
            assert info.value.error == "session_closed" and info.value.field is None

    asyncio.run(body())
