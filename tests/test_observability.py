"""Prometheus /metrics (names, histograms filling after readings, no patient data) and JSON request logs
(one event per request with request id, session id, status and duration; no token or patient label)."""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.observability import logs
from app.runtime.clock import ManualClock
from tests.conftest import T0, new_session, post, reading

LABEL = "bed 7 Jane Roe"  # a patient label that must appear in no metric and no log line

EXPECTED_NAMES = {
    "rdss_readings_ingested_total": "counter",
    "rdss_readings_duplicate_total": "counter",
    "rdss_recommendations_total": "counter",
    "rdss_solve_seconds": "histogram",
    "rdss_ingest_seconds": "histogram",
    "rdss_http_request_duration_seconds": "histogram",
    "rdss_caps_bound_total": "counter",
    "rdss_alarms_total": "counter",
    "rdss_runtime_loads_total": "counter",
    "rdss_worker_fanout_dropped_total": "counter",
    "rdss_sessions_active": "gauge",
    "rdss_websockets_active": "gauge",
    "rdss_job_queue_depth": "gauge",
    "rdss_jobs_running": "gauge",
    "rdss_job_duration_seconds": "histogram",
    "rdss_db_commit_seconds": "histogram",
    "rdss_db_write_lock_wait_seconds": "histogram",
}


def scrape(client: TestClient) -> dict[str, float]:
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    samples: dict[str, float] = {}
    for line in response.text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            samples[name] = float(value)
    return samples


def types(client: TestClient) -> dict[str, str]:
    found = {}
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(" ")
            found[name] = kind
    return found


def value(samples: dict[str, float], name: str, **labels: str) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels``."""
    total = 0.0
    for key, sample in samples.items():
        base, _, rest = key.partition("{")
        if base != name:
            continue
        have = dict(re.findall(r'(\w+)="([^"]*)"', rest))
        if all(have.get(k) == v for k, v in labels.items()):
            total += sample
    return total


def test_metric_names_and_types(client: TestClient) -> None:
    found = types(client)
    for name, kind in EXPECTED_NAMES.items():
        assert found.get(name) == kind, f"{name}: {found.get(name)}"


def test_histograms_fill_after_readings(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    before = scrape(client)
    session = new_session(client, admin, patient_label=LABEL)
    sid = session["id"]
    batch = [reading(i, 55.0 + 0.7 * (i % 3)) for i in range(25)]  # not flat (flat-line flag)
    clock.set(T0 + timedelta(seconds=6 * 19))
    assert post(client, sid, admin, batch[:20]).status_code == 200  # warm-up, then the first solve
    for seq, r in enumerate(batch[20:], start=20):
        clock.set(T0 + timedelta(seconds=6 * seq))
        response = post(client, sid, admin, [r])
        assert response.json()["status"] == "ok"
    assert post(client, sid, admin, [batch[-1]]).json()["duplicates"] == 1
    after = scrape(client)

    def delta(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    assert delta("rdss_readings_ingested_total") == 25
    assert delta("rdss_readings_duplicate_total") == 1
    assert delta("rdss_recommendations_total", controller="sRBF-MPC") == 6
    assert delta("rdss_solve_seconds_count", controller="sRBF-MPC") == 6
    assert delta("rdss_solve_seconds_sum") > 0
    assert delta("rdss_ingest_seconds_count") == 6  # the warm-up batch and five single readings
    route = "/v1/sessions/{session_id}/readings"
    assert delta("rdss_http_request_duration_seconds_count", route=route, method="POST", status="200") == 7
    assert delta("rdss_db_commit_seconds_count") >= 6
    assert delta("rdss_db_commit_seconds_bucket", le="+Inf") >= 6
    # MAP 55 is under the floor of 60: the measured-below-floor alarm is counted by type
    assert delta("rdss_alarms_total", type="measured_below_floor") >= 1
    assert value(after, "rdss_sessions_active") >= 1
    text = client.get("/metrics").text
    assert LABEL not in text and sid not in text, "no patient label or session id in any metric"


def test_ws_gauge_counts_open_streams(client: TestClient, admin: dict[str, str]) -> None:
    sid = new_session(client, admin)["id"]
    token = admin["Authorization"].split(" ", 1)[1]
    base = value(scrape(client), "rdss_websockets_active")
    with client.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
        ws.send_json({"type": "auth", "token": token, "since_seq": None})
        assert ws.receive_json()["type"] == "ready"
        assert value(scrape(client), "rdss_websockets_active") == base + 1


@pytest.fixture
def log_lines() -> Iterator[io.StringIO]:
    """The service's JSON logging (as `python -m app serve` sets it up) into a buffer."""
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    buffer = io.StringIO()
    logs.configure("info", buffer)
    try:
        yield buffer
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
        for handler in saved[0]:
            root.addHandler(handler)
        root.setLevel(saved[1])


def events(buffer: io.StringIO) -> list[dict[str, Any]]:
    return [json.loads(line) for line in buffer.getvalue().splitlines() if line.strip()]


def test_one_json_event_per_request_without_secrets(
    client: TestClient, admin: dict[str, str], log_lines: io.StringIO
) -> None:
    token = admin["Authorization"].split(" ", 1)[1]
    session = new_session(client, admin, patient_label=LABEL)
    sid = session["id"]
    ok = post(client, sid, admin, [reading(0)])
    bad = client.post(
        f"/v1/sessions/{sid}/readings",
        json={"readings": [{**reading(1), "map_mmhg": "x"}]},
        headers={**admin, "X-Request-ID": "trace-42"},
    )
    assert ok.status_code == 200 and bad.status_code == 422
    assert bad.headers["x-request-id"] == "trace-42"
    logging.getLogger("app").warning("a stray token %s in a message", token)  # masked by the formatter
    with client.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
        ws.send_json({"type": "auth", "token": token, "since_seq": -1})
        assert ws.receive_json()["type"] == "ready"

    raw = log_lines.getvalue()
    assert token not in raw and LABEL not in raw
    assert "[redacted]" in raw
    requests = [e for e in events(log_lines) if e["event"] == "request"]
    assert [(e["method"], e["status"]) for e in requests[:3]] == [("POST", 201), ("POST", 200), ("POST", 422)]
    for event in requests:
        assert re.fullmatch(r"[\w.-]{1,64}", event["request_id"])
        assert event["duration_ms"] >= 0 and event["level"] == "info"
    assert requests[1]["session_id"] == sid and requests[1]["route"] == "/v1/sessions/{session_id}/readings"
    assert requests[0]["session_id"] is None
    assert requests[2]["request_id"] == "trace-42"
    assert len({e["request_id"] for e in requests}) == len(requests), "one event per request"
    ws_events = [e for e in requests if e["kind"] == "websocket"]
    assert len(ws_events) == 1 and ws_events[0]["session_id"] == sid and ws_events[0]["status"] == 101
