"""Offset-free tracking (issue 11 item 2) and the disturbance estimate behind it, on the shipped models.

A constant unmeasured bleed that starts after the controller has settled must not leave MAP below the
target: within 15 min of the step the steady-state error is at most 1 mmHg, with at most 10 %
overshoot, on a virtual patient (BNSSM draw, bleed as its hemorrhage input) and on a cohort-generator
patient (a structure the controller's model never saw).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.control import ControllerConfig, make_controller
from models.control.disturbance import estimate_disturbance
from models.control.network import NumpyUVAESSM
from models.simulation.engine import FineTuneSettings, run_closed_loop
from models.simulation.patients import make_scenario_patient
from models.simulation.scenarios import HemorrhageEvent, Scenario
from models.ssm.checkpoints import load_bnssm, load_uvae_ssm

torch.set_num_threads(1)

STEP_START_MIN = 70.0
# the first bleed brings MAP down; the step bleed is a slow, constant ooze the controller never sees
STEP_BLEED = Scenario(
    "step-bleed",
    (HemorrhageEvent(0.0, 15.0, 2.0), HemorrhageEvent(STEP_START_MIN, 120.0, 0.4)),
    duration_min=100.0,
    fine_tune_times_min=(),
)


@pytest.fixture(scope="module")
def models():
    uvae, _ = load_uvae_ssm()
    bnssm, _ = load_bnssm()
    return uvae, bnssm


def test_the_disturbance_estimate_recovers_a_constant_disturbance_of_the_model_itself(models) -> None:
    uvae, _ = models
    net = NumpyUVAESSM(uvae)
    rng = np.random.default_rng(3)
    n = 200
    u = np.repeat(rng.choice([20.0, 40.0, 60.0], size=n // 20), 20)
    y = np.empty(n)
    y[:20] = 75.0 + 0.3 * rng.standard_normal(20)
    x, _ = net.encode(y[:20], np.full(20, 40.0))
    true_d = 30.0
    mu = net.rollout(x, u[19:-1], with_jacobian=False, disturbance_ml_min=true_d).mu_mmhg[0]
    y[20:] = mu[: n - 20] + 0.3 * rng.standard_normal(n - 20)
    u_hist = np.concatenate(([40.0], u[:-1]))  # u[k-T..k-1] for y[k-T+1..k]
    prior = 0.0
    for k in range(60, n):  # the sequential estimate, as the controller runs it
        prior = estimate_disturbance(net, y[k - 49 : k + 1], u_hist[k - 49 : k + 1], prior).value_ml_min
    assert prior == pytest.approx(true_d, abs=8.0)


@pytest.mark.parametrize("family", ["vpg", "cohort"])
def test_a_step_bleed_settles_at_the_target(models, family: str) -> None:
    uvae, bnssm = models
    patient = make_scenario_patient(STEP_BLEED, family, seed=4, bnssm=bnssm)
    controller = make_controller("srbf", uvae, ControllerConfig(cost_mode="tracking"))
    run = run_closed_loop(patient, controller, uvae, seed=0, fine_tune=FineTuneSettings(enabled=False))
    t, true_map = run.time_min, run.map_true_mmhg
    settled = (t >= STEP_START_MIN + 15.0) & (t <= STEP_BLEED.duration_min)
    error = float(np.mean(true_map[settled]) - 80.0)
    assert abs(error) <= 1.0, f"{family}: steady-state error {error:.2f} mmHg after the step bleed"
    after_activation = t >= 30.0
    overshoot_pct = 100.0 * max(0.0, float(np.max(true_map[after_activation])) - 80.0) / 80.0
    assert overshoot_pct <= 10.0, f"{family}: overshoot {overshoot_pct:.1f} %"
    bleed = patient.hemorrhage_ml_min_at_step(round((STEP_START_MIN + 1.0) / 0.1))
    assert bleed is not None and bleed > 0.0  # the step really bleeds, in ml/min
