"""Issue 12, robustness items 7, 8, 11, 12, 13, 16: black-box defects over HTTP, each with its regression test."""

from __future__ import annotations

import csv
import io
import json
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.runtime.clock import ManualClock
from tests.conftest import T0, iso, new_session, new_token, post, reading


def wait_job(client: TestClient, job_id: str, headers: dict[str, str]) -> dict[str, Any]:
    client.app.state.ctx.jobs.wait_idle(120)
    return client.get(f"/v1/jobs/{job_id}", headers=headers).json()


# --- item 7: non-finite floats never reach storage or the wire ---------------------------------------


def test_fine_tune_on_too_little_data_stores_no_nan_and_history_still_serves(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, fine_tune={"enabled": False})
    clock.set(T0 + timedelta(seconds=6 * 24))
    assert post(client, s["id"], admin, [reading(i) for i in range(25)]).status_code == 200
    r = client.post(f"/v1/sessions/{s['id']}/fine-tunes", json={"window_min": 2}, headers=admin)
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["id"], admin)
    assert job["status"] == "SUCCEEDED", job
    assert job["result"]["accepted"] is False
    for key, value in job["result"].items():
        assert not (isinstance(value, float) and value != value), key  # no NaN on the wire
    with client.app.state.ctx.db.read() as db:
        raw = db.connection().exec_driver_sql("SELECT result FROM jobs").scalar_one()
    assert "NaN" not in raw and "Infinity" not in raw
    assert client.get(f"/v1/sessions/{s['id']}/history", headers=admin).status_code == 200
    csv_r = client.get(f"/v1/sessions/{s['id']}/history?format=csv", headers=admin)
    assert csv_r.status_code == 200 and "NaN" not in csv_r.text
    with client.websocket_connect(f"/v1/sessions/{s['id']}/stream") as ws:
        ws.send_text(json.dumps({"type": "auth", "token": admin["Authorization"][7:], "since_seq": -1}))
        assert ws.receive_json()["type"] == "ready"


def test_a_non_finite_value_in_a_response_is_served_as_null_not_500(
    client: TestClient, admin: dict[str, str]
) -> None:
    s = new_session(client, admin, fine_tune={"enabled": False})
    assert post(client, s["id"], admin, [reading(0)]).status_code == 200
    # A row written by older code (or another process) holding a non-finite value in a JSON column.
    with client.app.state.ctx.db.write() as db:
        db.connection().exec_driver_sql(
            "INSERT INTO jobs (id, session_id, kind, trigger, status, created_at, params, "
            "model_version_before, result) VALUES ('job_nan', ?, 'fine_tune', 'on_demand', 'SUCCEEDED', "
            "'2026-12-13 09:00:00', '{}', 'v', '{\"rmse_before_mmhg\": NaN}')",
            (s["id"],),
        )
    r = client.get(f"/v1/sessions/{s['id']}/history", headers=admin)
    assert r.status_code == 200
    job = next(j for j in r.json()["jobs"] if j["id"] == "job_nan")
    assert job["result"] == {"rmse_before_mmhg": None}
    assert client.get("/v1/jobs/job_nan", headers=admin).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}/history?format=csv", headers=admin).status_code == 200


# --- item 8: a timestamp outside years 1-9999 (UTC) is a 422 and changes nothing -----------------------


