"""Issue 12, robustness items 9, 10, 14 over the WebSocket: bad frames get error frames, a revoked token
closes an open stream (1008), the replay is paged and a slow consumer is closed with 1013 too_slow."""

from __future__ import annotations

import base64
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.db import repositories
from app.main import create_app
from app.runtime.clock import ManualClock
from app.schemas import examples as ex
from app.schemas.recommendations import RecommendationOut
from app.schemas.stream import RecommendationFrame
from app.settings import Settings
from tests.conftest import T0, bearer, new_session, new_token, post, reading, wait_until
from tests.test_durability import free_port


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "var",
        compute_workers=1,
        fine_tune_epochs_cap=1,
        solve_timeout_s=120.0,
        ws_token_recheck_s=0.2,
        ws_replay_page=3,
    )


def url(session_id: str) -> str:
    return f"/v1/sessions/{session_id}/stream"


def token_of(headers: dict[str, str]) -> str:
    return headers["Authorization"].split()[1]


def auth(ws: Any, headers: dict[str, str], since_seq: int | None = None) -> None:
    ws.send_json({"type": "auth", "token": token_of(headers), "since_seq": since_seq})
    assert ws.receive_json()["type"] == "ready"


# --- item 9 ---------------------------------------------------------------------------------------------


def test_binary_and_deeply_nested_frames_get_an_error_frame_and_the_stream_stays_open(
    client: TestClient, admin: dict[str, str]
) -> None:
    s = new_session(client, admin)
    with client.websocket_connect(url(s["id"])) as ws:
        auth(ws, admin)
        ws.send_bytes(b'{"type": "reading"}')
        assert ws.receive_json()["error"] == "bad_request"
        ws.send_text("[" * 200_00 + "]" * 200_00)
        nested = ws.receive_json()
        assert nested["type"] == "error" and nested["error"] in ("validation_error", "bad_request")
        ws.send_text('{"a":' * 5000 + "1" + "}" * 5000)
        assert ws.receive_json()["type"] == "error"
        ws.send_json({"type": "reading", **reading(0), "time": "9999-12-31T23:59:59-01:00"})  # item 8
        out_of_range = ws.receive_json()
        assert out_of_range["error"] == "validation_error" and out_of_range["field"] == "time"
        ws.send_json({"type": "reading", **reading(0)})
        ack = ws.receive_json()
        assert ack["type"] == "ack" and ack["seq"] == 0 and ack["quality_flags"] == []


