"""Issue 12 over HTTP: profound hypotension, fallbacks below the floor, bad fine-tune data, alarm
episodes and escalation, time handling, and sessions on the readings' own clock."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.runtime.clock import ManualClock
from app.services import alarms, ingest
from tests.conftest import T0, TEST_WATCHDOG_PERIOD_S, iso, new_session, post, reading, wait_until
from tests.test_api_jobs import wait_job
from tests.test_api_safety import ScriptedController, script

WINDOW = 20


def send(
    client: TestClient,
    clock: ManualClock,
    sid: str,
    headers: dict[str, str],
    values: list[float],
    *,
    start: int,
    rate: float = 0.0,
) -> list[dict[str, Any]]:
    """One reading per request, the server clock at the reading's time (as at the bedside)."""
    bodies = []
    for k, value in enumerate(values):
        seq = start + k
        clock.set(T0 + timedelta(seconds=6 * seq))
        r = post(client, sid, headers, [reading(seq, value, rate)])
        assert r.status_code == 200, r.text
        bodies.append(r.json())
    return bodies


def alarms_of(client: TestClient, sid: str, headers: dict[str, str]) -> list[dict[str, Any]]:
    return client.get(f"/v1/sessions/{sid}/alarms", headers=headers).json()["items"]


# -- 1. profound hypotension ------------------------------------------------------------------------


def test_profound_hypotension_gets_a_stored_rescue_recommendation_and_an_urgent_alarm(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    script(client, s["id"], ScriptedController(0.0))
    send(client, clock, s["id"], admin, [40.0 + 0.3 * (k % 3) for k in range(WINDOW)], start=0)
    falling = [38.0 - 2.0 * k for k in range(10)]  # 38 ... 20: a bleed through 30 mmHg
    bodies = send(client, clock, s["id"], admin, falling, start=WINDOW)
    lows = [i for i, v in enumerate(falling) if v < 30.0]
    confirmed = bodies[lows[2]]  # the 3rd consecutive low reading
    rec = confirmed["recommendation"]
    assert confirmed["status"] == "ok" and rec is not None
    assert rec["fallback_reason"] == "rescue_profound_hypotension" and rec["controller"] == "safety-rescue"
    assert rec["rate_ml_min"] == 100.0  # default rescue rate: u_max
    assert any(
        r["code"] == "rescue_profound_hypotension" and "rescue" in r["message"] for r in rec["reasons"]
    )
    assert all(b["recommendation"]["rate_ml_min"] == 100.0 for b in bodies[lows[2] :])
    profound = [a for a in alarms_of(client, s["id"], admin) if a["type"] == "profound_hypotension"]
    assert len(profound) == 1 and profound[0]["level"] == "urgent"
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()
    assert latest["fallback_reason"] == "rescue_profound_hypotension"


def test_a_session_that_starts_in_profound_hypotension_is_rescued_before_the_window_fills(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"rescue_rate_ml_min": 60.0})
    lows = [18.0 + 0.7 * ((k * 7) % 5) for k in range(12)]
    bodies = send(client, clock, s["id"], admin, lows, start=0)
    assert all(b["recommendation"] is None for b in bodies[:9])  # 10 readings to tell it from artefact
    for body in bodies[9:]:
        assert body["status"] == "ok" and body["recommendation"]["rate_ml_min"] == 60.0
        assert body["recommendation"]["fallback_reason"] == "rescue_profound_hypotension"