def test_out_of_range_utc_time_is_rejected_and_changes_nothing(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    clock.set(T0 + timedelta(seconds=6 * 19))
    s = new_session(client, admin, fine_tune={"enabled": False})
    good = [reading(i, 70.0 + i % 5) for i in range(20)]
    for bad_time in ("9999-12-31T23:59:59-01:00", "0001-01-01T00:00:00+01:00"):
        bad = [*good[:19], {**good[19], "time": bad_time}]
        r = post(client, s["id"], admin, bad)
        assert r.status_code == 422, r.text
        assert r.json()["field"] == "readings.19.time"
    r = post(client, s["id"], admin, good)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok" and body["accepted"] == 20
    assert all(x["quality_flags"] == [] for x in body["readings"]), body["readings"]
    inf = client.post(
        f"/v1/sessions/{s['id']}/infusions",
        json={"rate_ml_min": 5.0, "by": "nurse", "started_at": "9999-12-31T23:59:59-01:00"},
        headers=admin,
    )
    assert inf.status_code == 422 and inf.json()["field"] == "started_at"


def test_a_batch_failing_at_commit_leaves_the_in_memory_state_unchanged(
    client: TestClient, admin: dict[str, str], monkeypatch: Any, clock: ManualClock
) -> None:
    from app.db import repositories

    clock.set(T0 + timedelta(seconds=6 * 19))
    s = new_session(client, admin, fine_tune={"enabled": False})
    good = [reading(i, 70.0 + i % 5) for i in range(20)]
    real = repositories.append_readings

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(repositories, "append_readings", boom)
    with pytest.raises(OSError):  # the TestClient re-raises the server's exception (a 500 on the wire)
        post(client, s["id"], admin, good)
    monkeypatch.setattr(repositories, "append_readings", real)
    r = post(client, s["id"], admin, good)
    assert r.status_code == 200 and r.json()["status"] == "ok"
    assert all(x["quality_flags"] == [] for x in r.json()["readings"])


def test_a_failed_batch_whose_rebuild_also_fails_is_rebuilt_by_the_next_batch(
    client: TestClient, admin: dict[str, str], monkeypatch: Any, clock: ManualClock
) -> None:
    """The database is gone for the commit and for the rebuild after it: the runtime is marked behind, so
    the next batch (database back) rebuilds it first and the re-posted readings are judged as new."""
    from app.db import repositories
    from app.services import cache

    clock.set(T0 + timedelta(seconds=6 * 19))
    s = new_session(client, admin, fine_tune={"enabled": False})
    good = [reading(i, 70.0 + i % 5) for i in range(20)]
    real_append, real_rebuild = repositories.append_readings, cache.rebuild
    rebuilds: list[str] = []

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError("database unreachable")

    def counted(ctx: Any, runtime: Any) -> None:
        rebuilds.append(runtime.session_id)
        real_rebuild(ctx, runtime)

    monkeypatch.setattr(repositories, "append_readings", boom)
    monkeypatch.setattr(cache, "rebuild", boom)
    with pytest.raises(OSError):
        post(client, s["id"], admin, good)
    monkeypatch.setattr(repositories, "append_readings", real_append)
    monkeypatch.setattr(cache, "rebuild", counted)
    r = post(client, s["id"], admin, good)
    assert r.status_code == 200 and r.json()["status"] == "ok" and r.json()["accepted"] == 20
    assert all(x["quality_flags"] == [] for x in r.json()["readings"])
    assert rebuilds == [s["id"]]  # the refresh before the batch rebuilt the runtime that ran ahead


# --- item 11: access check before state check ---------------------------------------------------------


def test_another_owners_closed_session_is_404_everywhere(client: TestClient, admin: dict[str, str]) -> None:
    owner = new_token(client, admin, "clinician")
    stranger = new_token(client, admin, "clinician")
    s = new_session(client, owner)
    assert client.post(f"/v1/sessions/{s['id']}/close", headers=owner).status_code == 200
    sid = s["id"]
    calls = [
        ("PUT", f"/v1/sessions/{sid}/mode", {"mode": "closed_loop", "by": "x"}),
        ("PATCH", f"/v1/sessions/{sid}", {"target_map_mmhg": 75.0}),
        ("POST", f"/v1/sessions/{sid}/readings", {"readings": [reading(0)]}),
        ("POST", f"/v1/sessions/{sid}/infusions", {"rate_ml_min": 1.0, "by": "x"}),
        ("POST", f"/v1/sessions/{sid}/fine-tunes", {}),
        ("POST", f"/v1/sessions/{sid}/close", None),
    ]
    for method, path, body in calls:
        r = client.request(method, path, json=body, headers=stranger)
        assert r.status_code == 404, (method, path, r.status_code, r.text)
    own = client.put(f"/v1/sessions/{sid}/mode", json={"mode": "closed_loop", "by": "x"}, headers=owner)
    assert own.status_code == 409 and own.json()["error"] == "session_closed"


# --- item 12: strict types on the wire ------------------------------------------------------------------


def test_wrong_json_types_are_not_coerced(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    base = reading(0)
    for field, value in (
        ("seq", "0"),
        ("map_mmhg", True),
        ("map_mmhg", "70"),
        ("time", 0),
        ("time", 1.5e9),
        ("delivered_rate_ml_min", False),
    ):
        r = post(client, s["id"], admin, [{**base, field: value}])
        assert r.status_code == 422, (field, value, r.text)
        assert r.json()["field"] == f"readings.0.{field}"
    assert client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"] == []
    bad_session = client.post("/v1/sessions", json={"patient_label": "x", "weight_kg": "40"}, headers=admin)
    assert bad_session.status_code == 422 and bad_session.json()["field"] == "weight_kg"
    assert post(client, s["id"], admin, [{**base, "seq": 0.5}]).status_code == 422
    ints_are_floats = post(client, s["id"], admin, [{**base, "map_mmhg": 70}])
    assert ints_are_floats.status_code == 200  # a JSON integer is a number: accepted for float fields
    integral = post(client, s["id"], admin, [{**reading(1), "seq": 1.0}])
    assert integral.status_code == 200 and integral.json()["last_seq"] == 1  # JSON Schema: 1.0 is an integer


# --- item 13: CSV formula injection ---------------------------------------------------------------------


def test_csv_export_neutralises_formula_cells_but_keeps_negative_numbers(
    client: TestClient, admin: dict[str, str]
) -> None:
    s = new_session(client, admin)
    assert post(client, s["id"], admin, [reading(0)]).status_code == 200
    for by in ('=HYPERLINK("http://x")', "+1+1", "-2+3", "@SUM(A1)", "\tcmd", "nurse b"):
        r = client.post(
            f"/v1/sessions/{s['id']}/infusions", json={"rate_ml_min": 1.0, "by": by}, headers=admin
        )
        assert r.status_code == 201, r.text
    text = client.get(f"/v1/sessions/{s['id']}/history?format=csv", headers=admin).text
    rows = list(csv.DictReader(io.StringIO(text)))
    bys = [r["by"] for r in rows if r["record_type"] == "infusion"]
    assert bys == ['\'=HYPERLINK("http://x")', "'+1+1", "'-2+3", "'@SUM(A1)", "'\tcmd", "nurse b"]
    from app.services.history import _cell

    assert _cell(-1.5) == "-1.5" and _cell(-3) == "-3"


# --- item 16: Allow on 405, 413 for chunked bodies, the real batch limit in the OpenAPI ------------------


def test_405_carries_allow(client: TestClient, admin: dict[str, str]) -> None:
    r = client.delete("/v1/sessions", headers=admin)
    assert r.status_code == 405
    assert set(r.headers["allow"].replace(" ", "").split(",")) == {"GET", "POST"}
    assert r.json()["error"] == "method_not_allowed"


def test_chunked_body_over_the_limit_is_413(client: TestClient, admin: dict[str, str], settings: Any) -> None:
    s = new_session(client, admin)
    chunk = b" " * 65536
    n = settings.max_body_bytes // len(chunk) + 2

    def body() -> Any:
        yield b'{"readings": ['
        for _ in range(n):
            yield chunk
        yield b"]}"

    r = client.post(
        f"/v1/sessions/{s['id']}/readings",
        content=body(),
        headers={**admin, "Content-Type": "application/json"},
    )
    assert r.status_code == 413, r.text
    assert r.json()["error"] == "payload_too_large"


def test_openapi_advertises_the_real_batch_limit(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    batch = spec["components"]["schemas"]["ReadingBatch"]["properties"]["readings"]
    assert batch["maxItems"] == client.app.state.settings.max_batch_readings == 600
    too_many = [reading(i) for i in range(601)]
    assert len(too_many) > batch["maxItems"]


def test_time_fields_must_be_strings(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    assert post(client, s["id"], admin, [reading(0)]).status_code == 200
    r = client.post(
        f"/v1/sessions/{s['id']}/infusions",
        json={"rate_ml_min": 1.0, "by": "x", "started_at": 1765616400},
        headers=admin,
    )
    assert r.status_code == 422 and r.json()["field"] == "started_at"
    ok = client.post(
        f"/v1/sessions/{s['id']}/infusions",
        json={"rate_ml_min": 1.0, "by": "x", "started_at": iso(T0)},
        headers=admin,
    )
    assert ok.status_code == 201
