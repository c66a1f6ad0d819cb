"""WebSocket stream: auth-first (else 1008), typed frames, ack by seq, replay on reconnect without duplicates."""

from __future__ import annotations

from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.runtime.clock import ManualClock
from tests.conftest import T0, new_session, new_token, post, reading


def url(session_id: str) -> str:
    return f"/v1/sessions/{session_id}/stream"


def token_of(headers: dict[str, str]) -> str:
    return headers["Authorization"].split()[1]


@pytest.mark.parametrize(
    "first",
    [
        {"type": "reading", "seq": 0},
        {"type": "auth", "token": "wrong"},
        {"type": "auth"},
        {"type": "auth", "token": "x", "extra": 1},
    ],
)
def test_the_first_frame_must_authenticate(client: TestClient, admin: dict[str, str], first: dict) -> None:
    s = new_session(client, admin)
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json(first)
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1008


def test_another_sessions_device_is_refused(client: TestClient, admin: dict[str, str]) -> None:
    mine, other = new_session(client, admin), new_session(client, admin)
    device = new_token(client, admin, "device", mine["id"])
    with client.websocket_connect(url(other["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(device)})
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1008


def test_readings_are_acked_and_recommendations_pushed(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    device = new_token(client, admin, "device", s["id"])
    clock.set(T0 + timedelta(seconds=6 * 18))
    post(client, s["id"], admin, [reading(i, 70.0 + i % 3) for i in range(19)])
    clock.set(T0 + timedelta(seconds=6 * 19))
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(device)})
        ready = ws.receive_json()
        assert ready["type"] == "ready" and ready["last_seq"] == 18 and ready["mode"] == "advisory"
        ws.send_json({"type": "reading", **reading(19, 71.0)})
        frames = [ws.receive_json(), ws.receive_json()]
        by_type = {f["type"]: f for f in frames}
        assert by_type["ack"]["seq"] == 19 and by_type["ack"]["status"] == "ok"
        assert by_type["ack"]["duplicate"] is False
        assert by_type["recommendation"]["seq"] == 19
        assert by_type["recommendation"]["recommendation"]["after_seq"] == 19
        # bad frames get an error frame and the connection stays usable
        ws.send_json({"type": "reading", **reading(20), "map_mmhg": 1000})
        error = ws.receive_json()
        assert error["type"] == "error" and error["field"] == "map_mmhg" and error["seq"] == 20
        ws.send_json({"type": "reading", **reading(5, 10.0)})
        conflict = ws.receive_json()
        assert conflict["type"] == "error" and conflict["error"] == "seq_conflict"
        ws.send_text("not json")
        assert ws.receive_json()["type"] == "error"
        ws.send_json({"type": "reading", **reading(19, 71.0)})  # a resend: acknowledged as a duplicate
        dup = ws.receive_json()
        assert dup["type"] == "ack" and dup["duplicate"] is True
    stored = client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"]
    assert [r["seq"] for r in stored] == list(range(20))


def test_a_readings_frame_is_one_batch_with_an_ack_per_reading(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    """The encoder window in one frame: one ack per reading in seq order and the recommendation after
    the last; a batch with one bad reading is refused whole (one error frame, nothing stored)."""
    s = new_session(client, admin)
    device = new_token(client, admin, "device", s["id"])
    clock.set(T0 + timedelta(seconds=6 * 19))
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(device)})
        assert ws.receive_json()["type"] == "ready"
        bad = [reading(i, 70.0) for i in range(20)]
        bad[7] = {**bad[7], "map_mmhg": 1000}
        ws.send_json({"type": "readings", "readings": bad})
        error = ws.receive_json()
        assert error["type"] == "error" and error["field"] == "readings.7.map_mmhg", error
        assert client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"] == []
        ws.send_json({"type": "readings", "readings": [reading(i, 70.0 + i % 3) for i in range(20)]})
        got = [ws.receive_json() for _ in range(21)]
        acks = [f for f in got if f["type"] == "ack"]
        assert [a["seq"] for a in acks] == list(range(20))
        assert acks[-1]["status"] == "ok" and not any(a["duplicate"] for a in acks)
        (rec,) = [f for f in got if f["type"] == "recommendation"]
        assert rec["seq"] == 19
        ws.send_json({"type": "readings", "readings": [reading(18, 70.0), reading(19, 71.0)]})  # repeats
        again = [ws.receive_json(), ws.receive_json()]
        assert [(f["seq"], f["duplicate"]) for f in again] == [(18, True), (19, True)]
        ws.send_json({"type": "readings", "readings": []})
        assert ws.receive_json()["field"] == "readings"
    stored = client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"]
    assert [r["seq"] for r in stored] == list(range(20))


def test_http_readings_are_pushed_and_reconnect_replays_without_duplicates(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 19))
    post(client, s["id"], admin, [reading(i, 70.0 + i % 3) for i in range(20)])
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(admin), "since_seq": None})
        assert ws.receive_json()["type"] == "ready"
        clock.set(T0 + timedelta(seconds=6 * 20))
        post(client, s["id"], admin, [reading(20, 72.0)])
        pushed = ws.receive_json()
        assert pushed["type"] == "recommendation" and pushed["seq"] == 20
    for seq in (21, 22):
        clock.set(T0 + timedelta(seconds=6 * seq))
        post(client, s["id"], admin, [reading(seq, 71.0 + seq % 2)])
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(admin), "since_seq": 20})
        assert ws.receive_json()["type"] == "ready"
        replayed = [ws.receive_json(), ws.receive_json()]
        assert [f["seq"] for f in replayed if f["type"] == "recommendation"] == [21, 22]
        clock.set(T0 + timedelta(seconds=6 * 23))
        post(client, s["id"], admin, [reading(23, 70.0)])
        live = ws.receive_json()
        assert live["type"] == "recommendation" and live["seq"] == 23  # the next frame, no repeat of 21/22


def test_a_stopped_stream_pushes_the_stale_alarm_with_the_fallback(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 19))
    post(client, s["id"], admin, [reading(i, 70.0 + i % 3, 4.0) for i in range(20)])
    with client.websocket_connect(url(s["id"])) as ws:
        ws.send_json({"type": "auth", "token": token_of(admin)})
        assert ws.receive_json()["type"] == "ready"
        clock.advance(12.0)  # two sample intervals without a reading; the 1 s watchdog notices
        frame = ws.receive_json()
        assert frame["type"] == "alarm" and frame["alarm"]["type"] == "stale_data"
        assert (
            frame["fallback"]["fresh"] is False and frame["fallback"]["rate_ml_min"] == 4.0
        )  # hold last enacted
