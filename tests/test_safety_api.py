"""The safety layer through the service: every alarm type stored, pushed and acknowledged (who, silence),
the mode switch, the audit entries they produce, and the stream-stops rule over HTTP."""

from __future__ import annotations

import time
from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

import models.ssm.fine_tune
from app.runtime.clock import ManualClock
from app.runtime.patient import PatientRuntime
from models.control import ControlResult
from tests.conftest import T0, new_session, new_token, post, reading

WINDOW = 20
DT_S = 6.0


def warm(
    client: TestClient,
    clock: ManualClock,
    sid: str,
    headers: dict[str, str],
    *,
    level: float = 70.0,
    n: int = WINDOW,
    start: int = 0,
) -> dict[str, Any]:
    body: dict[str, Any] = {}
    for seq in range(start, start + n):
        clock.set(T0 + timedelta(seconds=DT_S * seq))
        r = post(client, sid, headers, [reading(seq, level + 0.5 * (seq % 3), 20.0)])
        assert r.status_code == 200, r.text
        body = r.json()
    return body


def send(
    client: TestClient,
    clock: ManualClock,
    sid: str,
    headers: dict[str, str],
    seq: int,
    value: float,
    rate: float | None = 20.0,
) -> dict[str, Any]:
    clock.set(T0 + timedelta(seconds=DT_S * seq))
    r = post(client, sid, headers, [reading(seq, value, rate)])
    assert r.status_code == 200, r.text
    return r.json()


def alarms(client: TestClient, sid: str, headers: dict[str, str]) -> list[dict[str, Any]]:
    r = client.get(f"/v1/sessions/{sid}/alarms", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()["items"]


def of_type(items: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [a for a in items if a["type"] == kind]


def audit(client: TestClient, headers: dict[str, str], sid: str | None = None) -> list[dict[str, Any]]:
    r = client.get("/v1/audit", params={"session_id": sid} if sid else {}, headers=headers)
    assert r.status_code == 200, r.text
    return r.json()["items"]


def ack(
    client: TestClient, headers: dict[str, str], alarm: dict[str, Any], by: str, silence_min: float
) -> dict:
    r = client.post(
        f"/v1/alarms/{alarm['id']}/ack", json={"by": by, "silence_min": silence_min}, headers=headers
    )
    assert r.status_code == 200, r.text
    return r.json()


def assert_acknowledged(
    client: TestClient,
    headers: dict[str, str],
    sid: str,
    clock: ManualClock,
    alarm: dict[str, Any],
    by: str,
    silence_min: float,
) -> None:
    out = ack(client, headers, alarm, by, silence_min)
    assert out["acknowledged_by"] == by and out["active"] is False
    if silence_min > 0:
        expected_until = clock.now() + timedelta(minutes=silence_min)
        assert out["silenced_until"].startswith(expected_until.isoformat()[:19])
    else:
        assert out["silenced_until"] is None
    entries = [e for e in audit(client, headers, sid) if e["action"] == "alarm.ack"]
    entry = next(e for e in entries if e["details"]["alarm_id"] == alarm["id"])
    assert entry["details"]["by"] == by and entry["details"]["silence_min"] == silence_min
    assert entry["details"]["type"] == alarm["type"] and entry["session_id"] == sid


def result_like(rate: float, lower: float, status: str = "optimal") -> ControlResult:
    n = 20
    mean = np.full(n, lower + 5.0)
    return ControlResult(
        controller="sRBF-MPC",
        rate_ml_min=rate,
        planned_ml_min=np.full(n, rate),
        mean_mmhg=mean,
        sigma_mmhg=np.full(n, 3.0),
        lower_mmhg=np.full(n, lower),
        margin_mmhg=np.full(n, lower - 60.0),
        min_margin_mmhg=lower - 60.0,
        constraint_enforced=True,
        constraint_satisfied=lower >= 60.0,
        solver_status=status,
        solver_message="scripted",
        iterations=3,
        solve_ms=1.0,
        bound=["u_max"],
    )


def test_artefact_alarm_flagged_reading_fallback_and_ack(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"max_step_increase_ml_min": 25.0})
    warm(client, clock, s["id"], admin)
    body = send(client, clock, s["id"], admin, WINDOW, 300.0)  # line flush
    assert {"implausible_high", "flush_artefact"} <= set(body["readings"][0]["quality_flags"])
    rec = body["recommendation"]
    assert rec["fallback"] is True and rec["fallback_reason"] == "flagged_input"
    assert rec["rate_ml_min"] == 20.0  # the last enacted (delivered) rate is held
    stored = client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).json()["items"][-1]
    assert stored["map_mmhg"] == 300.0 and stored["used_by_model"] is False  # stored, never modelled
    artefact = of_type(alarms(client, s["id"], admin), "artefact")
    assert len(artefact) == 1 and artefact[0]["level"] == "warning" and artefact[0]["after_seq"] == WINDOW
    assert_acknowledged(client, admin, s["id"], clock, artefact[0], "dr. flush", 5.0)


