"""Safety wiring over HTTP: caps with reasons, fallbacks, alarms with acknowledgement, modes, audit.

The controller is replaced by a scripted one (a real ControlResult with a chosen first move) so that
each cap and fallback can be made to bind on purpose; the safety layer itself is the real one."""

from __future__ import annotations

import math
import time
from datetime import timedelta
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from app.runtime.clock import ManualClock
from models.control import ControlResult
from tests.conftest import T0, new_session, new_token, post, reading

WINDOW = 20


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


def test_a_stopped_stream_raises_the_stale_alarm_within_two_samples(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    feed(client, clock, s["id"], admin, range(WINDOW))
    clock.advance(12.0)  # the second missed sample is due: no GET, only the 1 s watchdog
    deadline = time.monotonic() + 10
    while "stale_data" not in alarm_types(client, s["id"], admin) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert "stale_data" in alarm_types(client, s["id"], admin)
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()
    assert latest["stale"] is True  # nothing served after valid_until claims to be fresh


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
