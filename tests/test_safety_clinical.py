"""Issue 12 in the safety layer: profound hypotension, fallbacks below the floor, alarm episodes."""

from __future__ import annotations

import numpy as np
import pytest

from models.safety import AlarmType, Level, Mode, Reading, ReasonCode, SessionSafety
from tests.safety_helpers import DT_S, T0, FakeControlResult, config, warm_session


def _stream(safety: SessionSafety, values: list[float], *, start_seq: int, t_start: float, rate: float = 0.0):
    """Observe + decide each value (no controller result unless the window allows it)."""
    decisions = []
    for k, value in enumerate(values):
        t = t_start + k * DT_S
        verdict = safety.observe(Reading(start_seq + k, t, value, rate), now_s=t)
        outcome = FakeControlResult(rate_ml_min=10.0) if verdict.run_controller else None
        decisions.append(safety.decide(outcome, verdict, now_s=t + 0.5))
    return decisions


def _falling(start: float, stop: float, step: float) -> list[float]:
    rng = np.random.default_rng(3)
    return [float(v + rng.normal(0, 0.5)) for v in np.arange(start, stop, -step)]


def test_a_consistent_fall_below_30_is_rescued_with_an_urgent_alarm() -> None:
    safety, _, t = warm_session(level=40.0, rate=0.0)
    values = _falling(37.0, 15.0, 2.0)  # 37, 35, ... 17: through 30 mmHg at ~2 mmHg per sample
    decisions = _stream(safety, values, start_seq=20, t_start=t + DT_S)
    first_low = next(i for i, v in enumerate(values) if v < 30.0)
    confirmed = decisions[first_low + 2]  # the 3rd consecutive low reading
    assert confirmed.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION
    profound = [a for a in confirmed.alarms if a.type == AlarmType.PROFOUND_HYPOTENSION]
    assert len(profound) == 1 and profound[0].level == Level.URGENT
    assert any(
        r.code == ReasonCode.RESCUE_PROFOUND_HYPOTENSION and "rescue" in r.detail for r in confirmed.reasons
    )
    # every later low reading keeps the rescue going at u_max (the step limit does not apply to it)
    rescue = decisions[first_low + 2 :]
    assert all(d.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION for d in rescue)
    assert {d.rate_ml_min for d in rescue} == {100.0}
    assert all(a.type != AlarmType.ARTEFACT for d in rescue for a in d.alarms)


def test_rescue_rate_is_configurable_and_holds_in_advisory_mode_too() -> None:
    safety, _, t = warm_session(config(rescue_rate_ml_min=40.0), level=40.0, rate=0.0)
    assert safety.mode == Mode.ADVISORY
    decisions = _stream(safety, _falling(37.0, 15.0, 2.0), start_seq=20, t_start=t + DT_S)
    rescue = [d for d in decisions if d.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION]
    assert rescue and {d.rate_ml_min for d in rescue} == {40.0}


@pytest.mark.parametrize(
    "values",
    [
        [72.0, 20.0, 72.0, 71.0, 72.0],  # one isolated low value
        [72.0, 18.0, 12.0, 20.0, 15.0, 22.0, 72.0, 71.0],  # a sampling low of 5 samples after a normal MAP
        [72.0, 2.0, 1.0, 3.0, 2.0, 72.0],  # zeroing (< 5 mmHg)
    ],
)
def test_artefact_lows_are_not_rescued(values: list[float]) -> None:
    safety, _, t = warm_session(level=72.0, rate=20.0)
    decisions = _stream(safety, values, start_seq=20, t_start=t + DT_S, rate=20.0)
    assert all(d.fallback_reason != ReasonCode.RESCUE_PROFOUND_HYPOTENSION for d in decisions)
    assert all(a.type != AlarmType.PROFOUND_HYPOTENSION for d in decisions for a in d.alarms)


def test_a_stuck_low_value_is_not_rescued_but_a_sustained_varying_low_is() -> None:
    stuck, _, t = warm_session(level=72.0, rate=20.0)
    decisions = _stream(stuck, [20.0] * 12, start_seq=20, t_start=t + DT_S, rate=20.0)
    assert all(d.fallback_reason != ReasonCode.RESCUE_PROFOUND_HYPOTENSION for d in decisions)

    # A session that starts in profound hypotension has no approach to judge: 10 varying lows confirm it.
    fresh = SessionSafety(config())
    lows = [20.0 + 0.7 * ((k * 7) % 5) for k in range(12)]
    decisions = _stream(fresh, lows, start_seq=0, t_start=T0)
    codes = [d.fallback_reason for d in decisions]
    assert ReasonCode.RESCUE_PROFOUND_HYPOTENSION not in codes[:9]
    assert codes[9:] == [ReasonCode.RESCUE_PROFOUND_HYPOTENSION] * 3
    assert decisions[9].rate_ml_min == 100.0


