"""Lumped baseline: exact kinetics, parameter recovery and the evaluation report."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from models.physiology.cohort import SubjectRecord, make_human_cohort, make_sheep_cohort
from models.physiology.lumped import LumpedParams, evaluate_record, fit_lumped, simulate_lumped
from models.physiology.lumped_kalman import FilterNoise, predict_ahead
from models.physiology.lumped_population import (
    PopulationModel,
    fit_population,
    lumped_population_report,
    lumped_report,
)
from models.physiology.noise_floor import noise_floor_scores

TRUTH = LumpedParams(
    alpha_u=2.5,
    k_u_per_min=0.07,
    alpha_h=0.9,
    k_h_per_min=0.02,
    gain_mmhg_per_ml_kg=1.8,
    lag_min=1.2,
    map0_mmhg=98.0,
)


@pytest.fixture(scope="module")
def sheep():
    return make_sheep_cohort()


@pytest.fixture(scope="module")
def small_model(sheep) -> PopulationModel:
    """A quick population model (3 training sheep, default filter noise) for structure tests."""
    train = sheep.in_split("train")[:3]
    return PopulationModel(fit_population(train), FilterNoise(), 0.0, tuple(r.subject_id for r in train))


def _lumped_record(template: SubjectRecord, map_mmhg: np.ndarray, **changes) -> SubjectRecord:
    return dataclasses.replace(
        template, map_mmhg=map_mmhg, map_true_mmhg=map_mmhg.copy(), artefact_mask=None, **changes
    )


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
    truth = TRUTH
    clean = simulate_lumped(truth, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg)
    noisy = clean + np.random.default_rng(1).normal(0.0, 0.5, clean.size)
    fit = fit_lumped(noisy, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg)
    assert fit.success
    for name, value in truth.__dict__.items():
        assert getattr(fit.params, name) == pytest.approx(value, rel=0.1), name


def test_report_has_the_paper_shape(sheep, small_model) -> None:
    report = lumped_report(sheep, make_human_cohort(), None, model=small_model)
    assert list(report["animal"]) == ["Subject1", "Subject2"]
    assert list(report["human"]) == [f"Subject{i}" for i in range(1, 7)]
    for scores in [*report["animal"].values(), *report["human"].values()]:
        assert set(scores) == {"rmse", "mae", "mdape"}
        assert 0.0 < scores["mdape"] <= scores["mae"] <= scores["rmse"] < 30.0
    assert report["cohort"]["seed"] == sheep.seed
    # the in-sample figures are labelled as such, the old keys stay
    assert report["in_sample"] == {"animal": report["animal"], "human": report["human"]}
    assert {"animal", "human", "in_sample", "population_ahead", "population_free", "noise_floor"} <= set(
        report["protocol"]
    )
    assert "best case" in report["protocol"]["in_sample"]
    for group, names in (("animal", report["animal"]), ("human", report["human"])):
        assert list(report["noise_floor"][group]) == list(names)
        assert list(report["population"][group]) == list(names)


def test_population_report_structure(sheep, small_model) -> None:
    human = make_human_cohort()
    report = lumped_population_report(sheep, human, model=small_model)
    assert list(report["animal"]) == ["Subject1", "Subject2"]
    assert list(report["human"]) == [f"Subject{i}" for i in range(1, 7)]
    assert report["animal"]["Subject1"]["subject_id"] == sheep.split["held_out"][0]
    for entry in [*report["animal"].values(), *report["human"].values()]:
        assert set(entry) == {"subject_id", "ahead", "free", "noise_floor", "noise_floor_ahead_targets"}
        for key in ("ahead", "free", "noise_floor", "noise_floor_ahead_targets"):
            assert set(entry[key]) == {"rmse", "mae", "mdape"}
            assert all(math.isfinite(v) and v > 0 for v in entry[key].values())
        # nothing predicts the measured MAP better than the true MAP does (up to sampling noise)
        assert entry["ahead"]["rmse"] > 0.9 * entry["noise_floor_ahead_targets"]["rmse"]
    assert set(report["params"]) == {
        "alpha_u",
        "k_u_per_min",
        "alpha_h",
        "k_h_per_min",
        "gain_mmhg_per_ml_kg",
        "lag_min",
    }
    assert set(report["filter_noise"]) == {f.name for f in dataclasses.fields(FilterNoise)}
    assert report["training_subjects"] == list(small_model.training_subjects)
    assert not set(report["training_subjects"]) & set(sheep.split["held_out"])
    only = lumped_population_report(sheep, human, "Subject2", model=small_model)
    assert list(only["animal"]) == ["Subject2"] and list(only["human"]) == ["Subject2"]


def test_population_fit_recovers_shared_parameters(sheep) -> None:
    """Records generated by the lumped model itself (own weights, inputs and baselines): shared params back."""
    rng = np.random.default_rng(3)
    records = []
    for template, map0 in zip(sheep.in_split("train")[:4], (92.0, 98.0, 104.0, 101.0), strict=True):
        truth = dataclasses.replace(TRUTH, map0_mmhg=map0)
        clean = simulate_lumped(
            truth, template.infusion_ml_min, template.hemorrhage_ml_min, template.weight_kg
        )
        records.append(_lumped_record(template, clean + rng.normal(0.0, 0.5, clean.size)))
    fit = fit_population(records)
    assert fit.success and fit.n_records == 4
    for name in ("alpha_u", "k_u_per_min", "alpha_h", "k_h_per_min", "gain_mmhg_per_ml_kg", "lag_min"):
        assert getattr(fit.params, name) == pytest.approx(getattr(TRUTH, name), rel=0.1), name
    assert list(fit.map0_mmhg.values()) == pytest.approx([92.0, 98.0, 104.0, 101.0], abs=1.0)


def test_kalman_predictor_is_unbiased_on_a_constant_unmeasured_bleed(sheep) -> None:
    """A constant bleed the predictor never sees: its 2-min-ahead error is centred on zero."""
    template = sheep.in_split("train")[0]
    n = template.map_mmhg.size
    weight = template.weight_kg
    bleed = np.full(n, 0.15 * weight)  # 0.15 ml/kg/min, the whole record
    clean = simulate_lumped(TRUTH, template.infusion_ml_min, bleed, weight)
    noisy = clean + np.random.default_rng(4).normal(0.0, 0.5, n)
    record = _lumped_record(template, noisy, hemorrhage_ml_min=np.zeros(n))
    noise = FilterNoise(disturbance_sd=0.01, measurement_sd_mmhg=0.5, variation_sd_mmhg=0.3)
    targets, predicted = predict_ahead(TRUTH, noise, record)
    late = targets >= 300  # after the disturbance estimate has converged
    error = predicted[late] - clean[targets[late]]
    assert abs(error.mean()) < 0.1
    assert np.sqrt(np.mean(error**2)) < 0.5
    # the same prediction without the disturbance state (d forced to zero) is biased upward
    no_disturbance = FilterNoise(disturbance_sd=1e-9, measurement_sd_mmhg=0.5, variation_sd_mmhg=0.3)
    import models.physiology.lumped_kalman as lumped

    original = lumped.D_PRIOR_SD
    try:
        lumped.D_PRIOR_SD = 1e-9
        _, naive = predict_ahead(TRUTH, no_disturbance, record)
    finally:
        lumped.D_PRIOR_SD = original
    assert (naive[late] - clean[targets[late]]).mean() > 5 * abs(error.mean()) + 0.2


def test_noise_floor_against_a_hand_computation(sheep) -> None:
    template = sheep.subjects[0]
    true = np.array([100.0, 100.0, 100.0, 100.0, 80.0])
    measured = np.array([101.0, 98.0, 250.0, 100.5, 80.0])
    record = dataclasses.replace(
        template,
        map_mmhg=measured,
        map_true_mmhg=true,
        artefact_mask=np.array([False, False, True, False, False]),
    )
    pe = [100 * -1 / 101, 100 * 2 / 98, 100 * -0.5 / 100.5, 0.0]  # the artefact is excluded
    expected = {
        "rmse": math.sqrt(sum(p * p for p in pe) / 4),
        "mae": sum(abs(p) for p in pe) / 4,
        "mdape": (abs(pe[2]) + abs(pe[0])) / 2,
    }
    assert noise_floor_scores(record) == pytest.approx(expected)
    only = noise_floor_scores(record, np.array([1, 2]))  # index 2 is an artefact: only reading 1 left
    assert only == pytest.approx({"rmse": 200 / 98, "mae": 200 / 98, "mdape": 200 / 98})


def test_fit_beats_a_constant_prediction(sheep) -> None:
    record = sheep.in_split("held_out")[0]
    scores, _ = evaluate_record(record)
    valid = ~record.artefact_mask
    constant = np.full(valid.sum(), np.median(record.map_mmhg[valid]))
    constant_rmse = 100 * np.sqrt(
        np.mean(((constant - record.map_mmhg[valid]) / record.map_mmhg[valid]) ** 2)
    )
    assert scores["rmse"] < 0.5 * constant_rmse
