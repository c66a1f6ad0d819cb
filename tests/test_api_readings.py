"""Readings, recommendations, infusions and history over HTTP, including every kind of bad input."""

from __future__ import annotations

import csv
import io
import json
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient

from app.runtime.clock import ManualClock
from tests.conftest import T0, new_session, new_token, post, reading

pytestmark = pytest.mark.both_backends  # SQLite and PostgreSQL (tests/conftest.py)

WINDOW = 20


def warm(
    client: TestClient,
    clock: ManualClock,
    session_id: str,
    headers: dict[str, str],
    n: int = WINDOW,
    start: int = 0,
) -> dict:
    body = {}
    for seq in range(start, start + n):
        clock.set(T0 + timedelta(seconds=6 * seq))
        r = post(client, session_id, headers, [reading(seq, 70.0 + 0.5 * (seq % 3), 0.0)])
        assert r.status_code == 200, r.text
        body = r.json()
    return body


def counts(client: TestClient, session_id: str, headers: dict[str, str]) -> tuple[int, int]:
    readings = client.get(f"/v1/sessions/{session_id}/readings", headers=headers).json()["items"]
    recs = client.get(f"/v1/sessions/{session_id}/recommendations", headers=headers).json()["items"]
    return len(readings), len(recs)


def test_warm_up_then_a_full_recommendation(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    first = post(client, s["id"], admin, [reading(0)]).json()
    assert first["status"] == "warming_up" and first["readings_needed"] == WINDOW - 1
    assert first["recommendation"] is None and first["accepted"] == 1
    body = warm(client, clock, s["id"], admin, n=WINDOW - 1, start=1)
    assert body["status"] == "ok" and body["readings_needed"] == 0
    rec = body["recommendation"]
    assert rec["after_seq"] == WINDOW - 1 and 0.0 <= rec["rate_ml_min"] <= 100.0
    assert (
        rec["controller"] == "sRBF-MPC"
        and rec["mode"] == "advisory"
        and rec["model_version"] == s["model_version"]
    )
    assert len(rec["horizon"]) == 20 and rec["horizon"][0]["step"] == 1, rec
    step = rec["horizon"][0]
    assert abs(step["lower_bound_mmhg"] - 60.0 - step["margin_mmhg"]) < 1e-9
    assert rec["min_margin_mmhg"] == min(h["margin_mmhg"] for h in rec["horizon"])
    assert rec["solver"]["status"] and rec["solver"]["solve_ms"] > 0 and rec["constraint_enforced"] is True
    # what produced it: the disturbance estimate (too little history yet to fit) and its change flag
    assert rec["solver"]["cost_mode"] == "tracking" and rec["solver"]["disturbance_fitted"] is False
    assert rec["solver"]["disturbance_change_detected"] is False
    # valid_until = reading time + 2 sample intervals
    assert rec["valid_until"].startswith((T0 + timedelta(seconds=6 * (WINDOW - 1) + 12)).isoformat()[:19])
    assert (
        client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()["id"] == rec["id"]
    )


def test_a_repeat_returns_the_original_result_and_stores_nothing(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    body = warm(client, clock, s["id"], admin)
    again = post(client, s["id"], admin, [reading(WINDOW - 1, 70.0 + 0.5 * ((WINDOW - 1) % 3), 0.0)]).json()
    assert again["accepted"] == 0 and again["duplicates"] == 1
    assert again["recommendation"]["id"] == body["recommendation"]["id"]
    assert counts(client, s["id"], admin) == (WINDOW, 1)


def test_seq_conflicts_and_disorder_get_409_and_change_nothing(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin, n=5)
    conflict = post(client, s["id"], admin, [reading(3, 99.0)])
    assert conflict.status_code == 409 and conflict.json()["error"] == "seq_conflict"
    assert conflict.json()["field"] == "readings.0.seq"
    behind = post(client, s["id"], admin, [reading(10), reading(9)])
    assert behind.status_code == 409 and behind.json()["error"] == "seq_out_of_order"
    assert behind.json()["field"] == "readings.1.seq"
    # a batch whose first reading is fine and second is a conflict is refused whole
    mixed = post(client, s["id"], admin, [reading(5), reading(2, 50.0)])
    assert mixed.status_code == 409
    back_in_time = post(client, s["id"], admin, [{**reading(6), "time": "2026-12-13T08:00:00Z"}])
    assert back_in_time.status_code == 422 and back_in_time.json()["field"] == "readings.0.time"
    assert counts(client, s["id"], admin) == (5, 0)
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["last_seq"] == 4


def test_bad_values_get_422_with_the_field(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    url = f"/v1/sessions/{s['id']}/readings"
    raw_cases = {
        '{"readings": [{"seq": 0, "time": "2026-12-13T09:00:00Z", "map_mmhg": NaN}]}': "readings.0.map_mmhg",
        '{"readings": [{"seq": 0, "time": "2026-12-13T09:00:00Z", "map_mmhg": Infinity}]}': "readings.0.map_mmhg",
        '{"readings": [{"seq": 0, "time": "2026-12-13T09:00:00Z", "map_mmhg": -Infinity}]}': "readings.0.map_mmhg",
    }
    for raw, field in raw_cases.items():
        r = client.post(url, content=raw, headers={**admin, "Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    json_cases = [
        ({"readings": [{**reading(0), "map_mmhg": 401.0}]}, "readings.0.map_mmhg"),
        ({"readings": [{**reading(0), "map_mmhg": -1.0}]}, "readings.0.map_mmhg"),
        ({"readings": [{**reading(0), "delivered_rate_ml_min": -5}]}, "readings.0.delivered_rate_ml_min"),
        ({"readings": [{**reading(0), "extra": 1}]}, "readings.0.extra"),
        ({"readings": [{**reading(0), "seq": -1}]}, "readings.0.seq"),
        ({"readings": [{**reading(0), "time": "2026-12-13T09:00:00"}]}, "readings.0.time"),
        ({"readings": []}, "readings"),
        ({"readings": [reading(0)], "more": True}, "more"),
        ({"readings": [reading(i) for i in range(601)]}, "readings"),
    ]
    for body, field in json_cases:
        r = client.post(url, json=body, headers=admin)
        assert r.status_code == 422, (field, r.text)
        assert r.json()["error"] == "validation_error" and r.json()["field"] == field, r.json()
    huge = client.post(
        url, content=b"{" + b" " * 1_000_001 + b"}", headers={**admin, "Content-Type": "application/json"}
    )
    assert huge.status_code == 413 and huge.json()["error"] == "payload_too_large"
    assert counts(client, s["id"], admin) == (0, 0)


def test_implausible_map_is_stored_flagged_and_not_modelled(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin)
    clock.set(T0 + timedelta(seconds=6 * WINDOW))
    body = post(client, s["id"], admin, [reading(WINDOW, 300.0, 0.0)]).json()
    assert "implausible_high" in body["readings"][0]["quality_flags"]
    rec = body["recommendation"]
    assert rec["fallback"] is True and rec["fallback_reason"] == "flagged_input" and rec["horizon"] == []
    stored = client.get(f"/v1/sessions/{s['id']}/readings?since_seq={WINDOW - 1}", headers=admin).json()[
        "items"
    ]
    assert stored[0]["map_mmhg"] == 300.0 and stored[0]["used_by_model"] is False
    alarms = client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
    assert any(a["type"] == "artefact" for a in alarms)


def test_batch_ingest_and_since_seq_pages(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 29))
    body = post(client, s["id"], admin, [reading(i, 70.0 + (i % 4), 0.0) for i in range(30)]).json()
    assert body["accepted"] == 30 and body["status"] == "ok" and body["recommendation"]["after_seq"] == 29
    page = client.get(f"/v1/sessions/{s['id']}/readings?since_seq=9&limit=10", headers=admin).json()
    assert [r["seq"] for r in page["items"]] == list(range(10, 20)) and page["next_since_seq"] == 19
    assert (
        client.get(f"/v1/sessions/{s['id']}/recommendations?since_seq=29", headers=admin).json()["items"]
        == []
    )


def test_latest_goes_stale_after_two_missed_samples(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin)
    url = f"/v1/sessions/{s['id']}/recommendations/latest"
    clock.advance(6)
    assert client.get(url, headers=admin).json()["stale"] is False
    clock.advance(6)  # reading time + 2 intervals
    assert client.get(url, headers=admin).json()["stale"] is True
    alarms = client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
    stale = [a for a in alarms if a["type"] == "stale_data"]
    assert len(stale) == 1 and stale[0]["level"] == "warning"
    client.get(url, headers=admin)
    assert (
        len(
            [
                a
                for a in client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
                if a["type"] == "stale_data"
            ]
        )
        == 1
    )  # once per silent stretch


def test_infusions_record_who_enacted_what(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    rec = warm(client, clock, s["id"], admin)["recommendation"]
    r = client.post(
        f"/v1/sessions/{s['id']}/infusions",
        json={"rate_ml_min": 12.5, "by": "nurse b", "recommendation_id": rec["id"]},
        headers=admin,
    )
    assert r.status_code == 201 and r.json()["by"] == "nurse b" and r.json()["recommendation_id"] == rec["id"]
    assert (
        client.post(
            f"/v1/sessions/{s['id']}/infusions",
            json={"rate_ml_min": 5, "by": "x", "recommendation_id": "rec_other"},
            headers=admin,
        ).status_code
        == 404
    )
    assert (
        client.post(
            f"/v1/sessions/{s['id']}/infusions", json={"rate_ml_min": 500, "by": "x"}, headers=admin
        ).status_code
        == 422
    )
    page = client.get(f"/v1/sessions/{s['id']}/infusions", headers=admin).json()
    assert page["total"] == 1 and page["items"][0]["rate_ml_min"] == 12.5
    audit = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
    assert any(e["action"] == "infusion.create" and e["details"]["by"] == "nurse b" for e in audit)
    # suggested and enacted stay apart
    assert (
        client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()["rate_ml_min"]
        == rec["rate_ml_min"]
    )


def test_history_export_json_and_csv_keep_every_field(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin)
    client.post(f"/v1/sessions/{s['id']}/infusions", json={"rate_ml_min": 0.0, "by": "nurse"}, headers=admin)
    data = client.get(f"/v1/sessions/{s['id']}/history?format=json", headers=admin).json()
    assert (
        len(data["readings"]) == WINDOW and len(data["recommendations"]) == 1 and len(data["infusions"]) == 1
    )
    assert data["readings"][0]["delivered_rate_ml_min"] == 0.0 and data["infusions"][0]["rate_ml_min"] == 0.0
    assert data["model_versions"][0]["source"] == "shipped"
    text = client.get(f"/v1/sessions/{s['id']}/history?format=csv", headers=admin)
    assert text.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(text.text)))
    by_type = {
        t: [r for r in rows if r["record_type"] == t] for t in ("reading", "recommendation", "infusion")
    }
    assert len(by_type["reading"]) == WINDOW and by_type["infusion"][0]["rate_ml_min"] == "0.0"
    rec_csv, rec_json = by_type["recommendation"][0], data["recommendations"][0]
    assert float(rec_csv["rate_ml_min"]) == rec_json["rate_ml_min"]  # repr round-trips exactly
    assert json.loads(rec_csv["horizon"]) == rec_json["horizon"]
    assert client.get(f"/v1/sessions/{s['id']}/history?format=xml", headers=admin).status_code == 422
    device = new_token(client, admin, "device", s["id"])
    assert client.get(f"/v1/sessions/{s['id']}/history", headers=device).status_code == 403
