"""The WebSocket client: auth first, 1008 refusal, reconnect with replay and no duplicates.

A small in-test server speaks the documented protocol (docs/API.md, "WebSocket") and can drop the
connection abruptly after a chosen number of frames, including between a reading's ack and its
recommendation, which is where a naive client loses or duplicates frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from websockets.asyncio.server import ServerConnection, serve

from clients.bedside.types import ReadingIn
from clients.stream import (
    AckFrame,
    AlarmFrame,
    ReadingRejected,
    RecommendationFrame,
    StreamAuthRefused,
    StreamClient,
    stream_url,
)

TOKEN = "device-token"
WARMUP = 3  # readings before the fake model recommends
T0 = datetime(2026, 12, 13, 9, 0, tzinfo=UTC)


def _rec(seq: int) -> dict[str, Any]:
    return {
        "id": f"rec_{seq}",
        "session_id": "ses_1",
        "after_seq": seq,
        "rate_ml_min": float(seq),
        "controller_rate_ml_min": float(seq),
        "controller": "sRBF-MPC",
        "mode": "advisory",
        "model_version": "uvae-ssm-test",
        "created_at": "2026-12-13T09:00:00Z",
        "min_margin_mmhg": 2.5,
        "constraint_enforced": True,
        "constraint_satisfied": True,
        "solver": {"status": "optimal", "message": "", "iterations": 3, "solve_ms": 1.0},
        "horizon": [],
        "reasons": [],
        "caps_bound": [],
        "quality_flags": [],
    }


def _alarm(seq: int) -> dict[str, Any]:
    return {
        "id": f"alm_{seq}",
        "session_id": "ses_1",
        "type": "predicted_floor_breach",
        "level": "warning",
        "message": "predicted MAP below floor",
        "after_seq": seq,
        "created_at": "2026-12-13T09:00:00Z",
        "acknowledged_by": None,
        "acknowledged_at": None,
        "silenced_until": None,
        "active": True,
    }


@dataclass
class FakeStreamServer:
    """The service's side of the protocol, in memory; ``drop_after`` aborts connections mid-stream."""

    drop_after: list[int] = field(default_factory=list)  # frames to send on connection i before aborting
    readings: dict[int, dict[str, Any]] = field(default_factory=dict)
    log: list[tuple[int, dict[str, Any]]] = field(default_factory=list)  # replayable frames by seq
    auths: list[dict[str, Any]] = field(default_factory=list)
    connections: int = 0
    ready_delay_s: float = 0.0  # a server too busy to answer the auth frame in time

    async def handler(self, ws: ServerConnection) -> None:
        index = self.connections
        self.connections += 1
        budget = self.drop_after[index] if index < len(self.drop_after) else None
        sent = 0

        async def send(frame: dict[str, Any]) -> None:
            nonlocal sent
            if budget is not None and sent >= budget:
                ws.transport.abort()  # an abrupt drop: no close frame
                raise ConnectionResetError
            await ws.send(json.dumps(frame))
            sent += 1

        try:
            first = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
        except (TimeoutError, ValueError):
            await ws.close(1008, "auth frame expected")
            return
        if first.get("type") != "auth" or first.get("token") != TOKEN:
            await ws.close(1008, "bad token")
            return
        self.auths.append(first)
        if self.ready_delay_s:
            await asyncio.sleep(self.ready_delay_s)
        last_seq = max(self.readings) if self.readings else None
        with contextlib.suppress(ConnectionResetError, Exception):
            await send(
                {
                    "type": "ready",
                    "session_id": "ses_1",
                    "last_seq": last_seq,
                    "mode": "advisory",
                    "model_version": "uvae-ssm-test",
                }
            )
            since = first.get("since_seq")
            if since is not None:
                for seq, frame in list(self.log):
                    if seq > since:
                        await send(frame)
            async for message in ws:
                await self._on_reading(json.loads(message), send)

    async def _on_reading(self, frame: dict[str, Any], send: Any) -> None:
        seq = frame["seq"]
        payload = {k: frame[k] for k in ("time", "map_mmhg", "delivered_rate_ml_min")}
        if seq in self.readings:
            if self.readings[seq] != payload:
                await send(
                    {
                        "type": "error",
                        "error": "seq_conflict",
                        "detail": "different payload",
                        "field": "seq",
                        "seq": seq,
                    }
                )
                return
            await send(
                {
                    "type": "ack",
                    "seq": seq,
                    "duplicate": True,
                    "status": self._status(),
                    "readings_needed": 0,
                    "quality_flags": [],
                }
            )
            return
        if self.readings and seq <= max(self.readings):
            await send(
                {
                    "type": "error",
                    "error": "seq_out_of_order",
                    "detail": "old seq",
                    "field": "seq",
                    "seq": seq,
                }
            )
            return
        # Like the service: reading, recommendation and alarm are committed before any frame goes out.
        self.readings[seq] = payload
        needed = max(0, WARMUP - len(self.readings))
        out = [
            {
                "type": "ack",
                "seq": seq,
                "duplicate": False,
                "status": self._status(),
                "readings_needed": needed,
                "quality_flags": [],
            }
        ]
        if needed == 0:
            out.append({"type": "recommendation", "seq": seq, "recommendation": _rec(seq)})
            if seq % 4 == 0:
                out.append({"type": "alarm", "seq": seq, "alarm": _alarm(seq)})
        self.log.extend((seq, frame) for frame in out[1:])
        for frame in out:
            await send(frame)

    def _status(self) -> str:
        return "ok" if len(self.readings) >= WARMUP else "warming_up"


