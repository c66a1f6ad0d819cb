"""WebSocket fan-out across instances over LISTEN/NOTIFY (app/runtime/pg_broker.py): a frame published on
one instance reaches the other instance's subscribers of that session once, its own subscribers once
(no echo), large frames compressed, over-large ones delivered locally only. PostgreSQL only."""

from __future__ import annotations

import asyncio
import secrets
from typing import Any

from anyio import to_thread

from app.runtime.pg_broker import PostgresBroker, decode, encode
from tests import pg


def test_payloads_round_trip_and_compress() -> None:
    small = {"type": "ack", "seq": 3}
    assert decode(encode("o", "s", small) or "") == ("o", "s", small)
    big = {"type": "recommendation", "horizon": [{"step": i, "margin_mmhg": i * 0.25} for i in range(400)]}
    payload = encode("o", "s", big)
    assert payload is not None and payload[0] == "z" and decode(payload) == ("o", "s", big)
    assert encode("o", "s", {"noise": secrets.token_hex(8000)}) is None


def test_a_frame_reaches_the_other_instances_subscribers_once() -> None:
    pg.require_server()
    channel = f"rdss_test_{secrets.token_hex(4)}"
    a = PostgresBroker(pg.server_url(), channel=channel)
    b = PostgresBroker(pg.server_url(), channel=channel)
    a.start()
    b.start()
    frames: list[dict[str, Any]] = [
        {"type": "recommendation", "seq": 1, "recommendation": {"rate_ml_min": 12.5}},
        {"type": "recommendation", "seq": 2, "horizon": [{"step": i, "x": i / 7} for i in range(300)]},
        {"type": "alarm", "noise": secrets.token_hex(8000)},  # too large: instance a's subscribers only
    ]

    async def scenario() -> None:
        on_a, on_b, other_session = a.subscribe("ses_1"), b.subscribe("ses_1"), b.subscribe("ses_2")
        for frame in frames:
            await to_thread.run_sync(a.publish, "ses_1", frame)
        got_b = [await asyncio.wait_for(on_b.queue.get(), 10) for _ in range(2)]
        assert got_b == frames[:2]
        got_a = [await asyncio.wait_for(on_a.queue.get(), 10) for _ in range(3)]
        assert got_a == frames
        await asyncio.sleep(0.5)  # nothing else arrives: no echo of a's own frames, no third on b
        assert on_a.queue.empty() and on_b.queue.empty() and other_session.queue.empty()
        # and the other direction
        await to_thread.run_sync(b.publish, "ses_2", {"type": "ack", "seq": 9})
        assert await asyncio.wait_for(other_session.queue.get(), 10) == {"type": "ack", "seq": 9}

    try:
        asyncio.run(scenario())
        assert a.dropped == 1 and b.dropped == 0
    finally:
        a.close()
        b.close()
