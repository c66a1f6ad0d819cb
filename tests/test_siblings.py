"""The worker fan-out (app/runtime/siblings.py) in one process: two brokers on one directory stand for
two workers of `serve --workers N` (tests/test_workers.py runs the real thing)."""

from __future__ import annotations

import asyncio
import secrets
import socket
from pathlib import Path

from anyio import to_thread

from app.runtime.broker import Delivery
from app.runtime.siblings import SiblingBroker
from app.schemas.stream import AckFrame, ErrorFrame


def _ack(seq: int) -> AckFrame:
    return AckFrame(seq=seq, duplicate=False, status="ok", readings_needed=0, quality_flags=[])


def test_frames_reach_the_sibling_once_with_their_previous_seq_and_signals_run_its_handler(
    tmp_path: Path,
) -> None:
    a, b = SiblingBroker(tmp_path, "a"), SiblingBroker(tmp_path, "b")
    a.start()
    b.start()
    revoked: list[str] = []
    b.on_signal("tokens.revoked", lambda: revoked.append("b"))

    async def scenario() -> None:
        on_a, on_b, other = a.subscribe("ses_1"), b.subscribe("ses_1"), b.subscribe("ses_2")
        await to_thread.run_sync(lambda: a.publish("ses_1", _ack(1), 7))
        await to_thread.run_sync(lambda: a.publish("ses_1", _ack(2)))
        assert [await asyncio.wait_for(on_b.queue.get(), 5) for _ in range(2)] == [
            Delivery(_ack(1), 7),
            Delivery(_ack(2), None),
        ]
        assert [await asyncio.wait_for(on_a.queue.get(), 5) for _ in range(2)] == [
            Delivery(_ack(1), 7),
            Delivery(_ack(2), None),
        ]
        await asyncio.sleep(0.3)  # no echo of a's own frames, nothing for another session
        assert on_a.queue.empty() and on_b.queue.empty() and other.queue.empty()
        await to_thread.run_sync(lambda: a.signal_siblings("tokens.revoked"))
        for _ in range(50):
            if revoked:
                break
            await asyncio.sleep(0.02)

    try:
        asyncio.run(scenario())
        assert revoked == ["b"]
        assert a.dropped == 0
    finally:
        a.close()
        b.close()
    assert not list(tmp_path.glob("*.sock"))  # each removes its socket when it stops


def test_a_dead_siblings_socket_is_removed_and_a_too_large_frame_stays_local(tmp_path: Path) -> None:
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    dead.bind(str(tmp_path / "gone.sock"))
    dead.close()  # its file stays, nobody reads it: a worker that exited
    a = SiblingBroker(tmp_path, "a")
    a.start()
    try:
        a.publish("ses_1", _ack(1))
        assert not (tmp_path / "gone.sock").exists()
        b = SiblingBroker(tmp_path, "b")
        b.start()
        try:
            a.publish("ses_1", ErrorFrame(error="x", detail=secrets.token_hex(150_000)))  # 300 kB
            assert a.dropped == 1
        finally:
            b.close()
    finally:
        a.close()
