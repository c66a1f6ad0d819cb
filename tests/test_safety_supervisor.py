"""The supervisor: fallbacks with reasons, alarms, modes and the stale-stream rule."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from models.safety import (
    AlarmType,
    FallbackPolicy,
    Level,
    Mode,
    Reading,
    ReasonCode,
    SessionSafety,
    SolverTimeout,
    fine_tune_rejected_alarm,
    readings_to_restore,
)
from tests.safety_helpers import DT_S, T0, FakeControlResult, config, warm_session


def alarm_types(decision) -> list[AlarmType]:
    return [a.type for a in decision.alarms]


def test_a_good_result_passes_through_unchanged() -> None:
    safety, verdict, t = warm_session()
    decision = safety.decide(FakeControlResult(rate_ml_min=35.0), verdict, now_s=t + 0.3)
    assert decision.rate_ml_min == 35.0 and decision.suggested_rate_ml_min == 35.0
    assert not decision.fallback and decision.caps_bound == () and decision.alarms == ()
    assert decision.fresh and decision.valid_until_s == t + 2 * DT_S
    assert decision.mode == Mode.ADVISORY and decision.controller == "sRBF-MPC"
    json.dumps(decision.to_dict(), allow_nan=False)


@pytest.mark.parametrize(
    ("outcome", "code"),
    [
        (SolverTimeout("solve exceeded 2.0 s"), ReasonCode.SOLVER_TIMEOUT),
        (TimeoutError(), ReasonCode.SOLVER_TIMEOUT),
        (RuntimeError("SLSQP exploded"), ReasonCode.SOLVER_EXCEPTION),
        (FakeControlResult(rate_ml_min=math.nan), ReasonCode.NON_FINITE_OUTPUT),
        (FakeControlResult(rate_ml_min=math.inf), ReasonCode.NON_FINITE_OUTPUT),
        (FakeControlResult(mean_mmhg=np.array([70.0, math.nan])), ReasonCode.NON_FINITE_OUTPUT),
        (FakeControlResult(solver_status="failed"), ReasonCode.SOLVER_STATUS),
    ],
)
def test_solver_failures_hold_the_last_enacted_rate_and_raise_a_fallback_alarm(outcome, code) -> None:
    safety, verdict, t = warm_session(rate=20.0)
    decision = safety.decide(outcome, verdict, now_s=t + 0.3)
    assert decision.fallback and decision.fallback_reason == code
    assert decision.rate_ml_min == 20.0  # the rate the device reported running
    assert code in {r.code for r in decision.reasons}
    assert alarm_types(decision) == [AlarmType.SOLVER_FALLBACK]
    assert decision.alarms[0].level == Level.WARNING
    json.dumps(decision.to_dict(), allow_nan=False)


def test_safe_rate_policy_and_nothing_enacted() -> None:
    cfg = config(policy=FallbackPolicy.SAFE_RATE, safe_rate_ml_min=12.0)
    safety, verdict, t = warm_session(cfg, rate=40.0)
    assert safety.decide(RuntimeError("x"), verdict, now_s=t).rate_ml_min == 12.0
    fresh = SessionSafety(config(safe_rate_ml_min=7.0))
    v = fresh.observe(Reading(0, T0, 70.0, math.nan), now_s=T0)
    decision = fresh.decide(None, v, now_s=T0)
    assert decision.fallback_reason == ReasonCode.WARMING_UP and decision.rate_ml_min == 7.0


def test_fallback_rate_is_still_capped() -> None:
    cfg = config(u_max_ml_min=30.0)
    safety, verdict, t = warm_session(cfg, rate=80.0)  # the device reports more than the session allows
    decision = safety.decide(RuntimeError("x"), verdict, now_s=t)
    assert decision.rate_ml_min == 30.0
    assert [b.code for b in decision.caps_bound] == [ReasonCode.CAP_SESSION_MAX]


def test_flagged_input_overrides_a_controller_result() -> None:
    safety, _, t = warm_session()
    verdict = safety.observe(Reading(20, t + DT_S, 300.0, 20.0), now_s=t + DT_S)
    decision = safety.decide(FakeControlResult(rate_ml_min=90.0), verdict, now_s=t + DT_S)
    assert decision.fallback_reason == ReasonCode.FLAGGED_INPUT and decision.rate_ml_min == 20.0
    assert alarm_types(decision) == [AlarmType.ARTEFACT]
    assert decision.alarms[0].code == ReasonCode.FLUSH_ARTEFACT
    assert {ReasonCode.IMPLAUSIBLE_HIGH, ReasonCode.FLUSH_ARTEFACT} <= {r.code for r in decision.reasons}


def test_predicted_breach_alarm_only_when_the_maximum_rate_cannot_prevent_it() -> None:
    safety, verdict, t = warm_session(rate=90.0)
    low = np.full(20, 52.0)
    at_max = safety.decide(FakeControlResult(rate_ml_min=100.0, lower_mmhg=low), verdict, now_s=t)
    assert alarm_types(at_max) == [AlarmType.PREDICTED_FLOOR_BREACH]
    assert at_max.alarms[0].level == Level.URGENT and not at_max.fallback
    safety2, verdict2, t2 = warm_session(rate=20.0)
    below_max = safety2.decide(FakeControlResult(rate_ml_min=40.0, lower_mmhg=low), verdict2, now_s=t2)
    assert AlarmType.PREDICTED_FLOOR_BREACH not in alarm_types(below_max)
    # a session maximum of 50 makes 50 "the maximum rate"
    safety3, verdict3, t3 = warm_session(config(u_max_ml_min=50.0), rate=40.0)
    capped = safety3.decide(FakeControlResult(rate_ml_min=70.0, lower_mmhg=low), verdict3, now_s=t3)
    assert alarm_types(capped) == [AlarmType.PREDICTED_FLOOR_BREACH] and capped.rate_ml_min == 50.0


def test_measured_below_floor_is_urgent() -> None:
    safety, verdict, t = warm_session(level=58.0)
    decision = safety.decide(FakeControlResult(), verdict, now_s=t)
    assert alarm_types(decision) == [AlarmType.MEASURED_BELOW_FLOOR]
    assert decision.alarms[0].level == Level.URGENT


def test_alarms_are_edge_triggered_and_cleared() -> None:
    safety, _, t = warm_session()
    raised = []
    cleared = []
    for k, value in enumerate([300.0, 300.0, 300.0, 72.0, 300.0], start=1):
        verdict = safety.observe(Reading(19 + k, t + k * DT_S, value, 20.0), now_s=t + k * DT_S)
        decision = safety.decide(None, verdict, now_s=t + k * DT_S)
        raised.append([a.key for a in decision.alarms])
        cleared.append(list(decision.cleared_alarm_keys))
    key = "artefact:flush_artefact"
    assert raised == [[key], [], [], [], [key]]
    assert cleared == [[], [], [], [key], []]


def test_fine_tune_rejected_alarm_spec() -> None:
    alarm = fine_tune_rejected_alarm("worse on held-back slice", 2.1, 2.6, now_s=T0)
    assert alarm.type == AlarmType.FINE_TUNE_REJECTED and alarm.level == Level.WARNING
    assert alarm.key == "fine_tune_rejected:fine_tune_rejected"
    payload = alarm.to_dict()
    assert payload["detail"]["rmse_after_mmhg"] == 2.6
    json.dumps(payload, allow_nan=False)


def test_mode_is_on_every_decision_and_closed_loop_records_the_enacted_rate() -> None:
    safety, verdict, t = warm_session(rate=20.0)
    safety.set_mode(Mode.CLOSED_LOOP)
    first = safety.decide(FakeControlResult(rate_ml_min=40.0), verdict, now_s=t)
    assert first.mode == Mode.CLOSED_LOOP and safety.last_enacted_rate_ml_min == 40.0
    verdict = safety.observe(Reading(20, t + DT_S, 72.0, 40.0), now_s=t + DT_S)
    second = safety.decide(FakeControlResult(rate_ml_min=90.0), verdict, now_s=t + DT_S)
    assert second.rate_ml_min == 65.0 and second.caps_bound[0].code == ReasonCode.CAP_STEP_CHANGE
    safety.set_mode(Mode.ADVISORY)
    assert safety.decide(FakeControlResult(), verdict, now_s=t + DT_S).mode == Mode.ADVISORY


@pytest.mark.parametrize("mode", [Mode.ADVISORY, Mode.CLOSED_LOOP])
def test_stream_stops_fallback_and_stale_alarm_within_two_missed_samples(mode: Mode) -> None:
    safety, verdict, t_last = warm_session(rate=25.0, mode=mode)
    live = safety.decide(FakeControlResult(rate_ml_min=30.0), verdict, now_s=t_last + 0.2)
    assert live.fresh and live.valid_until_s == t_last + 2 * DT_S
    # The watchdog ticks every second after the stream stops.
    issued = []
    stale_at = None
    for second in range(1, 61):
        now = t_last + second
        decision = safety.check_stale(now)
        if decision is not None:
            issued.append(decision)
            stale_at = stale_at or now
        if now >= live.valid_until_s:
            assert safety.is_stale(now)
    assert stale_at is not None and stale_at <= t_last + 2 * DT_S  # by the second missed sample
    assert len(issued) == 1  # once per silent stretch
    stale = issued[0]
    assert stale.fallback and stale.fallback_reason == ReasonCode.STALE_STREAM and not stale.fresh
    assert stale.valid_until_s <= stale.issued_s
    assert alarm_types(stale) == [AlarmType.STALE_DATA]
    assert stale.alarms[0].level == (Level.URGENT if mode == Mode.CLOSED_LOOP else Level.WARNING)
    expected_hold = 30.0 if mode == Mode.CLOSED_LOOP else 25.0  # pump applied 30; clinician had 25
    assert stale.rate_ml_min == expected_hold
    # Any decision issued afterwards from the old data is not fresh either.
    late = safety.decide(FakeControlResult(rate_ml_min=30.0), verdict, now_s=t_last + 30.0)
    assert not late.fresh and late.valid_until_s < late.issued_s
    assert late.fallback_reason == ReasonCode.STALE_STREAM and late.rate_ml_min == expected_hold
    assert late.alarms == ()  # the stale alarm is already open
    # The stream comes back after a long gap: the alarm clears and the window warms up again.
    back = safety.observe(Reading(99, t_last + 60.0, 72.0, 25.0), now_s=t_last + 60.0)
    assert ReasonCode.GAP_RESET in {f.code for f in back.flags} and not back.run_controller
    resumed = safety.decide(None, back, now_s=t_last + 60.0)
    assert resumed.fallback_reason == ReasonCode.WARMING_UP and resumed.fresh
    assert "stale_data:stale_stream" in resumed.cleared_alarm_keys


def test_stale_hold_respects_the_volume_cap_for_unreported_running_time() -> None:
    cfg = config(volume_cap_ml_per_kg=1.0, volume_period_min=60.0)  # 40 ml per hour
    safety, _, t = warm_session(cfg, rate=0.0)
    safety.record_enacted(100.0, t)
    stale = safety.check_stale(t + 30.0)  # 30 s at 100 ml/min = 50 ml already > 40 ml
    assert stale is not None and stale.rate_ml_min == 0.0
    assert stale.caps_bound[-1].code == ReasonCode.CAP_VOLUME_WINDOW


def test_restore_keeps_the_volume_and_the_last_rate() -> None:
    safety, _, t = warm_session(rate=50.0, n=40)
    readings = [Reading(i, T0 + i * DT_S, 72.0 + 0.1 * (i % 3), 50.0) for i in range(40)]
    restored = SessionSafety.restore(config(), readings)
    assert restored.last_enacted_rate_ml_min == 50.0
    assert restored.state.volume_in_period_ml(t, 60.0) == pytest.approx(
        safety.state.volume_in_period_ml(t, 60.0)
    )
    assert restored.encoder_window().ready


def test_restore_needs_the_whole_volume_period() -> None:
    assert readings_to_restore(sample_interval_s=6.0, volume_period_min=60.0) == 601
    assert (
        readings_to_restore(sample_interval_s=6.0, volume_period_min=1.0) == 50
    )  # window + flat-line history
    assert readings_to_restore(sample_interval_s=math.nan, volume_period_min=60.0) == 50
    # A restart from fewer readings forgets volume: the cap then allows more than it should.
    cfg = config(volume_cap_ml_per_kg=1.0)  # 40 ml per 60 min
    readings = [Reading(i, T0 + i * DT_S, 72.0 + 0.3 * (i % 3), 5.0) for i in range(100)]  # 49.5 ml given
    t = T0 + 99 * DT_S
    full = SessionSafety.restore(
        config(volume_cap_ml_per_kg=1.0),
        readings[-readings_to_restore(sample_interval_s=DT_S, volume_period_min=60.0) :],
    )
    short = SessionSafety.restore(cfg, readings[-60:])
    assert full.state.volume_in_period_ml(t, 60.0) == pytest.approx(49.5)
    assert short.state.volume_in_period_ml(t, 60.0) == pytest.approx(29.5)


def test_a_late_detected_flat_line_goes_back_to_the_rate_before_it() -> None:
    safety, _, t = warm_session(rate=20.0, mode=Mode.CLOSED_LOOP)
    rates = []
    for k in range(1, 11):  # the sensor sticks at 65.0 from reading k=1; flagged at the 10th
        now = t + k * DT_S
        verdict = safety.observe(Reading(19 + k, now, 65.0, safety.last_enacted_rate_ml_min), now_s=now)
        decision = safety.decide(FakeControlResult(rate_ml_min=100.0), verdict, now_s=now + 0.2)
        rates.append(decision.rate_ml_min)
    assert rates[:4] == [45.0, 70.0, 95.0, 100.0]  # the step cap ramps it while nothing looks wrong
    assert decision.fallback_reason == ReasonCode.FLAGGED_INPUT and rates[-1] == 20.0
    assert "before the stuck readings began" in decision.reasons[-1].detail


def test_an_artefact_inside_a_batch_still_raises_the_alarm() -> None:
    safety, _, t = warm_session()
    flush = safety.observe(Reading(20, t + DT_S, 300.0, 20.0), now_s=t + 2 * DT_S)
    clean = safety.observe(Reading(21, t + 2 * DT_S, 72.0, 20.0), now_s=t + 2 * DT_S)
    assert not flush.usable and clean.usable
    decision = safety.decide(FakeControlResult(), clean, now_s=t + 2 * DT_S)  # one decision per batch
    assert not decision.fallback
    assert alarm_types(decision) == [AlarmType.ARTEFACT]
    assert decision.alarms[0].code == ReasonCode.FLUSH_ARTEFACT and decision.alarms[0].seq == 20
    after = safety.observe(Reading(22, t + 3 * DT_S, 72.0, 20.0), now_s=t + 3 * DT_S)
    assert safety.decide(FakeControlResult(), after, now_s=t + 3 * DT_S).cleared_alarm_keys == (
        "artefact:flush_artefact",
    )