def _reading(seq: int) -> ReadingIn:
    return ReadingIn(seq, T0 + timedelta(seconds=6 * seq), 70.0 + seq, 0.0)


async def _with_server(fake: FakeStreamServer, body: Any) -> Any:
    async with serve(fake.handler, "127.0.0.1", 0) as server:
        port = next(iter(server.sockets)).getsockname()[1]
        return await asyncio.wait_for(body(f"http://127.0.0.1:{port}"), 20.0)


def test_stream_url_maps_http_to_ws() -> None:
    assert stream_url("http://127.0.0.1:8000/", "ses_1") == "ws://127.0.0.1:8000/v1/sessions/ses_1/stream"
    assert stream_url("https://h/api", "s") == "wss://h/api/v1/sessions/s/stream"
    with pytest.raises(ValueError):
        stream_url("ftp://h", "s")


def test_bad_token_is_refused_with_1008_and_not_retried() -> None:
    fake = FakeStreamServer()

    async def body(url: str) -> None:
        with pytest.raises(StreamAuthRefused):
            await StreamClient(url, "ses_1", "wrong").start()

    asyncio.run(_with_server(fake, body))
    assert fake.connections == 1
    assert fake.auths == []


def test_no_ready_frame_in_time_is_a_connection_error() -> None:
    fake = FakeStreamServer(ready_delay_s=1.0)

    async def body(url: str) -> None:
        with pytest.raises(ConnectionError, match="no 'ready' frame"):
            await StreamClient(url, "ses_1", TOKEN, open_timeout_s=0.2).start()

    asyncio.run(_with_server(fake, body))


def test_submit_returns_ack_then_recommendation_after_warm_up() -> None:
    fake = FakeStreamServer()

    async def body(url: str) -> list[Any]:
        async with StreamClient(url, "ses_1", TOKEN) as stream:
            return [await stream.submit(_reading(seq)) for seq in range(5)]

    outcomes = asyncio.run(_with_server(fake, body))
    assert fake.auths[0] == {"type": "auth", "token": TOKEN, "since_seq": None}
    assert [o.ack.status for o in outcomes] == ["warming_up", "warming_up", "ok", "ok", "ok"]
    assert [o.recommendation is None for o in outcomes] == [True, True, False, False, False]
    assert [o.recommendation.after_seq for o in outcomes[2:]] == [2, 3, 4]


@pytest.mark.parametrize("drops", [[5], [6, 3], [2, 4, 7]])
def test_reconnect_replays_missed_frames_exactly_once(drops: list[int]) -> None:
    """Connections are aborted after a few frames (mid-reading too); every frame arrives exactly once."""
    fake = FakeStreamServer(drop_after=drops)
    n = 14

    async def body(url: str) -> tuple[list[Any], StreamClient, list[Any]]:
        stream = StreamClient(url, "ses_1", TOKEN, reconnect_initial_delay_s=0.01)
        await stream.start()
        queue = stream.subscribe()
        outcomes = [await stream.submit(_reading(seq), timeout_s=5.0) for seq in range(n)]
        await asyncio.sleep(0.05)
        await stream.close()
        frames = []
        while (frame := queue.get_nowait()) is not None:
            frames.append(frame)
        return frames, stream, outcomes

    frames, stream, outcomes = asyncio.run(_with_server(fake, body))
    assert stream.reconnects == len(drops)
    assert fake.connections == len(drops) + 1
    # The last reconnect resumed from what the client had already seen, not from scratch.
    assert fake.auths[-1]["since_seq"] is not None and fake.auths[-1]["since_seq"] >= WARMUP - 2
    recs = [f.seq for f in frames if isinstance(f, RecommendationFrame)]
    acks = [f.seq for f in frames if isinstance(f, AckFrame)]
    alarms = [f.alarm.id for f in frames if isinstance(f, AlarmFrame)]
    assert recs == list(range(WARMUP - 1, n))
    assert sorted(acks) == list(range(n)) and len(set(acks)) == len(acks)
    assert alarms == [f"alm_{s}" for s in range(WARMUP - 1, n) if s % 4 == 0]
    assert [o.recommendation.after_seq for o in outcomes[WARMUP - 1 :]] == list(range(WARMUP - 1, n))
    assert sorted(fake.readings) == list(range(n))  # resent readings were not stored twice
    assert stream.unacknowledged == []


def test_rejected_reading_raises_and_the_stream_stays_open() -> None:
    fake = FakeStreamServer()

    async def body(url: str) -> Any:
        async with StreamClient(url, "ses_1", TOKEN) as stream:
            await stream.submit(_reading(0))
            await stream.submit(_reading(1))
            with pytest.raises(ReadingRejected) as info:
                await stream.submit(ReadingIn(0, T0, 99.0, 0.0))  # same seq, other payload
            later = await stream.submit(_reading(2))
            return info.value, later

    rejected, later = asyncio.run(_with_server(fake, body))
    assert rejected.frame.error == "seq_conflict"
    assert later.ack.seq == 2 and later.recommendation is not None