def test_measured_below_floor_alarm_is_urgent_and_acknowledged(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin, level=55.0)
    below = of_type(alarms(client, s["id"], admin), "measured_below_floor")
    assert len(below) == 1 and below[0]["level"] == "urgent"  # edge-triggered: once, not every reading
    assert "below the 60 mmHg floor" in below[0]["message"]
    assert_acknowledged(client, admin, s["id"], clock, below[0], "nurse b", 0.0)


def test_solver_failure_and_predicted_breach_alarms(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    script: list[Any] = [RuntimeError("SLSQP failed"), result_like(100.0, 52.0), result_like(40.0, 70.0)]

    def scripted_solve(self, map_window, infusion_window, previous_rate_ml_min):
        outcome = script.pop(0)
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    s = new_session(client, admin, safety={"max_step_increase_ml_min": 100.0})
    warm(client, clock, s["id"], admin, n=WINDOW - 1)
    monkeypatch.setattr(PatientRuntime, "solve", scripted_solve)
    failed = send(client, clock, s["id"], admin, WINDOW - 1, 70.0)["recommendation"]
    assert failed["fallback"] is True and failed["fallback_reason"] == "solver_exception"
    assert failed["rate_ml_min"] == 20.0
    breach = send(client, clock, s["id"], admin, WINDOW, 70.5)["recommendation"]
    assert breach["fallback"] is False and breach["rate_ml_min"] == 100.0
    assert "predicted_floor_breach" in {r["code"] for r in breach["reasons"]}
    calm = send(client, clock, s["id"], admin, WINDOW + 1, 70.0)["recommendation"]
    assert calm["fallback"] is False and calm["rate_ml_min"] == 40.0
    items = alarms(client, s["id"], admin)
    solver = of_type(items, "solver_fallback")
    predicted = of_type(items, "predicted_floor_breach")
    assert len(solver) == 1 and solver[0]["level"] == "warning" and solver[0]["after_seq"] == WINDOW - 1
    assert len(predicted) == 1 and predicted[0]["level"] == "urgent" and predicted[0]["after_seq"] == WINDOW
    assert_acknowledged(client, admin, s["id"], clock, solver[0], "dr. c", 10.0)
    assert_acknowledged(client, admin, s["id"], clock, predicted[0], "dr. c", 0.0)


def test_rejected_fine_tune_raises_an_alarm_and_an_audit_entry(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    def rejecting(model, map_mmhg, infusion_ml_min, **kwargs):
        return models.ssm.fine_tune.FineTuneResult(
            accepted=False,
            model=model,
            rmse_before_mmhg=2.0,
            rmse_after_mmhg=2.5,
            n_windows=10,
            epochs_run=1,
            reason="worse on the held-back slice",
            cancelled=False,
        )

    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", rejecting)
    s = new_session(client, admin, fine_tune={"enabled": False})
    warm(client, clock, s["id"], admin, n=40)
    job = client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin)
    assert job.status_code == 202, job.text
    deadline = time.monotonic() + 30.0
    status = None
    while time.monotonic() < deadline:
        status = client.get(f"/v1/jobs/{job.json()['id']}", headers=admin).json()["status"]
        if status in ("SUCCEEDED", "FAILED", "CANCELLED"):
            break
        time.sleep(0.05)
    assert status == "SUCCEEDED"
    rejected = of_type(alarms(client, s["id"], admin), "fine_tune_rejected")
    assert len(rejected) == 1 and rejected[0]["level"] == "warning"
    assert "2.50 mmHg vs 2.00 mmHg" in rejected[0]["message"]
    actions = [e["action"] for e in audit(client, admin, s["id"])]
    assert "fine_tune.rejected" in actions and "fine_tune.request" in actions
    assert_acknowledged(client, admin, s["id"], clock, rejected[0], "dr. d", 30.0)


def wait_for(predicate, timeout_s: float = 6.0) -> Any:
    """The service's watchdog ticks every second of real time; poll until it has acted."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    return predicate()


@pytest.mark.parametrize("mode", ["advisory", "closed_loop"])
def test_stream_stops_stale_alarm_within_two_missed_samples_and_nothing_fresh(
    client: TestClient, admin: dict[str, str], clock: ManualClock, mode: str
) -> None:
    s = new_session(client, admin, mode=mode)
    body = warm(client, clock, s["id"], admin)
    last_seq = WINDOW - 1
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()
    assert latest["id"] == body["recommendation"]["id"] and latest["stale"] is False
    assert latest["mode"] == mode
    # One missed sample: still valid, no alarm.
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 1)))
    time.sleep(1.3)
    assert of_type(alarms(client, s["id"], admin), "stale_data") == []
    assert (
        client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()["stale"] is False
    )
    # The second missed sample: the recommendation has expired and the watchdog raises the alarm.
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 2)))
    stale = wait_for(lambda: of_type(alarms(client, s["id"], admin), "stale_data"))
    assert len(stale) == 1, stale
    assert stale[0]["level"] == ("urgent" if mode == "closed_loop" else "warning")
    assert stale[0]["after_seq"] == last_seq
    recs = client.get(f"/v1/sessions/{s['id']}/recommendations", headers=admin).json()["items"]
    assert recs and all(r["stale"] is True for r in recs)  # nothing claims to be fresh any more
    # Much later still one alarm (once per silent stretch); the stream returns after a long gap and
    # the window warms up again instead of recommending from stale state.
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 20)))
    time.sleep(1.3)
    assert len(of_type(alarms(client, s["id"], admin), "stale_data")) == 1
    back = send(client, clock, s["id"], admin, last_seq + 20, 70.0)
    assert "gap_reset" in back["readings"][0]["quality_flags"]
    assert back["status"] == "warming_up" and back["readings_needed"] == WINDOW - 1
    assert_acknowledged(client, admin, s["id"], clock, stale[0], "dr. e", 2.0)


def test_mode_switch_is_audited_and_shown_on_recommendations(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    clinician = new_token(client, admin, "clinician")
    other = new_token(client, admin, "clinician")
    s = new_session(client, clinician)
    body = warm(client, clock, s["id"], clinician)
    assert body["recommendation"]["mode"] == "advisory"
    r = client.put(
        f"/v1/sessions/{s['id']}/mode",
        json={"mode": "closed_loop", "by": "dr. f", "reason": "pump"},
        headers=clinician,
    )
    assert r.status_code == 200 and r.json()["mode"] == "closed_loop"
    rec = send(client, clock, s["id"], clinician, WINDOW, 70.0)["recommendation"]
    assert rec["mode"] == "closed_loop"
    entries = audit(client, clinician, s["id"])
    switch = next(e for e in entries if e["action"] == "session.mode")
    assert switch["details"] == {"from": "advisory", "to": "closed_loop", "by": "dr. f", "reason": "pump"}
    assert switch["model_version"] == s["model_version"] and switch["at"]
    # The audit trail of a session is the clinician's (and admins'), not another clinician's.
    assert any(e["action"] == "session.mode" for e in audit(client, admin, s["id"]))
    hidden = client.get("/v1/audit", params={"session_id": s["id"]}, headers=other)
    assert hidden.status_code == 404
    assert all(e["session_id"] != s["id"] for e in audit(client, other))
    # A device may stream but not switch modes.
    device = new_token(client, admin, "device", s["id"])
    denied = client.put(
        f"/v1/sessions/{s['id']}/mode", json={"mode": "advisory", "by": "pump"}, headers=device
    )
    assert denied.status_code == 403


def test_silenced_alarm_type_is_stored_but_not_pushed(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin)
    send(client, clock, s["id"], admin, WINDOW, 300.0)
    first = of_type(alarms(client, s["id"], admin), "artefact")[0]
    ack(client, admin, first, "dr. g", 5.0)
    token = admin["Authorization"].split()[1]
    with client.websocket_connect(f"/v1/sessions/{s['id']}/stream") as ws:
        ws.send_json({"type": "auth", "token": token, "since_seq": None})
        assert ws.receive_json()["type"] == "ready"
        send(client, clock, s["id"], admin, WINDOW + 1, 70.0)  # clean: the artefact condition clears
        send(client, clock, s["id"], admin, WINDOW + 2, 300.0)  # recurs inside the silence period
        send(client, clock, s["id"], admin, WINDOW + 3, 70.0)
        frames = []
        while len([f for f in frames if f["type"] == "recommendation"]) < 3:
            frames.append(ws.receive_json())
    assert [f["type"] for f in frames] == ["recommendation"] * 3  # no alarm frame while silenced
    artefacts = of_type(alarms(client, s["id"], admin), "artefact")
    assert len(artefacts) == 2 and artefacts[0]["after_seq"] != artefacts[1]["after_seq"]  # stored anyway


def test_a_recurring_condition_is_stored_once_until_acknowledged(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    warm(client, clock, s["id"], admin)
    for seq in range(WINDOW, WINDOW + 6, 2):  # the artefact comes and goes three times
        send(client, clock, s["id"], admin, seq, 300.0)
        send(client, clock, s["id"], admin, seq + 1, 70.0)
    artefacts = of_type(alarms(client, s["id"], admin), "artefact")
    assert len(artefacts) == 1 and artefacts[0]["after_seq"] == WINDOW  # one open alarm, not three
    ack(client, admin, artefacts[0], "nurse b", 0.0)
    send(client, clock, s["id"], admin, WINDOW + 6, 300.0)  # after acknowledgement it is raised again
    artefacts = of_type(alarms(client, s["id"], admin), "artefact")
    assert [a["after_seq"] for a in artefacts] == [WINDOW, WINDOW + 6]


def test_volume_cap_survives_a_restart(settings, clock: ManualClock, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.main import create_app
    from tests.conftest import bearer

    monkeypatch.setattr(PatientRuntime, "solve", lambda self, m, i, p: result_like(50.0, 70.0))
    n = 100  # 99 intervals at 5 ml/min = 49.5 ml > the 40-ml cap (1 ml/kg x 40 kg per 60 min)
    with TestClient(create_app(settings, clock=clock)) as first:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(first, admin, safety={"volume_cap_ml_kg": 1.0, "max_step_increase_ml_min": 100.0})
        for seq in range(n):
            clock.set(T0 + timedelta(seconds=DT_S * seq))
            r = post(first, s["id"], admin, [reading(seq, 70.0 + 0.5 * (seq % 3), 5.0)])
            assert r.status_code == 200, r.text
        before = r.json()["recommendation"]
    assert before["rate_ml_min"] == 0.0 and before["caps_bound"][-1]["code"] == "cap_volume_window"
    with TestClient(create_app(settings, clock=clock)) as second:
        after = send(second, clock, s["id"], admin, n, 70.0, rate=0.0)["recommendation"]
    assert after["controller_rate_ml_min"] == 50.0
    assert after["rate_ml_min"] == 0.0 and after["caps_bound"][-1]["code"] == "cap_volume_window"


def test_an_enacted_infusion_is_audited_and_is_what_a_fallback_holds(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    rec = warm(client, clock, s["id"], admin)["recommendation"]
    r = client.post(
        f"/v1/sessions/{s['id']}/infusions",
        json={"rate_ml_min": 35.0, "by": "nurse h", "recommendation_id": rec["id"]},
        headers=admin,
    )
    assert r.status_code == 201, r.text
    entry = next(e for e in audit(client, admin, s["id"]) if e["action"] == "infusion.create")
    assert entry["model_version"] == s["model_version"]
    # The next reading is a flush and the monitor does not report a delivered rate: the hold is the
    # clinician's 35 ml/min, not the 20 ml/min the device reported before.
    held = send(client, clock, s["id"], admin, WINDOW, 300.0, rate=None)["recommendation"]
    assert held["fallback"] is True and held["rate_ml_min"] == 35.0
