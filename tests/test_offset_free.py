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


def _map_from_the_model(
    net: NumpyUVAESSM,
    rng: np.random.Generator,
    u: np.ndarray,
    *,
    start_mmhg: float,
    noise_sd: float,
    disturbance_ml_min: float | np.ndarray,
    start_rates: np.ndarray | None = None,
    start_noise_sd: float | None = None,
) -> np.ndarray:
    """MAP the model itself predicts under the rates ``u`` and a disturbance (a constant, or one value per
    reading), from 20 noisy readings at ``start_mmhg``, with measurement noise: the estimate's own world."""
    n = u.size
    y = np.empty(n)
    y[:20] = start_mmhg + (noise_sd if start_noise_sd is None else start_noise_sd) * rng.standard_normal(20)
    x, _ = net.encode(y[:20], u[:20] if start_rates is None else start_rates)
    d = disturbance_ml_min if np.ndim(disturbance_ml_min) == 0 else np.asarray(disturbance_ml_min)[19:-1]
    y[20:] = net.rollout(x, u[19:-1], with_jacobian=False, disturbance_ml_min=d).mu_mmhg[0][: n - 20]
    y[20:] += noise_sd * rng.standard_normal(n - 20)
    return y


def test_the_disturbance_estimate_recovers_a_constant_disturbance_of_the_model_itself(models) -> None:
    uvae, _ = models
    net = NumpyUVAESSM(uvae)
    rng = np.random.default_rng(3)
    n = 200
    u = np.repeat(rng.choice([20.0, 40.0, 60.0], size=n // 20), 20)
    true_d = 30.0
    y = _map_from_the_model(
        net, rng, u, start_mmhg=75.0, noise_sd=0.3, disturbance_ml_min=true_d, start_rates=np.full(20, 40.0)
    )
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


def test_the_estimate_fits_the_finite_stretch_after_a_flagged_reading(models) -> None:
    """A flagged (NaN) reading shortens the fit to the readings after it instead of dropping the estimate,
    and a history too short for the minimum fit returns the prior, marked unfitted."""
    from models.control.disturbance import DisturbanceConfig

    uvae, _ = models
    net = NumpyUVAESSM(uvae)
    rng = np.random.default_rng(5)
    n = 220
    u = np.full(n, 30.0)
    true_d = 25.0
    y = _map_from_the_model(
        net, rng, u, start_mmhg=75.0, noise_sd=0.2, disturbance_ml_min=true_d, start_noise_sd=0.3
    )
    cfg = DisturbanceConfig(fit_steps=150, min_fit_steps=30)
    whole = estimate_disturbance(net, y, u, 0.0, cfg)
    assert whole.fitted
    flagged = y.copy()
    flagged[n - 70] = np.nan  # 69 finite readings after it: 49 of them fit after one encoder window
    after_flag = estimate_disturbance(net, flagged, u, 0.0, cfg)
    assert after_flag.fitted and np.isfinite(after_flag.value_ml_min)
    assert after_flag.value_ml_min > 5.0  # it still sees the loss (the prior was 0)
    flagged[n - 40] = np.nan  # 39 finite readings: 19 after one window, below the minimum fit
    too_short = estimate_disturbance(net, flagged, u, 7.0, cfg)
    assert not too_short.fitted and too_short.value_ml_min == 7.0


def test_the_reference_path_starts_at_the_reading_or_the_floor_and_approaches_the_target() -> None:
    from models.control.problem import reference_path

    cfg = ControllerConfig(reference_tau_min=2.0, horizon=20, target_mmhg=80.0, floor_mmhg=60.0)
    path = reference_path(cfg, 70.0)
    assert path is not None and path.shape == (20,)
    assert 70.0 < path[0] < path[-1] < 80.0 and np.all(np.diff(path) > 0)
    # after one time constant (2 min = 20 steps) 1/e of the gap is left
    assert path[-1] == pytest.approx(80.0 - 10.0 * np.exp(-1.0), abs=1e-9)
    below_floor = reference_path(cfg, 45.0)
    assert below_floor is not None and below_floor[0] > 60.0  # hypotensive: no slowing below the floor
    above = reference_path(cfg, 90.0)
    assert above is not None and np.all(np.diff(above) < 0) and above[-1] > 80.0
    assert reference_path(ControllerConfig(reference_tau_min=0.0), 70.0) is None
    assert reference_path(cfg, float("nan")) is None
    with pytest.raises(ValueError, match="reference_tau_min"):
        ControllerConfig(reference_tau_min=-1.0)


def test_change_detection_follows_a_new_bleed_at_once_and_stays_quiet_before_it(models) -> None:
    """The 15-min fit alone would need about 10 min to follow a new bleed; the change detection restarts
    the fit on the newest 3 min, so the estimate follows a fast bleed within a few minutes, and nothing
    is 'detected' while the data agree with the estimate. (A bleed lowering MAP by less than about
    4 mmHg/min stays under the 6 mmHg threshold and is followed by the 15-min fit alone.)"""
    from models.control.disturbance import DisturbanceTracker

    uvae, _ = models
    net = NumpyUVAESSM(uvae)
    rng = np.random.default_rng(11)
    n, step = 420, 300
    u = np.full(n, 30.0)
    # a bleed of 150 ml/min (MAP falls ~4.5 mmHg/min, scenario 4's re-bleed) starts at reading 300
    d = np.where(np.arange(n) >= step, 150.0, 0.0)
    y = _map_from_the_model(net, rng, u, start_mmhg=78.0, noise_sd=0.3, disturbance_ml_min=d)
    tracker = DisturbanceTracker()
    history = 20 + tracker.config.fit_steps
    detected_at: list[int] = []
    values = np.zeros(n)
    for k in range(history, n):
        est = tracker.update(net, y[k - history + 1 : k + 1], u[k - history : k])
        values[k] = est.value_ml_min
        if est.change_detected:
            detected_at.append(k)
    assert not [k for k in detected_at if k < step], "a change was detected before the bleed"
    assert detected_at and detected_at[0] - step <= 40, detected_at[:3]
    assert values[step + 60] > 100.0  # 6 min after the start the estimate has followed most of it


def test_a_recovery_restarts_the_fit_at_a_smaller_offset_than_a_fall(models) -> None:
    """MAP above the prediction (a bleed stopped, refill) restarts the fit at ``recovery_threshold_mmhg``;
    MAP as far below it (a new bleed) needs ``change_threshold_mmhg``: the answer to a recovery, less
    fluid, cannot overshoot, while fluid given on a phantom bleed cannot be taken back."""
    from models.control.disturbance import DisturbanceConfig

    uvae, _ = models
    net = NumpyUVAESSM(uvae)
    rng = np.random.default_rng(5)
    n = 200
    u = np.full(n, 30.0)
    y = _map_from_the_model(net, rng, u, start_mmhg=76.0, noise_sd=0.2, disturbance_ml_min=0.0)
    u_hist = np.concatenate(([30.0], u[:-1]))
    config = DisturbanceConfig(change_threshold_mmhg=6.0, recovery_threshold_mmhg=2.0)
    recent = config.min_fit_steps

    def detected(offset_mmhg: float, cfg: DisturbanceConfig = config) -> bool:
        shifted = y.copy()
        shifted[-recent:] += offset_mmhg
        return estimate_disturbance(net, shifted, u_hist, 0.0, cfg).change_detected

    assert not detected(0.0)
    assert detected(+4.0)  # recovering: above the 2-mmHg recovery threshold
    assert not detected(-4.0)  # falling by as much: below the 6-mmHg change threshold
    assert detected(-8.0)
    symmetric = DisturbanceConfig(change_threshold_mmhg=6.0, recovery_threshold_mmhg=None)
    assert not detected(+4.0, symmetric) and detected(+8.0, symmetric)
