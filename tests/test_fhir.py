"""FHIR R4: MAP Observations in (idempotent, validated), the history out as a Bundle that re-imports."""

from __future__ import annotations

import copy
from datetime import datetime, timedelta
from typing import Any

from fastapi.testclient import TestClient
from fhir.resources.R4B.bundle import Bundle

from app.runtime.clock import ManualClock
from tests.conftest import T0, iso, new_session, post, reading

FHIR = {"Content-Type": "application/fhir+json"}


def observation(i: int, map_mmhg: float, *, t0: datetime = T0, interval_s: float = 6.0) -> dict[str, Any]:
    return {
        "resourceType": "Observation",
        "status": "final",
        "identifier": [{"system": "urn:monitor:sample", "value": f"bed4-{i}"}],  # not ours: ignored
        "code": {
            "coding": [{"system": "http://loinc.org", "code": "8478-0", "display": "Mean blood pressure"}]
        },
        "effectiveDateTime": iso(t0 + timedelta(seconds=i * interval_s)),
        "valueQuantity": {
            "value": map_mmhg,
            "unit": "mmHg",
            "system": "http://unitsofmeasure.org",
            "code": "mm[Hg]",
        },
    }


def bundle(observations: list[dict[str, Any]]) -> dict[str, Any]:
    return {"resourceType": "Bundle", "type": "collection", "entry": [{"resource": o} for o in observations]}


def post_fhir(client: TestClient, sid: str, headers: dict[str, str], body: Any) -> Any:
    return client.post(f"/v1/sessions/{sid}/observations", json=body, headers={**headers, **FHIR})


def stored(client: TestClient, sid: str, headers: dict[str, str]) -> list[dict[str, Any]]:
    return client.get(f"/v1/sessions/{sid}/readings", headers=headers).json()["items"]


