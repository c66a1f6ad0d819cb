"""Signal-quality checks: every flag, the gap handling and the restorable monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.safety import (
    QualityConfig,
    Reading,
    ReasonCode,
    SignalQualityMonitor,
    check_timestamp,
    check_value,
    is_stale,
    valid_until,
)

CFG = QualityConfig()
DT = CFG.sample_interval_s


def codes(flags) -> set[ReasonCode]:
    return {f.code for f in flags}


def feed(monitor: SignalQualityMonitor, values, *, start_seq: int = 0, start_s: float = 0.0, rate=10.0):
    verdicts = []
    for i, value in enumerate(values):
        t = start_s + (start_seq + i) * DT
        verdicts.append(monitor.observe(Reading(start_seq + i, t, value, rate), now_s=t))
    return verdicts


def noisy(n: int, level: float = 70.0, seed: int = 0) -> list[float]:
    rng = np.random.default_rng(seed)
    return list(level + rng.normal(0.0, 1.5, n))


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (math.nan, {ReasonCode.NON_FINITE_MAP}),
        (math.inf, {ReasonCode.NON_FINITE_MAP}),
        (-math.inf, {ReasonCode.NON_FINITE_MAP}),
        (29.9, {ReasonCode.IMPLAUSIBLE_LOW}),
        (200.1, {ReasonCode.IMPLAUSIBLE_HIGH}),
        (0.0, {ReasonCode.IMPLAUSIBLE_LOW, ReasonCode.ZEROING_ARTEFACT}),
        (-3.0, {ReasonCode.IMPLAUSIBLE_LOW, ReasonCode.ZEROING_ARTEFACT}),
        (300.0, {ReasonCode.IMPLAUSIBLE_HIGH, ReasonCode.FLUSH_ARTEFACT}),
        (30.0, set()),
        (200.0, set()),
        (75.0, set()),
    ],
)
def test_check_value_flags(value: float, expected: set[ReasonCode]) -> None:
    assert codes(check_value(value, CFG)) == expected


def test_check_timestamp_future_tolerance_and_order() -> None:
    assert codes(check_timestamp(105.0, 100.0, None, CFG)) == set()  # within 5 s tolerance
    assert codes(check_timestamp(105.1, 100.0, None, CFG)) == {ReasonCode.FUTURE_TIMESTAMP}
    assert codes(check_timestamp(50.0, 100.0, 50.0, CFG)) == {ReasonCode.TIME_NOT_INCREASING}
    assert codes(check_timestamp(49.0, 100.0, 50.0, CFG)) == {ReasonCode.TIME_NOT_INCREASING}
    assert codes(check_timestamp(math.nan, 100.0, 50.0, CFG)) == {ReasonCode.TIME_NOT_INCREASING}


def test_flagged_values_never_enter_the_window() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(20))
    good = monitor.last_good_mmhg
    for i, bad in enumerate([math.nan, math.inf, 10.0, 250.0, 0.0, 300.0]):
        verdict = feed(monitor, [bad], start_seq=20 + i)[0]
        assert not verdict.usable and not verdict.run_controller
    window = monitor.encoder_window()
    assert np.all(np.isfinite(window.map_window))
    assert np.all(window.map_window[-6:] == good)  # carried forward, not the artefact
    assert window.filled == 6
    assert not window.ready and window.reason.code == ReasonCode.WINDOW_DEGRADED  # 6 > 5 carried


def test_future_and_duplicate_readings_are_not_placed_in_time() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(20))
    last = monitor.last_time_s
    future = monitor.observe(Reading(20, last + 60.0, 70.0, 10.0), now_s=last + 6.0)
    assert codes(future.flags) == {ReasonCode.FUTURE_TIMESTAMP} and not future.usable
    duplicate = monitor.observe(Reading(21, last, 70.0, 10.0), now_s=last + 6.0)
    assert codes(duplicate.flags) == {ReasonCode.TIME_NOT_INCREASING} and not duplicate.usable
    assert monitor.last_time_s == last
    assert future.valid_until_s == valid_until(last, CFG)


def test_flat_line_flags_the_tenth_identical_reading() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(20))
    verdicts = feed(monitor, [68.0] * 12, start_seq=20)
    flagged = [ReasonCode.FLAT_LINE in codes(v.flags) for v in verdicts]
    assert flagged == [False] * 9 + [True] * 3
    assert all(not v.usable for v in verdicts[9:])
    after = feed(monitor, [68.5], start_seq=32)[0]
    assert after.usable and ReasonCode.FLAT_LINE not in codes(after.flags)


def test_spike_is_held_out_then_recognised_when_it_returns() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, [70.0, 70.5, 69.5, 70.2, 69.8] * 4)
    up, up2, back = feed(monitor, [105.0, 104.0, 70.1], start_seq=20)
    assert codes(up.flags) == {ReasonCode.SUSPECT_JUMP} and not up.usable
    assert codes(up2.flags) == {ReasonCode.SUSPECT_JUMP} and not up2.usable
    assert codes(back.flags) == {ReasonCode.SPIKE} and back.usable and back.run_controller
    assert np.all(monitor.encoder_window().map_window <= 71.0)  # the spike never reached the model
    down = feed(monitor, [40.0], start_seq=23)[0]
    assert codes(down.flags) == {ReasonCode.SUSPECT_JUMP}


def test_persistent_jump_becomes_a_level_shift_and_is_restored_to_the_window() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, [70.0, 70.5, 69.5, 70.2, 69.8] * 4)
    verdicts = feed(monitor, [90.0, 90.4, 89.6, 90.2, 90.1, 90.3], start_seq=20)
    assert [codes(v.flags) for v in verdicts[:4]] == [{ReasonCode.SUSPECT_JUMP}] * 4
    assert codes(verdicts[4].flags) == {ReasonCode.LEVEL_SHIFT} and verdicts[4].usable
    assert verdicts[5].flags == () and verdicts[5].usable
    window = monitor.encoder_window()
    assert window.filled == 0 and window.ready
    assert np.allclose(window.map_window[-6:], [90.0, 90.4, 89.6, 90.2, 90.1, 90.3])


def test_short_gap_is_filled_by_carrying_the_last_good_value() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(20))
    good = monitor.last_good_mmhg
    verdict = monitor.observe(Reading(20, 22 * DT, 71.0, 15.0), now_s=22 * DT)  # 2 samples missed
    assert codes(verdict.flags) == {ReasonCode.GAP_FILLED} and verdict.usable and verdict.run_controller
    window = monitor.encoder_window()
    assert window.filled == 2
    assert list(window.map_window[-3:]) == [good, good, 71.0]
    assert list(window.infusion_window[-3:]) == [15.0, 15.0, 15.0]


def test_long_gap_restarts_the_warm_up() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(20))
    verdict = monitor.observe(Reading(20, 24 * DT, 71.0, 15.0), now_s=24 * DT)  # 4 samples missed
    assert ReasonCode.GAP_RESET in codes(verdict.flags)
    window = monitor.encoder_window()
    assert not window.ready and window.readings_needed == CFG.window - 1
    assert window.reason is not None and window.reason.code == ReasonCode.WARMING_UP
    verdicts = feed(monitor, noisy(19, seed=3), start_seq=25)
    assert [v.run_controller for v in verdicts] == [False] * 18 + [True]


def test_warm_up_counts_readings_needed() -> None:
    monitor = SignalQualityMonitor(CFG)
    verdicts = feed(monitor, noisy(20))
    assert monitor.encoder_window().readings_needed == 0
    assert [v.run_controller for v in verdicts] == [False] * 19 + [True]


def test_stale_rule_and_valid_until() -> None:
    assert valid_until(100.0, CFG) == 112.0
    assert not is_stale(None, 1e9, CFG)
    assert not is_stale(100.0, 111.99, CFG)
    assert is_stale(100.0, 112.0, CFG)  # the second missed sample
    assert is_stale(100.0, math.nan, CFG)  # an unknown clock is treated as stale


def test_restore_rebuilds_the_same_window_and_run_state() -> None:
    values = [*noisy(15), 68.0, 68.0, 68.0, 68.0, 68.0, 68.0, 68.0, 68.0, 95.0, *noisy(6, seed=2)]
    readings = [Reading(i, i * DT, v, 10.0 + i, received_s=i * DT) for i, v in enumerate(values)]
    live = SignalQualityMonitor(CFG)
    for r in readings:
        live.observe(r, now_s=r.received_s)
    restored = SignalQualityMonitor.restore(CFG, reversed(readings))
    a, b = live.encoder_window(), restored.encoder_window()
    assert np.array_equal(a.map_window, b.map_window) and np.array_equal(a.infusion_window, b.infusion_window)
    assert (a.ready, a.filled) == (b.ready, b.filled)
    nxt = Reading(len(values), len(values) * DT, 68.0, 5.0)
    assert live.observe(nxt, nxt.time_s) == restored.observe(nxt, nxt.time_s)


def test_bad_delivered_rate_is_sanitised() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, noisy(19))
    monitor.observe(Reading(19, 19 * DT, 70.0, math.nan), now_s=19 * DT)
    monitor.observe(Reading(20, 20 * DT, 70.0, -5.0), now_s=20 * DT)
    window = monitor.encoder_window()
    assert np.all(np.isfinite(window.infusion_window)) and window.infusion_window.min() >= 0.0


def test_a_large_jump_must_persist_longer_before_it_is_believed() -> None:
    monitor = SignalQualityMonitor(CFG)
    feed(monitor, [80.0, 80.5, 79.5, 80.2, 79.8] * 4)
    plateau = feed(monitor, [185.0, 184.0, 186.0, 185.5, 184.5, 185.2], start_seq=20)  # a 6-sample artefact
    assert all(not v.usable for v in plateau)
    back = feed(monitor, [80.3], start_seq=26)[0]
    assert codes(back.flags) == {ReasonCode.SPIKE} and back.usable
    monitor2 = SignalQualityMonitor(CFG)
    feed(monitor2, [80.0, 80.5, 79.5, 80.2, 79.8] * 4)
    real = feed(monitor2, [120.0 + 0.1 * i for i in range(10)], start_seq=20)
    assert [v.usable for v in real] == [False] * 9 + [True]
    assert codes(real[-1].flags) == {ReasonCode.LEVEL_SHIFT}


def test_screening_against_the_generator_artefacts() -> None:
    from models.physiology.cohort import DEFAULT_SEED
    from models.safety.screening import screen_cohorts

    result = screen_cohorts(DEFAULT_SEED, species=("sheep",))  # the human cohort: `models safety screen`
    for row in result["cohorts"]:
        assert row["artefact_samples"] > 0
        assert row["sensitivity_pct"] >= 95.0, row
        assert row["false_hold_pct"] <= 0.1, row


def test_the_monitor_keeps_every_reading_the_controller_asks_for() -> None:
    """The controller's disturbance fit reads ``history_length`` readings; a shorter history in the
    service would fit a shorter stretch than the closed-loop reports did (tests/test_e2e_api_closed_loop.py)."""
    from models.control import make_controller
    from models.safety.config import QualityConfig
    from models.ssm.checkpoints import load_uvae_ssm

    uvae, _ = load_uvae_ssm()
    for kind in ("srbf", "sq", "q"):
        assert QualityConfig().history >= make_controller(kind, uvae).history_length, kind
