"""Layered caps: each binds with its own reason, in order, and none ever raises a rate."""

from __future__ import annotations

import math

import pytest

from models.safety import CapConfig, ReasonCode, VolumeLedger, apply_caps, effective_ceiling_ml_min

CFG = CapConfig(
    u_max_ml_min=100.0,
    session_max_ml_min=60.0,
    max_step_increase_ml_min=20.0,
    volume_cap_ml_per_kg=10.0,
    volume_period_min=30.0,
    weight_kg=40.0,
    step_min=0.1,
)  # volume cap 400 ml per 30 min


def only(outcome, code: ReasonCode) -> None:
    assert [b.code for b in outcome.bindings] == [code]


def test_no_cap_binds_inside_all_limits() -> None:
    out = apply_caps(30.0, CFG, last_enacted_ml_min=20.0, volume_in_period_ml=0.0)
    assert out.rate_ml_min == 30.0 and out.bindings == ()


def test_negative_rate_is_raised_to_zero() -> None:
    out = apply_caps(-4.0, CFG, last_enacted_ml_min=20.0, volume_in_period_ml=0.0)
    only(out, ReasonCode.CAP_NEGATIVE)
    assert out.rate_ml_min == 0.0


def test_absolute_u_max_binds_first_then_the_session_max() -> None:
    cfg = CapConfig(session_max_ml_min=150.0, max_step_increase_ml_min=500.0, volume_cap_ml_per_kg=1000.0)
    out = apply_caps(180.0, cfg, last_enacted_ml_min=0.0, volume_in_period_ml=0.0)
    only(out, ReasonCode.CAP_U_MAX)
    assert out.rate_ml_min == 100.0
    out = apply_caps(180.0, CFG, last_enacted_ml_min=100.0, volume_in_period_ml=0.0)
    assert [b.code for b in out.bindings] == [ReasonCode.CAP_U_MAX, ReasonCode.CAP_SESSION_MAX]
    assert [(b.before_ml_min, b.after_ml_min) for b in out.bindings] == [(180.0, 100.0), (100.0, 60.0)]


def test_session_max_binds_with_its_limit() -> None:
    out = apply_caps(75.0, CFG, last_enacted_ml_min=60.0, volume_in_period_ml=0.0)
    only(out, ReasonCode.CAP_SESSION_MAX)
    assert out.rate_ml_min == 60.0 and out.bindings[0].limit_ml_min == 60.0
    assert "session maximum" in out.bindings[0].detail


def test_step_increase_binds_but_decreases_are_free() -> None:
    out = apply_caps(55.0, CFG, last_enacted_ml_min=10.0, volume_in_period_ml=0.0)
    only(out, ReasonCode.CAP_STEP_CHANGE)
    assert out.rate_ml_min == 30.0 and "+20.0 ml/min" in out.bindings[0].detail
    down = apply_caps(0.0, CFG, last_enacted_ml_min=60.0, volume_in_period_ml=0.0)
    assert down.rate_ml_min == 0.0 and down.bindings == ()
    first = apply_caps(55.0, CFG, last_enacted_ml_min=None, volume_in_period_ml=0.0)
    assert first.rate_ml_min == 55.0  # nothing enacted yet: no step reference
    hold = apply_caps(55.0, CFG, last_enacted_ml_min=10.0, volume_in_period_ml=0.0, limit_step=False)
    assert hold.rate_ml_min == 55.0


def test_volume_cap_binds_on_the_remaining_volume() -> None:
    out = apply_caps(50.0, CFG, last_enacted_ml_min=50.0, volume_in_period_ml=398.0)
    only(out, ReasonCode.CAP_VOLUME_WINDOW)
    assert out.rate_ml_min == pytest.approx(20.0)  # 2 ml left over one 0.1-min step
    assert "398 of 400 ml" in out.bindings[0].detail
    spent = apply_caps(50.0, CFG, last_enacted_ml_min=50.0, volume_in_period_ml=450.0)
    assert spent.rate_ml_min == 0.0
    unknown = apply_caps(50.0, CFG, last_enacted_ml_min=50.0, volume_in_period_ml=math.nan)
    assert unknown.rate_ml_min == 0.0 and unknown.bound(ReasonCode.CAP_VOLUME_WINDOW)


def test_caps_stack_in_order_and_report_each() -> None:
    out = apply_caps(500.0, CFG, last_enacted_ml_min=5.0, volume_in_period_ml=399.0)
    assert [b.code for b in out.bindings] == [
        ReasonCode.CAP_U_MAX,
        ReasonCode.CAP_SESSION_MAX,
        ReasonCode.CAP_STEP_CHANGE,
        ReasonCode.CAP_VOLUME_WINDOW,
    ]
    assert out.rate_ml_min == pytest.approx(10.0)
    for b in out.bindings:
        assert b.after_ml_min <= b.before_ml_min


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_becomes_zero(bad: float) -> None:
    assert apply_caps(bad, CFG, last_enacted_ml_min=bad, volume_in_period_ml=bad).rate_ml_min == 0.0


def test_effective_ceiling_combines_session_max_and_volume() -> None:
    assert effective_ceiling_ml_min(CFG, 0.0) == 60.0
    assert effective_ceiling_ml_min(CFG, 397.0) == pytest.approx(30.0)
    assert effective_ceiling_ml_min(CFG, math.inf) == 0.0


def test_volume_ledger_integrates_overlaps_and_ignores_double_counting() -> None:
    ledger = VolumeLedger()
    ledger.add(0.0, 60.0, 30.0)  # 30 ml
    ledger.add(60.0, 120.0, 60.0)  # 60 ml
    ledger.add(90.0, 120.0, 100.0)  # overlaps the previous interval: ignored
    ledger.add(120.0, 120.0, 50.0)  # empty
    ledger.add(120.0, 180.0, math.nan)  # unknown rate counts as 0
    assert ledger.volume_ml(0.0, 180.0) == pytest.approx(90.0)
    assert ledger.volume_ml(30.0, 90.0) == pytest.approx(15.0 + 30.0)
    assert ledger.last_end_s == 180.0
