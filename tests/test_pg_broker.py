"""WebSocket fan-out across instances over LISTEN/NOTIFY (app/runtime/pg_broker.py): a frame published on
one instance reaches the other instance's subscribers of that session once, its own subscribers once
(no echo), large frames compressed, over-large ones delivered locally only. PostgreSQL only."""

from __future__ import annotations

import asyncio
import secrets
import time
from pathlib import Path

from anyio import to_thread

from app.runtime.pg_broker import PostgresBroker, decode, decode_header, encode
from app.schemas.stream import AckFrame, ErrorFrame, ServerFrame
from tests import pg


def _ack(seq: int) -> AckFrame:
    return AckFrame(seq=seq, duplicate=False, status="ok", readings_needed=0, quality_flags=[])


def _error(detail: str, seq: int | None = None) -> ErrorFrame:
    return ErrorFrame(error="test", detail=detail, seq=seq)


def test_payloads_round_trip_and_compress() -> None:
    small = _ack(3)
    assert decode(encode("o", "s", small) or "") == ("o", "s", small)
    big = _error(" ".join(f"step {i} margin {i * 0.25} mmHg" for i in range(400)))
    payload = encode("o", "s", big)
    assert payload is not None and payload[0] == "z" and decode(payload) == ("o", "s", big)
    assert encode("o", "s", _error(secrets.token_hex(8000))) is None


def test_the_header_names_the_session_without_parsing_the_frame() -> None:
    payload = encode("origin1", "ses_7", _ack(4), previous_seq=3) or ""
    assert decode_header(payload)[:3] == ("origin1", "ses_7", 3)
    assert decode_header(encode("o", "ses_8", _ack(5)) or "")[:3] == ("o", "ses_8", None)
    # a receiver reads the header only: a body it never parses cannot break it
    assert decode_header("jo\nses_9\n\n{not json")[:3] == ("o", "ses_9", None)


def test_publish_queues_and_returns_while_the_database_does_not_answer() -> None:
    """The NOTIFY is off the request path: an ingest thread never waits for an unreachable database;
    the frames it could not send are counted, its own subscribers still get them."""
    broker = PostgresBroker("postgresql+psycopg://nobody@127.0.0.1:1/none", reconnect_s=0.1)
    broker.start(timeout_s=0.2)

    async def scenario() -> None:
        local = broker.subscribe("ses_1")
        started = time.monotonic()
        for seq in range(50):
            broker.publish("ses_1", _ack(seq))
        assert time.monotonic() - started < 0.5
        assert [(await asyncio.wait_for(local.queue.get(), 5)).frame.seq for _ in range(50)] == list(
            range(50)
        )

    try:
        asyncio.run(scenario())
        deadline = time.monotonic() + 10
        while broker.dropped < 50 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert broker.dropped == 50 and broker.pending() == 0
    finally:
        broker.close()


def test_a_frame_reaches_the_other_instances_subscribers_once() -> None:
    pg.require_server()
    channel = f"rdss_test_{secrets.token_hex(4)}"
    a = PostgresBroker(pg.server_url(), channel=channel)
    b = PostgresBroker(pg.server_url(), channel=channel)
    a.start()
    b.start()
    frames: list[ServerFrame] = [
        _ack(1),
        _error(" ".join(f"step {i} x {i / 7:.4f}" for i in range(300)), seq=2),  # compressed
        _error(secrets.token_hex(8000)),  # too large: instance a's subscribers only
    ]

    async def scenario() -> None:
        on_a, on_b, other_session = a.subscribe("ses_1"), b.subscribe("ses_1"), b.subscribe("ses_2")
        for frame in frames:
            await to_thread.run_sync(a.publish, "ses_1", frame)
        got_b = [(await asyncio.wait_for(on_b.queue.get(), 10)).frame for _ in range(2)]
        assert got_b == frames[:2]
        got_a = [(await asyncio.wait_for(on_a.queue.get(), 10)).frame for _ in range(3)]
        assert got_a == frames
        await asyncio.sleep(0.5)  # nothing else arrives: no echo of a's own frames, no third on b
        assert on_a.queue.empty() and on_b.queue.empty() and other_session.queue.empty()
        # and the other direction
        await to_thread.run_sync(b.publish, "ses_2", _ack(9))
        assert (await asyncio.wait_for(other_session.queue.get(), 10)).frame == _ack(9)

    try:
        asyncio.run(scenario())
        assert a.dropped == 1 and b.dropped == 0
        # b has no socket for a third session: a's frame for it is dropped unread there
        skipped = b.skipped
        a.publish("ses_3", _ack(1))
        deadline = time.monotonic() + 10
        while b.skipped == skipped and time.monotonic() < deadline:
            time.sleep(0.02)
        assert b.skipped == skipped + 1
    finally:
        a.close()
        b.close()


def test_a_websocket_on_one_instance_sees_readings_ingested_on_another(
    pg_template: pg.Template, tmp_path: Path
) -> None:
    """RDSS_WS_FANOUT=postgres: instance b's WebSocket gets the recommendation instance a computed."""
    from datetime import timedelta

    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.runtime.clock import ManualClock
    from app.settings import Settings
    from tests.conftest import T0, bearer, new_session, post, reading

    clock = ManualClock(T0)
    with pg_template.database() as url:

        def instance(name: str) -> TestClient:
            settings = Settings(
                data_dir=tmp_path / name,
                database_url=url,
                instance_id=name,
                ws_fanout="postgres",
                compute_workers=1,
                solve_timeout_s=120.0,
            )
            return TestClient(create_app(settings, clock=clock))

        with instance("a") as a:
            admin = bearer((tmp_path / "a" / "admin-token").read_text().strip())
            s = new_session(a, admin, fine_tune={"enabled": False})
            with instance("b") as b, b.websocket_connect(f"/v1/sessions/{s['id']}/stream") as ws:
                ws.send_json({"type": "auth", "token": admin["Authorization"].split()[1]})
                assert ws.receive_json()["type"] == "ready"
                clock.set(T0 + timedelta(seconds=6 * 19))
                body = post(a, s["id"], admin, [reading(i, 70.0 + i % 3) for i in range(20)]).json()
                assert body["status"] == "ok"
                frame = ws.receive_json()
                assert frame["type"] == "recommendation" and frame["seq"] == 19
                assert frame["recommendation"]["rate_ml_min"] == body["recommendation"]["rate_ml_min"]