def test_an_isolated_low_reading_is_still_an_artefact(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    script(client, s["id"], ScriptedController(10.0))
    send(client, clock, s["id"], admin, [72.0 + 0.3 * (k % 3) for k in range(WINDOW)], start=0)
    body = send(client, clock, s["id"], admin, [20.0], start=WINDOW)[0]
    assert body["recommendation"]["fallback_reason"] == "flagged_input"
    assert [a["type"] for a in alarms_of(client, s["id"], admin)] == ["artefact"]


# -- 2. fallbacks below the floor -------------------------------------------------------------------


def test_a_solver_failure_below_the_floor_holds_the_last_recommended_rate(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    script(client, s["id"], ScriptedController(100.0, lower_mmhg=50.0))
    # advisory: the clinician runs 88.4 of the recommended 100 ml/min; MAP 50-60, below the floor
    maps = [55.0 + 0.4 * (k % 3) for k in range(WINDOW + 1)]
    top = send(client, clock, s["id"], admin, maps, start=0, rate=88.4)[-1]["recommendation"]
    assert top["rate_ml_min"] == 100.0
    script(client, s["id"], ScriptedController(0.0, error=RuntimeError("solver crashed")))
    rec = send(client, clock, s["id"], admin, [55.6], start=WINDOW + 1, rate=88.4)[0]["recommendation"]
    assert rec["fallback_reason"] == "solver_exception" and rec["rate_ml_min"] == 100.0
    assert any("never reduces the rate" in r["message"] for r in rec["reasons"])


# -- 3. the fine-tune gate on flagged held-back data ------------------------------------------------


def test_a_fine_tune_over_flagged_held_back_readings_is_refused_and_keeps_the_model(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, fine_tune={"enabled": False})
    script(client, s["id"], ScriptedController(10.0))
    n, flagged = 300, 70  # 30 min of readings; the held-back 20 % (60) all flushes
    values = [70.0 + 4.0 * ((i // 7) % 3) for i in range(n - flagged)] + [300.0] * flagged
    for first in range(0, n, 100):
        clock.set(T0 + timedelta(seconds=6 * (first + 99)))
        batch = [reading(i, values[i], 10.0) for i in range(first, first + 100)]
        assert post(client, s["id"], admin, batch).status_code == 200
    version = client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["model_version"]
    r = client.post(f"/v1/sessions/{s['id']}/fine-tunes", json={"window_min": 30}, headers=admin)
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["id"], admin)
    assert job["status"] == "SUCCEEDED" and job["result"]["accepted"] is False
    assert "too few valid held-back readings" in job["result"]["reason"]
    assert job["model_version_after"] is None
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["model_version"] == version
    assert "fine_tune_rejected" in [a["type"] for a in alarms_of(client, s["id"], admin)]


# -- 4. alarm episodes and escalation ---------------------------------------------------------------


def test_a_rebleed_after_recovery_raises_a_new_below_floor_alarm(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    script(client, s["id"], ScriptedController(10.0))
    send(client, clock, s["id"], admin, [70.0 + 0.3 * (k % 3) for k in range(WINDOW)], start=0)
    bleed = [66.0, 61.0] + [55.0 + 0.3 * (k % 3) for k in range(10)] + [61.0, 58.0, 62.0, 64.0, 67.0]
    recovered = [70.0 + 0.3 * (k % 3) for k in range(20)]  # two minutes above the floor
    rebleed = [65.0, 60.0] + [56.0 + 0.3 * (k % 3) for k in range(5)]
    send(client, clock, s["id"], admin, bleed + recovered + rebleed, start=WINDOW)
    below = [a for a in alarms_of(client, s["id"], admin) if a["type"] == "measured_below_floor"]
    assert len(below) == 2 and all(a["active"] for a in below)  # the first one was never acknowledged
    assert below[1]["after_seq"] > WINDOW + len(bleed) + len(recovered)


def _raise_urgent_alarm(
    client: TestClient, admin: dict[str, str], clock: ManualClock, session_id: str
) -> list[dict[str, Any]]:
    """A window of MAP ~55 mmHg (below the floor): the session's urgent alarms it raised."""
    send(client, clock, session_id, admin, [55.0 + 0.3 * (k % 3) for k in range(WINDOW)], start=0)
    return [a for a in alarms_of(client, session_id, admin) if a["level"] == "urgent"]


def test_an_unacknowledged_urgent_alarm_escalates_on_the_stream_and_in_the_audit(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = new_session(client, admin, safety={"escalate_after_min": 1.0})
    script(client, s["id"], ScriptedController(10.0))
    ctx = client.app.state.ctx
    frames: list[dict[str, Any]] = []
    real_publish = ctx.broker.publish
    monkeypatch.setattr(
        ctx.broker,
        "publish",
        lambda sid, frame, *rest, **kw: (
            frames.append(frame.model_dump(mode="json")),
            real_publish(sid, frame, *rest, **kw),
        ),
    )
    urgent = _raise_urgent_alarm(client, admin, clock, s["id"])
    assert [a["type"] for a in urgent] == ["measured_below_floor"]
    runtime = ctx.registry.get(s["id"])
    clock.set(datetime.fromisoformat(urgent[0]["created_at"].replace("Z", "+00:00")) + timedelta(seconds=61))

    def escalations() -> list[dict[str, Any]]:
        return [f for f in frames if f["type"] == "alarm" and "escalation" in f]

    # This call or the watchdog's own tick (it may hold the session's lock just now) escalates.
    ingest.stale_check(ctx, runtime)
    assert wait_until(escalations)
    time.sleep(5 * TEST_WATCHDOG_PERIOD_S)  # several watchdog ticks
    ingest.stale_check(ctx, runtime)  # once per interval, not once per watchdog tick
    assert len(escalations()) == 1 and escalations()[0]["escalation"]["count"] == 1
    assert escalations()[0]["alarm"]["id"] == urgent[0]["id"]
    audit = client.get("/v1/audit", params={"session_id": s["id"]}, headers=admin).json()["items"]
    assert [e["details"]["escalation"] for e in audit if e["action"] == "alarm.escalate"] == [1]
    # acknowledged: no further escalation
    ack = client.post(f"/v1/alarms/{urgent[0]['id']}/ack", json={"by": "dr. a"}, headers=admin)
    assert ack.status_code == 200, ack.text
    clock.advance(300)
    ingest.stale_check(ctx, runtime)
    assert len(escalations()) == 1


def test_the_watchdog_reads_a_sessions_alarms_again_only_when_one_is_due(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The watchdog ticks every second for every session; the escalation query runs once per due time.
    from app.db import repositories

    s = new_session(client, admin, safety={"escalate_after_min": 1.0})
    script(client, s["id"], ScriptedController(10.0))
    ctx = client.app.state.ctx
    urgent = _raise_urgent_alarm(client, admin, clock, s["id"])
    created = datetime.fromisoformat(urgent[0]["created_at"].replace("Z", "+00:00"))
    runtime = ctx.registry.get(s["id"])
    reads: list[str] = []
    real = repositories.unacknowledged_alarms
    monkeypatch.setattr(
        repositories,
        "unacknowledged_alarms",
        lambda db, sid, level: (reads.append(sid), real(db, sid, level))[1],
    )

    def escalations() -> list[int]:
        audit = client.get("/v1/audit", params={"session_id": s["id"]}, headers=admin).json()["items"]
        return sorted(e["details"]["escalation"] for e in audit if e["action"] == "alarm.escalate")

    with runtime.lock:  # the watchdog thread stays out while the clock moves
        alarms.escalate_due(ctx, runtime, clock.now())  # whatever was due by now is escalated
        done = escalations()
        due = created + timedelta(seconds=60.0 * (len(done) + 1))  # the next one, one interval on
        before = len(reads)
        for ahead_s in (50.0, 20.0, 1.0):
            clock.set(max(clock.now(), due - timedelta(seconds=ahead_s)))
            alarms.escalate_due(ctx, runtime, clock.now())
        assert len(reads) == before and escalations() == done  # nothing due: no query
        clock.set(due + timedelta(seconds=1))
        alarms.escalate_due(ctx, runtime, clock.now())
        assert len(reads) == before + 1 and escalations() == [*done, len(done) + 1]
        clock.set(due + timedelta(seconds=30))
        alarms.escalate_due(ctx, runtime, clock.now())
        assert len(reads) == before + 1  # the next is one interval on again


# -- 5. time handling -------------------------------------------------------------------------------


@pytest.mark.parametrize("ahead_s", [60.0, 3600.0])
def test_a_reading_from_the_future_does_not_lock_the_session(
    client: TestClient, admin: dict[str, str], clock: ManualClock, ahead_s: float
) -> None:
    s = new_session(client, admin)
    send(client, clock, s["id"], admin, [70.0, 71.0, 70.5], start=0)
    clock.set(T0 + timedelta(seconds=18))
    future = {**reading(3, 70.0), "time": iso(T0 + timedelta(seconds=18 + ahead_s))}
    r = post(client, s["id"], admin, [future])
    assert r.status_code == 200 and r.json()["readings"][0]["quality_flags"] == ["future_timestamp"]
    body = send(client, clock, s["id"], admin, [70.8, 70.2], start=4)  # correctly stamped again
    # placed in time again (the first one notes the missed slot of the future reading)
    assert [b["readings"][0]["quality_flags"] for b in body] == [["gap_filled"], []]
    session = client.get(f"/v1/sessions/{s['id']}", headers=admin).json()
    assert session["first_reading_time"] == iso(T0)


def test_a_future_first_reading_does_not_set_the_session_start(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    future = {**reading(0, 70.0), "time": iso(T0 + timedelta(hours=2))}
    assert post(client, s["id"], admin, [future]).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["first_reading_time"] is None
    assert post(client, s["id"], admin, [reading(1, 70.0, t0=T0 - timedelta(seconds=6))]).status_code == 200


def test_seq_and_time_jumps_are_bounded(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    too_big = post(client, s["id"], admin, [{**reading(0, 70.0), "seq": 2**53}])
    assert too_big.status_code == 422 and too_big.json()["field"] == "readings.0.seq"
    r1970 = post(client, s["id"], admin, [{**reading(0, 70.0), "time": "1970-01-01T00:00:00Z"}])
    assert r1970.status_code == 422 and "server clock" in r1970.json()["detail"]
    assert post(client, s["id"], admin, [reading(0, 70.0)]).status_code == 200
    gap = post(client, s["id"], admin, [{**reading(1, 70.0), "seq": 5_000_000}])
    assert gap.status_code == 422 and "jumps" in gap.json()["detail"]
    session = client.get(f"/v1/sessions/{s['id']}", headers=admin).json()
    assert session["last_seq"] == 0 and session["readings_count"] == 1  # rejected batches stored nothing
    jobs = client.get(f"/v1/sessions/{s['id']}/jobs", headers=admin).json()["items"]
    assert jobs == []


# -- 6. the readings' own clock ---------------------------------------------------------------------


def test_a_readings_clock_session_runs_faster_than_real_time(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(
        client,
        admin,
        safety={"clock": "readings", "volume_cap_ml_kg": 1.0, "max_step_increase_ml_min": None},
        fine_tune={"enabled": False},
    )
    script(client, s["id"], ScriptedController(80.0))
    clock.set(T0)  # the server clock never moves: a replay of data recorded a year ago, at full speed
    start = T0 - timedelta(days=365)
    bodies = []
    for k in range(WINDOW + 5):
        r = post(client, s["id"], admin, [reading(k, 70.0 + 0.3 * (k % 3), 60.0, t0=start)])
        assert r.status_code == 200, r.text
        bodies.append(r.json())
    assert all(b["readings"][0]["quality_flags"] == [] for b in bodies)
    rec = bodies[-1]["recommendation"]
    assert rec["fallback"] is False and rec["stale"] is False  # fresh on the readings' clock
    # volume on reading time: 24 intervals x 6 s at 60 ml/min = 144 ml > 1 ml/kg x 40 kg
    assert "cap_volume_window" in [c["code"] for c in rec["caps_bound"]]
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin).json()
    assert latest["stale"] is False
    change = client.patch(f"/v1/sessions/{s['id']}", json={"safety": {"clock": "server"}}, headers=admin)
    assert change.status_code == 422 and change.json()["field"] == "safety.clock"


def test_the_readings_clock_schedules_fine_tunes_on_reading_time_with_the_session_seed(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    schedule = {
        "start_min": 2.0,
        "every_min": 30.0,
        "stop_min": 2.0,
        "window_min": 2.0,
        "epochs": 1,
        "seed": 7,
    }
    seeds = []
    for label in ("replay a", "replay b"):
        s = new_session(client, admin, patient_label=label, safety={"clock": "readings"}, fine_tune=schedule)
        script(client, s["id"], ScriptedController(10.0))
        clock.set(T0)
        batch = [reading(k, 70.0 + 0.3 * (k % 3), 10.0, t0=T0 + timedelta(hours=2)) for k in range(25)]
        assert post(client, s["id"], admin, batch).status_code == 200  # 2.4 min of reading time at once
        jobs = client.get(f"/v1/sessions/{s['id']}/jobs", headers=admin).json()["items"]
        assert [j["trigger"] for j in jobs] == ["scheduled"] and jobs[0]["slot_min"] == 2.0
        seeds.append(jobs[0]["params"]["seed"])
        client.app.state.ctx.jobs.wait_idle(120)
    assert seeds[0] == seeds[1]  # the same fine_tune.seed and trigger seq: the same job seed


def test_the_readings_clock_goes_stale_when_the_replay_stops(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"clock": "readings"})
    script(client, s["id"], ScriptedController(10.0))
    clock.set(T0)
    batch = [reading(k, 70.0 + 0.3 * (k % 3), 10.0, t0=T0 + timedelta(days=3)) for k in range(WINDOW)]
    assert post(client, s["id"], admin, batch).status_code == 200
    runtime = client.app.state.ctx.registry.get(s["id"])
    ingest.stale_check(client.app.state.ctx, runtime)
    assert "stale_data" not in [a["type"] for a in alarms_of(client, s["id"], admin)]
    clock.advance(13)  # 13 s of real time without a reading: 2 intervals on the readings' clock
    ingest.stale_check(client.app.state.ctx, runtime)
    assert "stale_data" in [a["type"] for a in alarms_of(client, s["id"], admin)]


def test_readings_clock_reading_times_must_still_increase(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin, safety={"clock": "readings"})
    base = datetime(2020, 1, 1, tzinfo=UTC)
    assert post(client, s["id"], admin, [reading(0, 70.0, t0=base)]).status_code == 200
    back = post(client, s["id"], admin, [reading(1, 70.0, t0=base - timedelta(seconds=60))])
    assert back.status_code == 422
    day = post(client, s["id"], admin, [reading(1, 70.0, t0=base + timedelta(days=2))])
    assert day.status_code == 422 and "jumps" in day.json()["detail"]


def test_the_hold_below_the_floor_survives_a_restart(settings: Any, clock: ManualClock) -> None:
    from app.main import create_app
    from tests.conftest import bearer

    with TestClient(create_app(settings, clock=clock)) as first:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(first, admin)
        script(first, s["id"], ScriptedController(100.0, lower_mmhg=50.0))
        maps = [55.0 + 0.4 * (k % 3) for k in range(WINDOW + 1)]
        top = send(first, clock, s["id"], admin, maps, start=0, rate=88.4)[-1]["recommendation"]
        assert top["rate_ml_min"] == 100.0
    with TestClient(create_app(settings, clock=clock)) as second:
        script(second, s["id"], ScriptedController(0.0, error=RuntimeError("solver crashed")))
        rec = send(second, clock, s["id"], admin, [55.6], start=WINDOW + 1, rate=88.4)[0]["recommendation"]
        assert rec["fallback_reason"] == "solver_exception" and rec["rate_ml_min"] == 100.0
