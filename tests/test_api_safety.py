"""The safety layer through the service, over HTTP: caps with their reasons, fallbacks, every alarm type
stored, pushed and acknowledged (who, silence), the mode switch, the audit entries they produce and who
may see them, and the stream-stops rule (the watchdog).

Where a cap or fallback must bind on purpose the controller is replaced by a scripted one (a real
ControlResult with a chosen first move); the safety layer itself is always the real one."""

from __future__ import annotations

import math
import time
from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

import models.ssm.fine_tune
from app.main import watch_once
from app.runtime.clock import ManualClock
from app.runtime.patient import PatientRuntime
from models.control import ControlResult
from tests.conftest import T0, new_session, new_token, post, reading, wait_until

WINDOW = 20
DT_S = 6.0


class ScriptedController:
    name = "sRBF-MPC"

    def __init__(
        self, rate: float, *, lower_mmhg: float = 70.0, error: Exception | None = None, sleep_s: float = 0.0
    ) -> None:
        self.rate, self.lower, self.error, self.sleep_s = rate, lower_mmhg, error, sleep_s

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult:
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if self.error is not None:
            raise self.error
        n = 20
        lower = np.full(n, self.lower)
        return ControlResult(
            controller=self.name,
            rate_ml_min=self.rate,
            planned_ml_min=np.full(n, self.rate),
            mean_mmhg=lower + 3.0,
            sigma_mmhg=np.full(n, 1.8),
            lower_mmhg=lower,
            margin_mmhg=lower - 60.0,
            min_margin_mmhg=float(self.lower - 60.0),
            constraint_enforced=True,
            constraint_satisfied=self.lower >= 60.0,
            solver_status="optimal",
            solver_message="scripted",
            iterations=3,
            solve_ms=1.0,
            bound=[],
        )

    def update_model(self, model: Any) -> None:
        pass

    def reset(self) -> None:
        pass


def script(client: TestClient, session_id: str, controller: ScriptedController) -> None:
    client.app.state.ctx.registry.get(session_id).controller = controller


def feed(
    client: TestClient,
    clock: ManualClock,
    session_id: str,
    headers: dict[str, str],
    seqs: range,
    map_mmhg: float = 72.0,
    rate: float = 0.0,
) -> dict:
    body: dict = {}
    for seq in seqs:
        clock.set(T0 + timedelta(seconds=6 * seq))
        r = post(client, session_id, headers, [reading(seq, map_mmhg + 0.5 * (seq % 3), rate)])
        assert r.status_code == 200, r.text
        body = r.json()
    return body


def alarm_types(client: TestClient, session_id: str, headers: dict[str, str]) -> list[str]:
    return [
        a["type"] for a in client.get(f"/v1/sessions/{session_id}/alarms", headers=headers).json()["items"]
    ]


def test_session_max_and_step_caps_bind_with_their_reasons(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"max_rate_ml_min": 30.0, "max_step_increase_ml_min": None})
    script(client, s["id"], ScriptedController(90.0))
    rec = feed(client, clock, s["id"], admin, range(WINDOW))["recommendation"]
    assert rec["controller_rate_ml_min"] == 90.0 and rec["rate_ml_min"] == 30.0
    assert [c["code"] for c in rec["caps_bound"]] == ["cap_session_max"]
    assert "cap_session_max" in [r["code"] for r in rec["reasons"]] and rec["fallback"] is False

    stepped = new_session(client, admin)  # default: at most +25 ml/min per step over the last enacted rate
    script(client, stepped["id"], ScriptedController(90.0))
    rec = feed(client, clock, stepped["id"], admin, range(WINDOW), rate=10.0)["recommendation"]
    assert rec["rate_ml_min"] == 35.0 and [c["code"] for c in rec["caps_bound"]] == ["cap_step_change"]


def test_volume_cap_binds(client: TestClient, admin: dict[str, str], clock: ManualClock) -> None:
    s = new_session(client, admin, safety={"volume_cap_ml_kg": 1.0, "max_step_increase_ml_min": None})
    script(client, s["id"], ScriptedController(80.0))
    # 20 readings at 60 ml/min over 6 s each = 114 ml delivered > 1 ml/kg * 40 kg
    rec = feed(client, clock, s["id"], admin, range(WINDOW), rate=60.0)["recommendation"]
    assert rec["rate_ml_min"] < 80.0 and "cap_volume_window" in [c["code"] for c in rec["caps_bound"]]


