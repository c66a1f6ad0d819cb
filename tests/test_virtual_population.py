"""The plausible virtual population: shipped BNSSM draws screened for rest stability and fluid response."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from models.simulation.patients import make_scenario_patient
from models.simulation.virtual_population import (
    SCREEN_BASELINE_MMHG,
    PlausibilityCriteria,
    VirtualPopulationScreen,
    screen_patient,
)
from models.ssm.bnssm import BNSSM, VirtualPatientGenerator
from models.ssm.checkpoints import load_bnssm

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def shipped() -> BNSSM:
    model, _ = load_bnssm()
    return model


def test_the_screen_refuses_draws_that_drift_at_rest_and_says_why(shipped: BNSSM) -> None:
    criteria = PlausibilityCriteria()
    results = [screen_patient(p, criteria) for p in VirtualPatientGenerator(shipped).draw(10, seed=11)]
    refused = [r for r in results if not r.accepted]
    assert refused, "the shipped posterior has draws that drift at rest (docs/models.md); none was refused"
    for r in refused:
        assert r.reason.startswith(("rest excursion", "fluid rise", "MAP left")), r.reason
        assert (
            r.rest_excursion_mmhg > criteria.rest_band_mmhg
            or r.fluid_rise_mmhg < criteria.responsive_rise_mmhg
        )
    for r in results:
        if r.accepted:
            assert r.rest_excursion_mmhg <= criteria.rest_band_mmhg
            assert r.fluid_rise_mmhg >= criteria.responsive_rise_mmhg


def test_screened_patients_are_stable_at_rest_and_physiological_for_rates_from_0_to_100(
    shipped: BNSSM,
) -> None:
    # The criterion the raw draws fail (tests/test_bnssm.py, strict xfail), from the same held-out window.
    from models.physiology.cohort import make_sheep_cohort

    cohort = make_sheep_cohort()
    record = cohort.subject(cohort.split["held_out"][0])
    k = 300
    window_map = record.map_mmhg[k - shipped.window + 1 : k + 1]
    window_inf = record.infusion_ml_min[k - shipped.window : k]
    screen = VirtualPopulationScreen(VirtualPatientGenerator(shipped))
    for seed in range(2):
        patient = screen.draw(seed).patient
        for rate in (0.0, 25.0, 50.0, 100.0):
            trial = copy.deepcopy(patient)
            trial.reset(window_map, window_inf)
            ys = np.array([trial.step(rate) for _ in range(1500)])
            assert np.all((ys >= 20.0) & (ys <= 200.0)), (seed, rate, ys.min(), ys.max())
        trial = copy.deepcopy(patient)
        trial.reset(np.full(shipped.window, SCREEN_BASELINE_MMHG), np.zeros(shipped.window))
        at_rest = np.array([trial.step(0.0) for _ in range(1800)])
        assert np.max(np.abs(at_rest - SCREEN_BASELINE_MMHG)) <= 10.0


def test_scenario_patients_record_the_screen_and_a_seed_reproduces_the_patient(shipped: BNSSM) -> None:
    a = make_scenario_patient("2", "vpg", seed=5, bnssm=shipped)
    b = make_scenario_patient("2", "vpg", seed=5, bnssm=shipped)
    raw = make_scenario_patient("2", "vpg", seed=5, bnssm=shipped, vpg_screen=False)
    screening = a.describe()["screening"]
    assert isinstance(screening, dict)
    assert screening["candidate_index"] == b.describe()["screening"]["candidate_index"]
    assert screening["criteria"]["rest_band_mmhg"] == PlausibilityCriteria().rest_band_mmhg
    assert raw.describe()["screening"] == "raw posterior draw (no plausibility screen)"
    ya = [a.reset()] + [a.step(10.0) for _ in range(200)]
    yb = [b.reset()] + [b.step(10.0) for _ in range(200)]
    np.testing.assert_array_equal(ya, yb)


def test_a_screen_nobody_passes_raises_with_the_last_reason_instead_of_returning_a_raw_draw(
    shipped: BNSSM,
) -> None:
    impossible = PlausibilityCriteria(rest_band_mmhg=0.0, max_draws=3)
    with pytest.raises(
        RuntimeError, match=r"no plausible virtual patient in 3 draws of seed 0.*rest excursion"
    ):
        VirtualPopulationScreen(VirtualPatientGenerator(shipped), impossible).draw(0)
