"""The bedside client retries exactly the safe calls (reads, idempotent readings) with back-off."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime

import httpx
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from clients.bedside import (
    AsyncBedsideClient,
    BedsideClient,
    InvalidRequest,
    ReadingIn,
    RetryPolicy,
    ServerError,
    TransportError,
)
from clients.bedside.cli import app as bedside_cli
from tests.conftest import new_session

URL = "http://rdss.test"
INGEST = {
    "accepted": 1, "duplicates": 0, "last_seq": 0, "status": "warming_up", "readings_needed": 19,
    "readings": [{"seq": 0, "duplicate": False, "quality_flags": []}], "recommendation": None,
}  # fmt: skip
READING = ReadingIn(0, datetime(2026, 12, 13, 9, 0, tzinfo=UTC), 72.4, 0.0)


def error(status: int, code: str, **headers: str) -> httpx.Response:
    return httpx.Response(status, json={"error": code, "detail": code, "field": None}, headers=headers)


class Script:
    """A transport answering from a list: an httpx.Response or an exception per request."""

    def __init__(self, *answers: httpx.Response | Exception) -> None:
        self.answers, self.requests = list(answers), []  # type: ignore[var-annotated]

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer


def policy(waits: list[float], attempts: int = 4) -> RetryPolicy:
    return RetryPolicy(attempts=attempts, initial_s=0.1, max_wait_s=2.0, sleep=waits.append)


def client(script: Script, waits: list[float], attempts: int = 4) -> BedsideClient:
    return BedsideClient(URL, "tok", transport=httpx.MockTransport(script), retry=policy(waits, attempts))


def test_readings_are_retried_after_lost_connections_and_503() -> None:
    lost = httpx.ConnectError("connection refused")
    script = Script(lost, error(503, "not_ready"), httpx.Response(200, json=INGEST))
    waits: list[float] = []
    with client(script, waits) as c:
        result = c.post_readings("ses_1", [READING])
    assert result.accepted == 1 and len(script.requests) == 3 and len(waits) == 2
    assert len({r.content for r in script.requests}) == 1, "the same batch every time"
    assert 0.0 < waits[0] <= 2.0 and all(w <= 2.0 for w in waits)


def test_retry_after_of_a_429_is_honoured() -> None:
    script = Script(error(429, "rate_limited", **{"Retry-After": "1.5"}), httpx.Response(200, json=INGEST))
    waits: list[float] = []
    with client(script, waits) as c:
        c.post_readings("ses_1", [READING])
    assert waits and waits[0] >= 1.5


def test_unsafe_writes_and_permanent_errors_are_not_retried() -> None:
    waits: list[float] = []
    infusion = Script(error(503, "not_ready"))
    with client(infusion, waits) as c, pytest.raises(ServerError):
        c.record_infusion("ses_1", 20.0, by="nurse")  # no idempotency key: a retry could enact it twice
    assert len(infusion.requests) == 1
    for answer, exc in (
        (error(500, "internal_error"), ServerError),
        (error(422, "validation_error"), InvalidRequest),
    ):
        script = Script(answer)
        with client(script, waits) as c, pytest.raises(exc):
            c.post_readings("ses_1", [READING])
        assert len(script.requests) == 1
    assert waits == []


def test_attempts_run_out_with_the_last_error() -> None:
    script = Script(*(httpx.ReadTimeout("slow") for _ in range(3)))
    waits: list[float] = []
    with client(script, waits, attempts=3) as c, pytest.raises(TransportError, match="no answer in time"):
        c.get_session("ses_1")
    assert len(script.requests) == 3 and len(waits) == 2


def test_no_policy_means_one_attempt() -> None:
    script = Script(error(503, "not_ready"))
    with BedsideClient(URL, "tok", transport=httpx.MockTransport(script)) as c, pytest.raises(ServerError):
        c.get_session("ses_1")
    assert len(script.requests) == 1


def test_async_client_retries_readings() -> None:
    script = Script(httpx.ConnectError("reset"), httpx.Response(200, json=INGEST))
    slept: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        slept.append(seconds)

    async def run() -> int:
        retry = RetryPolicy(attempts=3, initial_s=0.1, max_wait_s=1.0, async_sleep=fake_sleep)
        async with AsyncBedsideClient(URL, "tok", transport=httpx.MockTransport(script), retry=retry) as c:
            return (await c.post_readings("ses_1", [READING])).accepted

    assert asyncio.run(run()) == 1 and len(script.requests) == 2 and len(slept) == 1


class LoseFirstAnswer(httpx.BaseTransport):
    """Delivers the first readings request to the service, then drops its answer (a read timeout)."""

    def __init__(self, inner: httpx.BaseTransport) -> None:
        self.inner, self.dropped = inner, 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.url.path.endswith("/readings") and request.method == "POST" and not self.dropped:
            self.dropped += 1
            response.read()
            raise httpx.ReadTimeout("answer lost", request=request)
        return response


def test_a_retried_batch_whose_answer_was_lost_is_stored_once(
    client: TestClient, admin: dict[str, str]
) -> None:
    session_id = new_session(client, admin)["id"]
    token = admin["Authorization"].split(" ", 1)[1]
    lossy = LoseFirstAnswer(client._transport)
    waits: list[float] = []
    with BedsideClient("http://testserver", token, transport=lossy, retry=policy(waits)) as bedside:
        now = datetime.now(UTC)
        result = bedside.post_readings(
            session_id, [ReadingIn(0, now, 72.4, 0.0), ReadingIn(1, now, 72.9, 0.0)]
        )
    assert lossy.dropped == 1 and len(waits) == 1
    assert result.accepted == 0 and result.duplicates == 2, "the retry found the batch already stored"
    stored = client.get(f"/v1/sessions/{session_id}/readings", headers=admin).json()["items"]
    assert [r["seq"] for r in stored] == [0, 1]


def test_help_says_what_is_retried() -> None:
    out = CliRunner().invoke(bedside_cli, ["--help"], terminal_width=200)
    assert out.exit_code == 0
    text = " ".join(out.output.split())
    assert "--retries" in text and "idempotent by seq" in text and "Retry-After" in text
    assert "infusions" in text and "sent once" in text
