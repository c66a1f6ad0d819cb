"""Metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models import metrics

REFERENCE = np.array([100.0, 80.0, 50.0, 40.0])
VALUES = np.array([110.0, 76.0, 50.0, 46.0])  # PE = +10, -5, 0, +15 %


def test_percentage_errors_by_hand() -> None:
    assert metrics.rmse_pct(VALUES, REFERENCE) == pytest.approx(math.sqrt((100 + 25 + 0 + 225) / 4))
    assert metrics.mae_pct(VALUES, REFERENCE) == pytest.approx(7.5)
    assert metrics.mdape_pct(VALUES, REFERENCE) == pytest.approx(7.5)  # median of 0, 5, 10, 15
    assert metrics.mdpe_pct(VALUES, REFERENCE) == pytest.approx(5.0)  # median of -5, 0, 10, 15
    assert metrics.wobble_pct(VALUES, REFERENCE) == pytest.approx(7.5)  # median of 10, 5, 5, 10


def test_scalar_reference_is_the_target() -> None:
    assert metrics.mdape_pct([72.0, 88.0, 80.0], 80.0) == pytest.approx(10.0)
    assert metrics.prediction_scores([72.0, 88.0], 80.0) == pytest.approx(
        {"rmse": 10.0, "mae": 10.0, "mdape": 10.0}
    )


def test_b60_counts_only_after_activation() -> None:
    time = np.arange(0, 6) * 10.0  # 0 .. 50 min
    pressure = np.array([40.0, 40.0, 40.0, 59.9, 60.0, 80.0])
    assert metrics.b60_pct(pressure, time, start_min=30.0) == pytest.approx(100.0 / 3.0)


def test_total_infusion_volume() -> None:
    assert metrics.total_infusion_ml(np.full(600, 50.0)) == pytest.approx(3000.0)


def test_time_to_target_and_overshoot() -> None:
    time = np.arange(0, 8) * 10.0
    pressure = np.array([50.0, 50.0, 50.0, 70.0, 76.0, 88.0, 82.0, 80.0])
    assert metrics.time_to_target_min(pressure, time, 80.0) == pytest.approx(10.0)  # 76 >= 80 - 5 at 40 min
    assert metrics.overshoot_pct(pressure, time, 80.0) == pytest.approx(10.0)
    assert math.isnan(metrics.time_to_target_min(pressure * 0.5, time, 80.0))
    assert metrics.overshoot_pct(pressure * 0.5, time, 80.0) == 0.0


def test_band_coverage() -> None:
    reference = np.array([0.0, 1.0, 2.0, 3.0, 5.0])
    assert metrics.band_coverage_pct(reference, np.zeros(5), np.ones(5)) == pytest.approx(60.0)
    assert metrics.band_coverage_pct(reference, 0.0, 1.0, k=3.0) == pytest.approx(80.0)
    with pytest.raises(ValueError):
        metrics.band_coverage_pct(reference, 0.0, -1.0)


def test_bad_shapes_are_rejected() -> None:
    with pytest.raises(ValueError):
        metrics.rmse_pct([], [])
    with pytest.raises(ValueError):
        metrics.b60_pct([1.0, 2.0], [0.0])