def test_a_bundle_posted_twice_is_stored_once(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    sid = new_session(client, admin)["id"]
    # shuffled entry order: the seq comes from the time slot, not the position in the Bundle
    obs = [observation(i, 70.0 + 0.5 * (i % 3)) for i in range(22)]
    body = bundle(obs[5:] + obs[:5])
    clock.set(T0 + timedelta(seconds=6 * 21))
    first = post_fhir(client, sid, admin, body)
    assert first.status_code == 200, first.text
    assert first.json()["accepted"] == 22 and first.json()["status"] == "ok"
    again = post_fhir(client, sid, admin, body)
    assert again.status_code == 200, again.text
    assert again.json()["accepted"] == 0 and again.json()["duplicates"] == 22
    assert again.json()["recommendation"]["id"] == first.json()["recommendation"]["id"]
    rows = stored(client, sid, admin)
    assert [r["seq"] for r in rows] == list(range(22))
    assert [r["map_mmhg"] for r in rows] == [70.0 + 0.5 * (i % 3) for i in range(22)]
    assert all(r["delivered_rate_ml_min"] is None for r in rows)


def test_wrong_loinc_code_is_a_422_and_stores_nothing(client: TestClient, admin: dict[str, str]) -> None:
    sid = new_session(client, admin)["id"]
    wrong = observation(1, 120.0)
    wrong["code"] = {"coding": [{"system": "http://loinc.org", "code": "8480-6", "display": "Systolic"}]}
    response = post_fhir(client, sid, admin, bundle([observation(0, 70.0), wrong]))
    assert response.status_code == 422
    body = response.json()
    assert body["error"] == "validation_error" and body["field"] == "entry.1.resource.code"
    assert "8478-0" in body["detail"] and "8480-6" in body["detail"]
    assert stored(client, sid, admin) == []


def test_other_bad_observations_are_clear_422s(client: TestClient, admin: dict[str, str]) -> None:
    sid = new_session(client, admin)["id"]
    kpa = observation(0, 9.6)
    kpa["valueQuantity"] = {"value": 9.6, "unit": "kPa", "system": "http://unitsofmeasure.org", "code": "kPa"}
    naive = observation(0, 70.0)
    naive["effectiveDateTime"] = "2026-12-13T09:00:00"
    date_only = {**observation(0, 70.0), "effectiveDateTime": "2026-12-13"}
    cancelled = {**observation(0, 70.0), "status": "cancelled"}
    same_slot = [
        observation(0, 70.0),
        {**observation(0, 71.0), "effectiveDateTime": iso(T0 + timedelta(seconds=1))},
    ]
    patient = {"resourceType": "Patient", "id": "p1"}
    cases = [
        (kpa, "valueQuantity"),
        (naive, "effectiveDateTime"),
        (date_only, "effectiveDateTime"),
        (cancelled, "status"),
        (bundle(same_slot), "entry.1.resource.effectiveDateTime"),
        (bundle([observation(0, 70.0), patient]), "entry.1.resource"),
        (patient, "resourceType"),
        ({"resourceType": "Bundle", "type": "collection", "entry": []}, "entry"),
        ({**observation(0, 70.0), "valueQuantity": "high"}, "valueQuantity"),
    ]
    for body, field in cases:
        response = post_fhir(client, sid, admin, body)
        assert response.status_code == 422, (field, response.text)
        assert response.json()["field"] == field, (field, response.json())
    not_json = client.post(
        f"/v1/sessions/{sid}/observations", content=b"<Observation/>", headers={**admin, **FHIR}
    )
    assert not_json.status_code == 422 and not_json.json()["error"] == "validation_error"
    assert stored(client, sid, admin) == []


def test_time_slots_continue_the_json_seqs(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    sid = new_session(client, admin)["id"]
    clock.set(T0 + timedelta(seconds=60))
    assert post(client, sid, admin, [reading(i) for i in range(5)]).status_code == 200
    response = post_fhir(client, sid, admin, observation(5, 71.0))  # 30 s after the first reading
    assert response.status_code == 200, response.text
    assert response.json()["readings"] == [{"seq": 5, "duplicate": False, "quality_flags": []}]
    early = post_fhir(
        client, sid, admin, {**observation(0, 70.0), "effectiveDateTime": iso(T0 - timedelta(seconds=30))}
    )
    assert early.status_code == 422 and early.json()["field"] == "effectiveDateTime"


def test_history_as_a_fhir_bundle_reimports_as_duplicates(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    sid = new_session(client, admin)["id"]
    clock.set(T0 + timedelta(seconds=6 * 21))
    assert (
        post(client, sid, admin, [reading(i, 70.0 + 0.5 * (i % 3), 0.0) for i in range(22)]).status_code
        == 200
    )
    for rate, at in ((25.0, 130), (40.0, 140)):
        clock.set(T0 + timedelta(seconds=at))
        r = client.post(
            f"/v1/sessions/{sid}/infusions", json={"rate_ml_min": rate, "by": "nurse b"}, headers=admin
        )
        assert r.status_code == 201, r.text
    response = client.get(f"/v1/sessions/{sid}/history?format=fhir", headers=admin)
    assert response.status_code == 200 and response.headers["content-type"].startswith(
        "application/fhir+json"
    )
    exported = response.json()
    Bundle.model_validate(exported)  # valid R4
    kinds = [e["resource"]["resourceType"] for e in exported["entry"]]
    assert kinds.count("Observation") == 22 and kinds.count("MedicationAdministration") == 2
    first_obs = exported["entry"][0]["resource"]
    assert (
        first_obs["code"]["coding"][0]["code"] == "8478-0" and first_obs["valueQuantity"]["code"] == "mm[Hg]"
    )
    admins = [
        e["resource"]
        for e in exported["entry"]
        if e["resource"]["resourceType"] == "MedicationAdministration"
    ]
    assert [a["dosage"]["rateQuantity"]["value"] for a in admins] == [25.0, 40.0]
    assert (
        admins[0]["status"] == "completed"
        and admins[0]["effectivePeriod"]["end"] == admins[1]["effectivePeriod"]["start"]
    )
    assert admins[1]["status"] == "in-progress" and "end" not in admins[1]["effectivePeriod"]
    assert "test bed" not in response.text, "the patient label is not exported to FHIR"

    observations = bundle(
        [
            copy.deepcopy(e["resource"])
            for e in exported["entry"]
            if e["resource"]["resourceType"] == "Observation"
        ]
    )
    back = post_fhir(client, sid, admin, observations)
    assert back.status_code == 200, back.text
    assert back.json()["accepted"] == 0 and back.json()["duplicates"] == 22
    # the delivered rate travels as a component: a changed rate is a different payload (409)
    changed = copy.deepcopy(observations)
    changed["entry"][3]["resource"]["component"][0]["valueQuantity"]["value"] = 5.0
    conflict = post_fhir(client, sid, admin, changed)
    assert conflict.status_code == 409 and conflict.json()["error"] == "seq_conflict"
