"""Sessions over HTTP: create/list/read/update/mode/close, roles and object-level access."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.conftest import new_session, new_token, post, reading

pytestmark = pytest.mark.both_backends  # SQLite and PostgreSQL (tests/conftest.py)


def test_create_uses_the_paper_defaults_and_the_shipped_model(
    client: TestClient, admin: dict[str, str]
) -> None:
    s = new_session(client, admin)
    assert (s["controller"], s["target_map_mmhg"], s["floor_map_mmhg"], s["confidence"]) == (
        "srbf",
        80.0,
        60.0,
        0.95,
    )
    assert (s["u_max_ml_min"], s["sample_interval_s"], s["mode"], s["status"]) == (
        100.0,
        6.0,
        "advisory",
        "open",
    )
    assert s["fine_tune"] == {
        "enabled": True,
        "start_min": 60.0,
        "every_min": 30.0,
        "stop_min": 150.0,
        "window_min": 30.0,
        "epochs": 12,
        "seed": None,
    }
    assert s["model_version"].startswith("uvae-ssm-")
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json() == s


def test_bad_bodies_are_rejected_with_the_field_and_nothing_is_created(
    client: TestClient, admin: dict[str, str]
) -> None:
    cases = [
        ({"patient_label": "x", "weight_kg": 40, "surprise": 1}, "surprise"),
        ({"patient_label": "x", "weight_kg": -1}, "weight_kg"),
        ({"patient_label": "x", "weight_kg": 40, "controller": "pid"}, "controller"),
        (
            {"patient_label": "x", "weight_kg": 40, "fine_tune": {"enabled": True, "bogus": 2}},
            "fine_tune.bogus",
        ),
        ({"patient_label": "x", "weight_kg": 40, "u_max_ml_min": 150}, "u_max_ml_min"),
        ({"patient_label": "x", "weight_kg": 40, "floor_map_mmhg": 90}, "floor_map_mmhg"),
    ]
    for body, field in cases:
        r = client.post("/v1/sessions", json=body, headers=admin)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["error"] == "validation_error" and r.json()["field"] == field, r.json()
    floor = client.post(
        "/v1/sessions", json={"patient_label": "x", "weight_kg": 40, "floor_map_mmhg": 90}, headers=admin
    ).json()
    assert set(floor) == {"error", "detail", "field"} and "floor_map_mmhg must be below" in floor["detail"]
    assert client.get("/v1/sessions", headers=admin).json()["total"] == 0


def test_list_is_paged_and_filtered(client: TestClient, admin: dict[str, str]) -> None:
    ids = [new_session(client, admin, patient_label=f"bed {i}")["id"] for i in range(3)]
    page = client.get("/v1/sessions?limit=2&offset=0", headers=admin).json()
    assert page["total"] == 3 and [s["id"] for s in page["items"]] == ids[:2]
    assert [
        s["id"] for s in client.get("/v1/sessions?limit=2&offset=2", headers=admin).json()["items"]
    ] == ids[2:]
    client.post(f"/v1/sessions/{ids[0]}/close", headers=admin)
    assert client.get("/v1/sessions?status=open", headers=admin).json()["total"] == 2
    assert client.get("/v1/sessions?limit=501", headers=admin).status_code == 422


def test_update_changes_settings_and_is_audited(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    r = client.patch(f"/v1/sessions/{s['id']}", json={"target_map_mmhg": 75.0}, headers=admin)
    assert r.status_code == 200 and r.json()["target_map_mmhg"] == 75.0
    bad = client.patch(f"/v1/sessions/{s['id']}", json={"floor_map_mmhg": 76.0}, headers=admin)
    assert bad.status_code == 422 and bad.json()["field"] == "floor_map_mmhg"
    assert (
        client.patch(f"/v1/sessions/{s['id']}", json={"mode": "closed_loop"}, headers=admin).status_code
        == 422
    )
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["floor_map_mmhg"] == 60.0
    audit = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
    update = next(e for e in audit if e["action"] == "session.update")
    assert (
        update["details"]["before"] == {"target_map_mmhg": 80.0}
        and update["model_version"] == s["model_version"]
    )


def test_mode_switch_is_explicit_audited_and_shown(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    r = client.put(f"/v1/sessions/{s['id']}/mode", json={"mode": "closed_loop", "by": "dr. a"}, headers=admin)
    assert r.status_code == 200 and r.json()["mode"] == "closed_loop"
    entry = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"][0]
    assert entry["action"] == "session.mode" and entry["details"]["from"] == "advisory"
    assert entry["details"]["to"] == "closed_loop" and entry["details"]["by"] == "dr. a"
    assert (
        client.put(
            f"/v1/sessions/{s['id']}/mode", json={"mode": "auto", "by": "x"}, headers=admin
        ).status_code
        == 422
    )


def test_close_stops_ingest(client: TestClient, admin: dict[str, str]) -> None:
    s = new_session(client, admin)
    assert client.post(f"/v1/sessions/{s['id']}/close", headers=admin).json()["status"] == "closed"
    r = post(client, s["id"], admin, [reading(0)])
    assert r.status_code == 409 and r.json()["error"] == "session_closed"
    assert client.post(f"/v1/sessions/{s['id']}/close", headers=admin).status_code == 200  # idempotent


def test_roles_and_object_level_access(client: TestClient, admin: dict[str, str]) -> None:
    mine = new_session(client, admin)
    other = new_session(client, admin)
    device = new_token(client, admin, "device", mine["id"])
    clinician = new_token(client, admin, "clinician")
    # A device may not create sessions or read another session; it posts to its own.
    assert (
        client.post("/v1/sessions", json={"patient_label": "x", "weight_kg": 40}, headers=device).status_code
        == 403
    )
    assert client.get(f"/v1/sessions/{other['id']}", headers=device).status_code == 404
    assert post(client, other["id"], device, [reading(0)]).status_code == 404
    assert post(client, mine["id"], device, [reading(0)]).status_code == 200
    assert (
        client.patch(f"/v1/sessions/{mine['id']}", json={"target_map_mmhg": 70}, headers=device).status_code
        == 403
    )
    # A clinician sees nothing until granted, then only that session.
    assert client.get(f"/v1/sessions/{mine['id']}", headers=clinician).status_code == 404
    token_id = next(
        t["id"] for t in client.get("/v1/tokens", headers=admin).json()["items"] if t["role"] == "clinician"
    )
    assert (
        client.post(
            f"/v1/sessions/{mine['id']}/grants", json={"token_id": token_id}, headers=admin
        ).status_code
        == 204
    )
    assert client.get(f"/v1/sessions/{mine['id']}", headers=clinician).status_code == 200
    assert [s["id"] for s in client.get("/v1/sessions", headers=clinician).json()["items"]] == [mine["id"]]
    # A clinician's own session is granted to it automatically.
    own = new_session(client, clinician)
    assert client.get(f"/v1/sessions/{own['id']}", headers=clinician).status_code == 200
    # No token / bad token: 401 with the JSON error shape.
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "Basic abc"}):
        r = client.get("/v1/sessions", headers=headers)
        assert r.status_code == 401 and r.json()["error"] == "unauthorized"
    assert client.get("/v1/sessions/ses_missing", headers=admin).status_code == 404
