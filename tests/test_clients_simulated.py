"""Building simulated patients and the driver's clock settings (no server needed)."""

from __future__ import annotations

import math

import pytest

from clients.simulated_patient.driver import DriveConfig, session_options
from clients.simulated_patient.patients import make_patients


def test_mixed_patients_alternate_kinds_and_scenarios_with_their_own_seeds() -> None:
    patients = make_patients(4, kind="mixed", scenarios=("1", "4"), seed=7)
    assert [p.kind for p in patients] == ["vpg", "cohort", "vpg", "cohort"]
    assert [p.scenario for p in patients] == ["1", "4", "1", "4"]
    assert [p.seed for p in patients] == [7, 8, 9, 10]
    assert all(p.weight_kg > 0 for p in patients)


def test_same_seed_gives_the_same_patients() -> None:
    def trajectory(seed: int) -> list[float]:
        (sim,) = make_patients(1, kind="cohort", scenarios=("1",), seed=seed)
        first = sim.patient.reset()
        return [first] + [sim.patient.step(0.0) for _ in range(100)]

    assert trajectory(3) == trajectory(3)
    assert trajectory(3) != trajectory(4)
    bleed = trajectory(3)
    assert bleed[-1] < bleed[0] - 15.0  # scenario 1 bleeds from t = 0 (4 mmHg/min for 15 min)


@pytest.mark.parametrize(("kind", "scenarios"), [("robot", ("1",)), ("cohort", ("9",)), ("cohort", ())])
def test_bad_patient_requests_are_value_errors(kind: str, scenarios: tuple[str, ...]) -> None:
    with pytest.raises(ValueError):
        make_patients(2, kind=kind, scenarios=scenarios, seed=0)


@pytest.mark.parametrize(
    ("accelerate", "interval_s", "sample_interval_s"),
    [
        (1.0, 6.0, 6.0),
        (3.0, 2.0, 2.0),
        (6.0, 1.0, 1.0),
        (60.0, 0.1, 1.0),
        (math.inf, 0.0, 6.0),
        (0.5, 12.0, 12.0),
    ],
)
def test_clock_sets_the_session_interval_within_the_service_range(
    accelerate: float, interval_s: float, sample_interval_s: float
) -> None:
    config = DriveConfig(accelerate=accelerate)
    assert config.interval_s == pytest.approx(interval_s)
    assert config.sample_interval_s == pytest.approx(sample_interval_s)


def test_fine_tune_schedule_follows_the_clock() -> None:
    (sim,) = make_patients(1, kind="cohort", scenarios=("2",), seed=1)
    off = session_options(DriveConfig(), sim)
    assert off["fine_tune"] == {"enabled": False} and off["mode"] == "closed_loop"
    fast = session_options(DriveConfig(accelerate=3.0, fine_tune=True), sim)["fine_tune"]
    # A simulated minute lasts 20 s of wall time at 3x: the 60-min fine-tune comes after 20 wall minutes.
    assert fast == {
        "enabled": True,
        "start_min": 20.0,
        "every_min": 10.0,
        "stop_min": 50.0,
        "window_min": 10.0,
    }


def test_invalid_drive_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="transport"):
        DriveConfig(transport="carrier-pigeon")
    with pytest.raises(ValueError, match="accelerate"):
        DriveConfig(accelerate=0.0)
    with pytest.raises(ValueError, match="start_min"):
        DriveConfig(start_min=200.0, duration_min=180.0)


def test_the_readings_clock_stamps_simulated_time_and_keeps_the_paper_schedule() -> None:
    from clients.simulated_patient.driver import _Clock

    (sim,) = make_patients(1, kind="cohort", scenarios=("2",), seed=1)
    config = DriveConfig(accelerate=float("inf"), clock="readings", fine_tune=True, fine_tune_seed=5)
    options = session_options(config, sim)
    assert options["safety"] == {"clock": "readings"} and options["sample_interval_s"] == 6.0
    assert options["fine_tune"]["start_min"] == 60.0 and options["fine_tune"]["seed"] == 5
    clock = _Clock(readings_clock=True)
    assert (clock.stamp(10) - clock.stamp(0)).total_seconds() == 60.0  # 6 s per step, whatever the wall
    assert "safety" not in session_options(DriveConfig(), sim)
    with pytest.raises(ValueError, match="clock"):
        DriveConfig(clock="sundial")