def test_solver_failure_falls_back_to_the_last_enacted_rate(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    script(client, s["id"], ScriptedController(50.0, error=RuntimeError("singular")))
    rec = feed(client, clock, s["id"], admin, range(WINDOW), rate=15.0)["recommendation"]
    assert rec["fallback"] is True and rec["fallback_reason"] == "solver_exception"
    assert rec["rate_ml_min"] == 15.0 and rec["horizon"] == [] and "singular" in rec["solver"]["message"]
    assert "solver_fallback" in alarm_types(client, s["id"], admin)


def test_solver_timeout_and_non_finite_output_fall_back(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"fallback": "safe_rate", "safe_rate_ml_min": 5.0})
    client.app.state.ctx.settings.solve_timeout_s = 0.05
    script(client, s["id"], ScriptedController(50.0, sleep_s=0.5))
    rec = feed(client, clock, s["id"], admin, range(WINDOW))["recommendation"]
    assert rec["fallback_reason"] == "solver_timeout" and rec["rate_ml_min"] == 5.0
    client.app.state.ctx.settings.solve_timeout_s = 120.0
    script(client, s["id"], ScriptedController(math.nan))
    rec = feed(client, clock, s["id"], admin, range(WINDOW, WINDOW + 1))["recommendation"]
    assert rec["fallback_reason"] == "non_finite_output" and math.isfinite(rec["rate_ml_min"])


def test_floor_alarms_are_urgent(client: TestClient, admin: dict[str, str], clock: ManualClock) -> None:
    s = new_session(client, admin, safety={"max_step_increase_ml_min": None})
    script(client, s["id"], ScriptedController(100.0, lower_mmhg=52.0))
    feed(client, clock, s["id"], admin, range(WINDOW), map_mmhg=50.0)
    alarms = client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
    levels = {a["type"]: a["level"] for a in alarms}
    assert levels["measured_below_floor"] == "urgent" and levels["predicted_floor_breach"] == "urgent"