def test_a_binary_auth_frame_is_refused_with_1008(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_bytes(b"\x00\x01")
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1008


# --- item 10 --------------------------------------------------------------------------------------------


def _token_id(client: TestClient, admin: dict[str, str], label: str) -> str:
    items = client.get("/v1/tokens", headers=admin).json()["items"]
    return next(t["id"] for t in reversed(items) if t["label"] == label)


def test_a_revoked_token_closes_the_open_stream_on_its_next_frame(
    client: TestClient, admin: dict[str, str]
) -> None:
    s = new_session(client, admin)
    device = new_token(client, admin, "device", s["id"])
    with client.websocket_connect(url(s["id"])) as ws:
        auth(ws, device)
        ws.send_json({"type": "reading", **reading(0)})
        assert ws.receive_json()["type"] == "ack"
        assert (
            client.delete(f"/v1/tokens/{_token_id(client, admin, 'test device')}", headers=admin).status_code
            == 204
        )
        ws.send_json({"type": "reading", **reading(1)})
        with pytest.raises(WebSocketDisconnect) as closed:
            while True:
                assert ws.receive_json()["type"] != "ack"
    assert closed.value.code == 1008
    stored = client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"]
    assert [r["seq"] for r in stored] == [0]  # the frame after the revocation was not ingested


def test_a_revoked_token_closes_a_listen_only_stream(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    device = new_token(client, admin, "device", s["id"])
    with client.websocket_connect(url(s["id"])) as ws:
        auth(ws, device)
        assert (
            client.delete(f"/v1/tokens/{_token_id(client, admin, 'test device')}", headers=admin).status_code
            == 204
        )
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()  # nothing sent: the periodic re-check (0.2 s here) closes it
    assert closed.value.code == 1008


# --- item 14 --------------------------------------------------------------------------------------------


def test_replay_is_read_in_bounded_pages_in_order_without_duplicates(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 19))
    assert post(client, s["id"], admin, [reading(i, 70.0 + i % 3) for i in range(20)]).status_code == 200
    for seq in range(20, 28):
        clock.set(T0 + timedelta(seconds=6 * seq))
        assert post(client, s["id"], admin, [reading(seq, 70.0 + seq % 3)]).status_code == 200
    limits: list[int] = []
    real = repositories.recommendations_page

    def spy(db: Any, session_id: str, since_seq: int, limit: int) -> Any:
        limits.append(limit)
        return real(db, session_id, since_seq, limit)

    monkeypatch.setattr(repositories, "recommendations_page", spy)
    with client.websocket_connect(url(s["id"])) as ws:
        auth(ws, admin, since_seq=-1)
        seqs = []
        while len(seqs) < 9:
            frame = ws.receive_json()
            if frame["type"] == "recommendation":
                seqs.append(frame["seq"])
    assert seqs == list(range(19, 28))
    assert limits and max(limits) == 3 and len(limits) >= 4  # 9 recommendations in pages of 3


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[tuple[str, Any]]:
    settings = Settings(
        data_dir=tmp_path / "var", compute_workers=1, ws_send_timeout_s=1.0, ws_queue_frames=8
    )
    app = create_app(settings)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    assert wait_until(lambda: server.started, timeout_s=60)
    try:
        yield f"127.0.0.1:{port}", app
    finally:
        server.should_exit = True
        thread.join(timeout=30)


class RawWebSocket:
    """A client that really stops reading: a plain socket with a small receive buffer (a client library
    would keep reading into its own buffers, and the kernel autotunes loopback buffers up to 32 MB)."""

    def __init__(self, address: str, path: str) -> None:
        host, port = address.split(":")
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32768)
        self.sock.connect((host, int(port)))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: {address}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            self.buffer += self.sock.recv(4096)
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        n = len(data)
        header = bytes([0x81]) + (
            bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big")
        )
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def read_all(self, timeout_s: float) -> list[tuple[int, bytes]]:
        """Every frame (opcode, payload) until the server closes the TCP connection."""
        self.sock.settimeout(timeout_s)
        while True:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                break
            self.buffer += chunk
        frames, data = [], self.buffer
        while len(data) >= 2:
            opcode, n, at = data[0] & 0x0F, data[1] & 0x7F, 2
            if n == 126:
                n, at = int.from_bytes(data[2:4], "big"), 4
            elif n == 127:
                n, at = int.from_bytes(data[2:10], "big"), 10
            frames.append((opcode, data[at : at + n]))
            data = data[at + n :]
        return frames


@pytest.mark.timeout(120)
def test_a_client_that_stops_reading_is_closed_1013_too_slow(live_server: tuple[str, Any]) -> None:
    import httpx

    address, app = live_server
    ctx = app.state.ctx
    admin = bearer(ctx.settings.admin_token_file.read_text().strip())
    session = httpx.post(
        f"http://{address}/v1/sessions", json={"patient_label": "slow", "weight_kg": 40}, headers=admin
    ).json()
    ws = RawWebSocket(address, f"/v1/sessions/{session['id']}/stream")
    ws.send_text(json.dumps({"type": "auth", "token": token_of(admin), "since_seq": None}))
    time.sleep(0.5)
    # The client reads nothing more; the server keeps publishing ~60 KB frames (distinct ids).
    pad = "p" * 60_000
    for i in range(400):
        padded = {**ex.RECOMMENDATION, "id": f"rec_{i}", "reasons": [{"code": "pad", "level": "info", "message": pad}]}
        ctx.broker.publish(
            session["id"], RecommendationFrame(seq=i, recommendation=RecommendationOut.model_validate(padded))
        )
        time.sleep(0.005)
    assert httpx.get(f"http://{address}/healthz", timeout=5).status_code == 200  # the loop is not stuck
    frames = ws.read_all(timeout_s=30)  # reading again lets the error and close frames through
    texts = [json.loads(p) for op, p in frames if op == 1]
    closes = [p for op, p in frames if op == 8]
    assert texts[0]["type"] == "ready"
    assert len(texts) < 200, len(texts)  # it was cut off, not fed everything
    assert closes, "no close frame"
    assert int.from_bytes(closes[0][:2], "big") == 1013 and closes[0][2:] == b"too_slow"
    assert texts[-1]["error"] == "too_slow"
