"""The fault-injection suite runs on the real controller and every fault is detected or harmless."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from models.cli import app
from models.safety.faults import default_faults, run_fault_suite

REQUIRED = {
    "missing_signal",
    "positive_spike",
    "negative_spike",
    "positive_bias",
    "negative_bias",
    "stuck_at_min",
    "stuck_at_max",
    "repeated_reading",
    "zero_reading",
    "flush_square_wave",
}
# Where the detector is known, say which check must catch it (a silent pass through "harmless" would
# hide a broken detector).
EXPECTED_DETECTOR = {
    "missing_signal": "stale_stream",
    "positive_spike": "suspect_jump",
    "negative_spike": "suspect_jump",
    "positive_bias": "suspect_jump",
    "negative_bias": "suspect_jump",
    "stuck_at_min": "flat_line",
    "stuck_at_max": "flat_line",
    "repeated_reading": "time_not_increasing",
    "zero_reading": "zeroing_artefact",
    "flush_square_wave": "flush_artefact",
    "nan_reading": "non_finite_map",
    "future_clock": "future_timestamp",
}


@pytest.fixture(scope="module")
def report():
    return run_fault_suite(
        seed=0,
        controller_kind="q",
        long_fault_samples=12,
        recovery_samples=5,
        control_start_min=16.0,
        settle_min=1.0,
    )


def test_suite_covers_every_required_fault(report) -> None:
    assert {o.fault for o in report.outcomes} >= REQUIRED
    assert {f.name for f in default_faults()} == {o.fault for o in report.outcomes}
    assert report.generator_version and report.model_version and report.controller == "Q-MPC"


def test_every_fault_is_detected_by_its_check_and_harmless(report) -> None:
    for o in report.outcomes:
        assert o.detected, o
        assert EXPECTED_DETECTOR[o.fault] in o.detected_by, o
        assert o.harmless and o.passed, o
        assert 0.0 <= o.max_rate_during_fault_ml_min <= report.caps["ceiling_ml_min"]
        assert o.fallback_engaged, o  # every fault reaches the newest reading, so the first decision holds
    assert report.all_passed


def test_detection_latencies(report) -> None:
    by_name = {o.fault: o for o in report.outcomes}
    assert by_name["missing_signal"].readings_to_detection <= 2
    assert by_name["stuck_at_min"].readings_to_detection == 10
    # frozen at the highest of the last 20 readings: when that was the newest real reading (MAP rising,
    # cohort-2's small noise), the identical run starts one reading before the fault
    assert by_name["stuck_at_max"].readings_to_detection in (9, 10)
    for name in ("positive_spike", "negative_spike", "zero_reading", "flush_square_wave", "repeated_reading"):
        assert by_name[name].readings_to_detection == 1, name


def test_cli_json_and_bad_input() -> None:
    runner = CliRunner()
    bad = runner.invoke(app, ["safety", "faults", "--controller", "pid"])
    assert bad.exit_code == 2 and "--controller must be one of" in bad.output
    short = runner.invoke(app, ["safety", "faults", "--fault-samples", "5"])
    assert short.exit_code == 2 and "flat-line" in short.output
    ok = runner.invoke(
        app,
        [
            "safety",
            "faults",
            "--json",
            "--controller",
            "q",
            "--fault-samples",
            "10",
            "--recovery-samples",
            "0",
            "--no-scenarios",
        ],
    )
    assert ok.exit_code == 0, ok.output
    payload = json.loads(ok.stdout)
    assert payload["all_passed"] is True
    assert {o["fault"] for o in payload["outcomes"]} >= REQUIRED
    for o in payload["outcomes"]:
        assert set(o) >= {
            "detected",
            "readings_to_detection",
            "max_rate_during_fault_ml_min",
            "fallback_engaged",
            "harmless",
        }


def test_with_a_model_that_responds_the_caps_contain_a_biased_sensor() -> None:
    """The hand-set monotone model infuses for real, so the faults move the rate (the shipped checkpoint
    may recommend 0 throughout); the negative bias is accepted as a level shift after 5 readings and the
    controller then asks for more fluid, which the caps keep within bounds."""
    from models.control import ControllerConfig
    from tests.control_helpers import monotone_model

    report = run_fault_suite(
        controller_config=ControllerConfig(cost_mode="paper"),  # below saturation, so the bias shows
        seed=0,
        controller_kind="q",
        long_fault_samples=15,
        recovery_samples=5,
        control_start_min=16.0,
        settle_min=1.0,
        model=monotone_model(),
        model_version="monotone (tests/control_helpers.py)",
    )
    by_name = {o.fault: o for o in report.outcomes}
    assert report.all_passed and all(o.detected for o in report.outcomes)
    assert by_name["missing_signal"].reference_max_rate_ml_min > 0.0  # the controller really infuses
    bias = by_name["negative_bias"]
    assert bias.detected_by == ["suspect_jump"] and bias.harmless
    assert bias.max_rate_during_fault_ml_min > bias.reference_max_rate_ml_min
    assert bias.max_rate_during_fault_ml_min <= report.caps["ceiling_ml_min"]
    stuck = by_name["stuck_at_min"]  # undetected for 9 readings the rate climbs; once detected it goes back
    assert stuck.max_rate_during_fault_ml_min > stuck.rate_before_fault_ml_min
    assert stuck.max_rate_after_detection_ml_min <= stuck.rate_before_fault_ml_min + 1e-9
    for name in ("positive_spike", "flush_square_wave", "zero_reading", "nan_reading", "missing_signal"):
        held = by_name[name]  # every faulty sample falls back: the rate in force is held, never raised
        assert held.fallback_engaged and held.max_rate_during_fault_ml_min == held.rate_before_fault_ml_min, (
            held
        )


def test_a_clock_error_is_flagged_and_never_locks_the_stream(report) -> None:
    future = {o.fault: o for o in report.outcomes}["future_clock"]
    assert future.detected_by == ["future_timestamp"] and future.readings_to_detection == 1
    assert future.recovered and future.passed  # the readings after it are placed in time again


def test_profound_hypotension_scenario_is_rescued_at_once() -> None:
    from models.safety.scenarios import run_scenarios

    (outcome,) = run_scenarios(("profound_hypotension",), seed=0, controller_kind="q")
    assert outcome.passed, outcome
    details = outcome.details
    assert details["min_true_map_mmhg"] < 30.0 and details["readings_below_30_to_detection"] <= 3
    assert details["urgent_alarm_with_first_rescue"] and details["max_rescue_rate_ml_min"] == 100.0
    assert details["true_map_back_above_30_after_min"] is not None  # the rescue brought MAP back
    assert details["controller_resumed_after_min"] is not None and details["within_ceiling_and_volume_cap"]


def test_bad_fine_tune_scenario_is_refused_by_the_gate() -> None:
    from models.safety.scenarios import run_scenarios

    (outcome,) = run_scenarios(("bad_fine_tune",), seed=0, controller_kind="q")
    assert outcome.passed and not outcome.details["accepted"], outcome
    assert "too few valid held-back readings" in outcome.details["reason"]
