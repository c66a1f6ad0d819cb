"""The bedside client's failover: several service instances tried in order when one cannot be reached
(clients.bedside.retry.Failover). Two fake servers behind one mock transport, told apart by host."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime

import httpx
import pytest
from typer.testing import CliRunner

from clients.bedside import (
    AsyncBedsideClient,
    BedsideClient,
    ConnectFailed,
    Failover,
    ReadingIn,
    RetryPolicy,
    ServerError,
    TransportError,
)
from clients.bedside import cli as bedside_cli
from tests.test_clients_retry import INGEST

A, B, C = "http://a.rdss.test", "http://b.rdss.test:8001", "http://c.rdss.test"
READING = ReadingIn(0, datetime(2026, 12, 13, 9, 0, tzinfo=UTC), 72.4, 0.0)
INFUSION = {
    "id": "inf_1", "session_id": "ses_1", "rate_ml_min": 20.0, "started_at": "2026-12-13T09:00:00Z",
    "by": "nurse", "recommendation_id": None, "token_id": "tok_1", "created_at": "2026-12-13T09:00:00Z",
}  # fmt: skip


class Servers:
    """Per host: "down" (connection refused), "drop" (the request arrives, the answer is lost), "503",
    or up (answers 200 with ``body``); every request seen is kept as (host, method, path)."""

    def __init__(self, body: object, **state: str) -> None:
        self.body, self.state, self.seen = body, state, []  # type: ignore[var-annotated]

    def __call__(self, request: httpx.Request) -> httpx.Response:
        host = request.url.host.split(".")[0]
        self.seen.append((host, request.method, request.url.path))
        state = self.state.get(host, "up")
        if state == "down":
            raise httpx.ConnectError("connection refused", request=request)
        if state == "drop":
            raise httpx.ReadError("connection reset by peer", request=request)
        if state == "503":
            return httpx.Response(503, json={"error": "not_ready", "detail": "starting", "field": None})
        return httpx.Response(200, json=self.body)

    def hosts(self) -> list[str]:
        return [h for h, _, _ in self.seen]


def bedside(servers: Servers, retry: RetryPolicy | None = None) -> BedsideClient:
    return BedsideClient(A, "tok", transport=httpx.MockTransport(servers), fallback_urls=[B, C], retry=retry)


def test_a_server_that_cannot_be_reached_is_skipped_and_the_next_one_kept() -> None:
    servers = Servers(INGEST, a="down")
    with bedside(servers) as client:
        assert client.post_readings("ses_1", [READING]).accepted == 1
        assert client.failover is not None and client.failover.current == B
        client.post_readings("ses_1", [READING])  # sticky: b first now, a is not tried again
    assert servers.hosts() == ["a", "b", "b"]
    assert servers.seen[1] == ("b", "POST", "/v1/sessions/ses_1/readings")


def test_any_call_moves_on_when_no_connection_was_made_but_only_safe_ones_after_a_broken_one() -> None:
    servers = Servers(INFUSION, a="down")
    with bedside(servers) as client:  # refused: the infusion never reached a, b may record it
        assert client.record_infusion("ses_1", 20.0, by="nurse").rate_ml_min == 20.0
    assert servers.hosts() == ["a", "b"]
    servers = Servers(INFUSION, a="drop")
    with bedside(servers) as client, pytest.raises(TransportError) as info:
        client.record_infusion("ses_1", 20.0, by="nurse")  # a may have recorded it: not sent again
    assert not isinstance(info.value, ConnectFailed) and servers.hosts() == ["a"]
    servers = Servers(INGEST, a="drop")
    with bedside(servers) as client:  # readings are idempotent by seq: safe to send to b
        assert client.post_readings("ses_1", [READING]).accepted == 1
    assert servers.hosts() == ["a", "b"]


def test_an_answer_is_final_and_all_servers_down_raises_the_last_error() -> None:
    servers = Servers(INGEST, a="503")
    with bedside(servers) as client, pytest.raises(ServerError):
        client.post_readings("ses_1", [READING])  # a answered: its 503 is the RetryPolicy's business
    assert servers.hosts() == ["a"]
    servers = Servers(INGEST, a="down", b="down", c="down")
    with bedside(servers) as client, pytest.raises(ConnectFailed, match="no connection"):
        client.get_session("ses_1")
    assert servers.hosts() == ["a", "b", "c"]


def test_the_retry_policy_runs_the_round_again_from_the_current_server() -> None:
    servers = Servers(INGEST, a="down", b="down", c="down")
    waits: list[float] = []

    def revive(attempt: int, error: BaseException, wait_s: float) -> None:
        servers.state["c"] = "up"  # c comes up while the client waits

    retry = RetryPolicy(attempts=3, initial_s=0.1, max_wait_s=1.0, sleep=waits.append, on_retry=revive)
    with bedside(servers, retry) as client:
        assert client.post_readings("ses_1", [READING]).accepted == 1
        assert client.failover is not None and client.failover.current == C
    assert servers.hosts() == ["a", "b", "c", "a", "b", "c"] and len(waits) == 1


def test_the_async_client_fails_over_too() -> None:
    servers = Servers(INGEST, a="down")

    async def run() -> tuple[int, str]:
        async with AsyncBedsideClient(A, "tok", transport=httpx.MockTransport(servers), fallback_urls=[B]) as c:
            accepted = (await c.post_readings("ses_1", [READING])).accepted
            assert c.failover is not None
            return accepted, c.failover.current

    assert asyncio.run(run()) == (1, B) and servers.hosts() == ["a", "b"]


def test_failover_urls_are_checked_and_told() -> None:
    with pytest.raises(ValueError, match="at least one"):
        Failover([])
    with pytest.raises(ValueError, match="http"):
        Failover([A, "b.rdss.test"])
    told: list[tuple[str, str]] = []
    failover = Failover([A + "/", B], on_switch=lambda old, new, exc: told.append((old, new)))
    assert failover.urls == (A, B) and failover.order() == [A, B]

    def send(url: str) -> str:
        if url == A:
            raise ConnectFailed("refused")
        return url

    assert failover.call(send, retry_safe=False) == B and told == [(A, B)] and failover.order() == [B, A]
    with pytest.raises(ValueError, match="http_client"):
        BedsideClient(A, "tok", http_client=httpx.Client(), fallback_urls=[B])


def test_the_terminal_program_takes_several_urls(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple[str, list[str]]] = []

    class Recorded(Exception):
        pass

    def record(url: str, token: str | None, **kwargs: object) -> BedsideClient:
        seen.append((url, list(kwargs["fallback_urls"])))  # type: ignore[call-overload]
        raise Recorded

    monkeypatch.setattr(bedside_cli, "BedsideClient", record)
    runner = CliRunner()
    out = runner.invoke(bedside_cli.app, ["--url", f"{A}, {B}", "--token", "t", "show", "ses_1"])
    assert isinstance(out.exception, Recorded) and seen == [(A, [B])], out.output
    out = runner.invoke(bedside_cli.app, ["--url", f"{A},b.rdss.test", "--token", "t", "show", "ses_1"])
    assert out.exit_code != 0 and "must start with http" in out.output and len(seen) == 1
