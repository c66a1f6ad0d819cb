"""Lumped baseline: exact kinetics, parameter recovery and the evaluation report."""

from __future__ import annotations

import numpy as np
import pytest

from models.cohort import make_human_cohort, make_sheep_cohort
from models.lumped import LumpedParams, evaluate_record, fit_lumped, lumped_report, simulate_lumped


@pytest.fixture(scope="module")
def sheep():
    return make_sheep_cohort()


def test_prediction_matches_a_direct_recursion() -> None:
    params = LumpedParams(
        alpha_u=3.0,
        k_u_per_min=0.06,
        alpha_h=0.8,
        k_h_per_min=0.03,
        gain_mmhg_per_ml_kg=2.0,
        lag_min=1.5,
        map0_mmhg=95.0,
    )
    rng = np.random.default_rng(0)
    u, h = rng.uniform(0, 80, 300), rng.uniform(0, 40, 300)
    dt, weight = 0.1, 40.0
    state = {"vu": 0.0, "ru": 0.0, "vh": 0.0, "rh": 0.0}
    pressure, expected = 0.0, [95.0]
    for k in range(299):
        for channel, w, alpha, kk in (("u", u[k], 3.0, 0.06), ("h", -h[k], 0.8, 0.03)):
            a = np.exp(-kk * dt)
            br = dt / (1 + alpha)
            bv = (1 - a) / kk * alpha / (1 + alpha) + br
            v, r = state["v" + channel], state["r" + channel]
            state["v" + channel], state["r" + channel] = a * v + (1 - a) * r + bv * w, r + br * w
        c = 1 - np.exp(-dt / 1.5)
        pressure += c * (2.0 * (state["vu"] + state["vh"]) / weight - pressure)
        expected.append(95.0 + pressure)
    np.testing.assert_allclose(simulate_lumped(params, u, h, weight, dt), expected, rtol=1e-10)


def test_fit_recovers_parameters_from_lumped_data(sheep) -> None:
    record = sheep.subjects[3]
    truth = LumpedParams(
        alpha_u=2.5,
        k_u_per_min=0.07,
        alpha_h=0.9,
        k_h_per_min=0.02,
        gain_mmhg_per_ml_kg=1.8,
        lag_min=1.2,
        map0_mmhg=98.0,
    )
    clean = simulate_lumped(truth, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg)
    noisy = clean + np.random.default_rng(1).normal(0.0, 0.5, clean.size)
    fit = fit_lumped(noisy, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg)
    assert fit.success
    for name, value in truth.__dict__.items():
        assert getattr(fit.params, name) == pytest.approx(value, rel=0.1), name


def test_report_has_the_paper_shape(sheep) -> None:
    report = lumped_report(sheep, make_human_cohort(), None)
    assert list(report["animal"]) == ["Subject1", "Subject2"]
    assert list(report["human"]) == [f"Subject{i}" for i in range(1, 7)]
    for scores in [*report["animal"].values(), *report["human"].values()]:
        assert set(scores) == {"rmse", "mae", "mdape"}
        assert 0.0 < scores["mdape"] <= scores["mae"] <= scores["rmse"] < 30.0
    assert report["cohort"]["seed"] == sheep.seed


def test_fit_beats_a_constant_prediction(sheep) -> None:
    record = sheep.in_split("held_out")[0]
    scores, _ = evaluate_record(record)
    valid = ~record.artefact_mask
    constant = np.full(valid.sum(), np.median(record.map_mmhg[valid]))
    constant_rmse = 100 * np.sqrt(
        np.mean(((constant - record.map_mmhg[valid]) / record.map_mmhg[valid]) ** 2)
    )
    assert scores["rmse"] < 0.5 * constant_rmse