def test_alarm_acknowledgement_records_who_and_silences(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    other = new_session(client, admin)
    script(client, s["id"], ScriptedController(0.0, error=RuntimeError("boom")))
    feed(client, clock, s["id"], admin, range(WINDOW))
    alarm = next(
        a
        for a in client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
        if a["type"] == "solver_fallback"
    )
    device = new_token(client, admin, "device", s["id"])
    assert client.post(f"/v1/alarms/{alarm['id']}/ack", json={"by": "x"}, headers=device).status_code == 403
    stranger = new_token(client, admin, "device", other["id"])
    assert client.post(f"/v1/alarms/{alarm['id']}/ack", json={"by": "x"}, headers=stranger).status_code == 404
    assert (
        client.post(
            f"/v1/alarms/{alarm['id']}/ack", json={"by": "x", "silence_min": 999}, headers=admin
        ).status_code
        == 422
    )
    r = client.post(f"/v1/alarms/{alarm['id']}/ack", json={"by": "dr. a", "silence_min": 5}, headers=admin)
    acked = r.json()
    assert r.status_code == 200 and acked["acknowledged_by"] == "dr. a" and acked["active"] is False
    assert acked["silenced_until"].startswith((clock.now() + timedelta(minutes=5)).isoformat()[:19])
    active = client.get(f"/v1/sessions/{s['id']}/alarms?active_only=true", headers=admin).json()["items"]
    assert alarm["id"] not in [a["id"] for a in active]
    entry = next(
        e
        for e in client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
        if e["action"] == "alarm.ack"
    )
    assert entry["details"]["by"] == "dr. a" and entry["details"]["silence_min"] == 5.0
    assert entry["model_version"] == s["model_version"]


def test_closed_loop_mode_is_on_every_recommendation(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    feed(client, clock, s["id"], admin, range(WINDOW))
    client.put(f"/v1/sessions/{s['id']}/mode", json={"mode": "closed_loop", "by": "dr. a"}, headers=admin)
    feed(client, clock, s["id"], admin, range(WINDOW, WINDOW + 2))
    recs = client.get(f"/v1/sessions/{s['id']}/recommendations", headers=admin).json()["items"]
    assert [r["mode"] for r in recs] == ["advisory", "closed_loop", "closed_loop"]


def test_audit_is_scoped_for_clinicians_and_refused_to_devices(
    client: TestClient, admin: dict[str, str]
) -> None:
    clinician = new_token(client, admin, "clinician")
    own = new_session(client, clinician)
    foreign = new_session(client, admin)
    items = client.get("/v1/audit", headers=clinician).json()["items"]
    assert items and {e["session_id"] for e in items} == {own["id"]}
    assert client.get(f"/v1/audit?session_id={foreign['id']}", headers=clinician).status_code == 404
    device = new_token(client, admin, "device", own["id"])
    assert client.get("/v1/audit", headers=device).status_code == 403
    everything = client.get("/v1/audit", headers=admin).json()["items"]
    assert {"session.create", "token.create", "token.use"} <= {e["action"] for e in everything}


def test_new_limits_apply_from_the_next_reading(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"max_step_increase_ml_min": None})
    script(client, s["id"], ScriptedController(80.0))
    assert feed(client, clock, s["id"], admin, range(WINDOW))["recommendation"]["rate_ml_min"] == 80.0
    patched = client.patch(
        f"/v1/sessions/{s['id']}",
        json={"safety": {"max_rate_ml_min": 20.0, "max_step_increase_ml_min": None}},
        headers=admin,
    )
    assert patched.status_code == 200 and patched.json()["safety"]["max_rate_ml_min"] == 20.0
    script(client, s["id"], ScriptedController(80.0))  # the update rebuilt the controller
    rec = feed(client, clock, s["id"], admin, range(WINDOW, WINDOW + 1))["recommendation"]
    assert rec["rate_ml_min"] == 20.0 and [c["code"] for c in rec["caps_bound"]] == ["cap_session_max"]
    assert rec["quality_flags"] == []  # the monitor's history survived the update: no new warm-up or gap


# -- every alarm type, end to end ---------------------------------------------------------------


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
    def status() -> str:
        return client.get(f"/v1/jobs/{job.json()['id']}", headers=admin).json()["status"]

    wait_until(lambda: status() in ("SUCCEEDED", "FAILED", "CANCELLED"), timeout_s=30.0)
    assert status() == "SUCCEEDED"
    rejected = of_type(alarms(client, s["id"], admin), "fine_tune_rejected")
    assert len(rejected) == 1 and rejected[0]["level"] == "warning"
    assert "2.50 mmHg vs 2.00 mmHg" in rejected[0]["message"]
    actions = [e["action"] for e in audit(client, admin, s["id"])]
    assert "fine_tune.rejected" in actions and "fine_tune.request" in actions
    assert_acknowledged(client, admin, s["id"], clock, rejected[0], "dr. d", 30.0)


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
    # One missed sample: still valid, no alarm (one watchdog pass, run here rather than waited for).
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 1)))
    watch_once(client.app.state.ctx)
    assert of_type(alarms(client, s["id"], admin), "stale_data") == []
    assert (
        client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()["stale"] is False
    )
    # The second missed sample: the recommendation has expired and the running watchdog raises the
    # alarm by itself (no GET of the latest recommendation, which would check too).
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 2)))
    stale = wait_until(lambda: of_type(alarms(client, s["id"], admin), "stale_data"))
    assert len(stale) == 1, stale
    assert stale[0]["level"] == ("urgent" if mode == "closed_loop" else "warning")
    assert stale[0]["after_seq"] == last_seq
    recs = client.get(f"/v1/sessions/{s['id']}/recommendations", headers=admin).json()["items"]
    assert recs and all(r["stale"] is True for r in recs)  # nothing claims to be fresh any more
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()
    assert latest["stale"] is True  # nothing served after valid_until claims to be fresh
    # Much later still one alarm (once per silent stretch); the stream returns after a long gap and
    # the window warms up again instead of recommending from stale state.
    clock.set(T0 + timedelta(seconds=DT_S * (last_seq + 20)))
    watch_once(client.app.state.ctx)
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