def test_rescue_lasts_until_map_is_back_in_range_and_the_window_refilled() -> None:
    safety, _, t = warm_session(level=40.0, rate=0.0, mode=Mode.CLOSED_LOOP)
    lows = _falling(37.0, 15.0, 2.0)
    up = [float(v) for v in np.arange(18.0, 30.0, 2.0)] + [30.0 + 0.5 * k for k in range(30)]  # < floor
    decisions = _stream(safety, lows + up, start_seq=20, t_start=t + DT_S)
    back = decisions[len(lows) :]
    resumed = next(i for i, d in enumerate(back) if not d.fallback)
    assert resumed > 0 and back[resumed].suggested_rate_ml_min == 10.0  # the controller is back
    assert all(d.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION for d in back[:resumed])
    assert all(d.rate_ml_min == 100.0 for d in back[:resumed])


def test_a_solver_failure_below_the_floor_never_reduces_the_rate() -> None:
    # Advisory: the clinician ran 88.4 of the recommended 100 ml/min; MAP 55 is below the 60 floor.
    safety, _, t = warm_session(level=55.0, rate=88.4)
    verdict = safety.observe(Reading(20, t + DT_S, 55.5, 88.4), now_s=t + DT_S)
    top = safety.decide(
        FakeControlResult(rate_ml_min=100.0, lower_mmhg=np.full(20, 50.0)), verdict, now_s=t + DT_S
    )
    assert top.rate_ml_min == 100.0
    verdict = safety.observe(Reading(21, t + 2 * DT_S, 55.0, 88.4), now_s=t + 2 * DT_S)
    failed = safety.decide(RuntimeError("solver crashed"), verdict, now_s=t + 2 * DT_S)
    assert failed.fallback_reason == ReasonCode.SOLVER_EXCEPTION
    assert failed.rate_ml_min == 100.0
    assert any("never reduces" in r.detail for r in failed.reasons)
    # the watchdog's hold below the floor keeps it too
    stale = safety.check_stale(t + 10 * DT_S)
    assert stale is not None and stale.rate_ml_min == 100.0


def test_a_fallback_above_the_floor_still_holds_the_enacted_rate() -> None:
    safety, _, t = warm_session(level=72.0, rate=20.0)
    verdict = safety.observe(Reading(20, t + DT_S, 72.0, 20.0), now_s=t + DT_S)
    safety.decide(FakeControlResult(rate_ml_min=40.0), verdict, now_s=t + DT_S)
    verdict = safety.observe(Reading(21, t + 2 * DT_S, 72.5, 20.0), now_s=t + 2 * DT_S)
    failed = safety.decide(RuntimeError("solver crashed"), verdict, now_s=t + 2 * DT_S)
    assert failed.rate_ml_min == 20.0  # above the floor the hold is the enacted rate, as before


def test_a_new_breach_after_recovery_raises_a_new_below_floor_alarm() -> None:
    safety, _, t = warm_session(level=72.0, rate=20.0)
    below = [55.0 + 0.3 * (k % 3) for k in range(10)]
    hover = [61.0, 58.0, 62.0, 57.0]  # back and forth across the floor within a minute
    recovered = [70.0 + 0.3 * (k % 3) for k in range(20)]  # two minutes above the floor
    rebleed = [56.0 + 0.3 * (k % 3) for k in range(5)]
    # ramp between levels so the jump check does not hold the readings out
    values = [66.0, 61.0, *below, *hover, 64.0, 67.0, *recovered, 65.0, 60.0, *rebleed]
    decisions = _stream(safety, values, start_seq=20, t_start=t + DT_S, rate=20.0)
    raised = [
        i for i, d in enumerate(decisions) for a in d.alarms if a.type == AlarmType.MEASURED_BELOW_FLOOR
    ]
    assert len(raised) == 2, raised  # the first bleed (with its hovering) and the re-bleed
    assert raised[1] >= len(values) - len(rebleed) - 1
