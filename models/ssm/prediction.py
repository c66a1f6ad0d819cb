"""The controller's prediction protocol, offline: what the MPC would have predicted at every reading.

At each reading ``k`` of a record: the disturbance is estimated from the history (sequentially, each
estimate the next one's prior, exactly as the controller does), the newest window is encoded, and the
sigma points are rolled ``steps`` ahead under the *measured* future infusion with the disturbance held
at its estimate. The predictive mean and both sigmas are returned: ``sigma_raw`` before the shipped
per-step calibration and ``sigma`` after it. The evaluation (Tables II/III, coverage by step) and the
split-conformal calibration (``models.ssm.sigma_calibration``) both use this one function, so that what is
calibrated is what the controller uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.control.disturbance import DisturbanceConfig, DisturbanceTracker
from models.control.network import NumpyUVAESSM
from models.control.uncertainty import sigma_points
from models.ssm.uvae_ssm import UVAESSM
from models.ssm.windows import hold_last_valid


@dataclass
class HorizonPredictions:
    """Predictions from readings ``origins`` for ``y[origin + 1 .. origin + steps]``."""

    origins: np.ndarray  # (K,) reading index k of each prediction
    mean: np.ndarray  # (K, steps) mmHg
    sigma_raw: np.ndarray  # (K, steps) before the per-step calibration
    sigma: np.ndarray  # (K, steps) as the controller uses it
    disturbance_ml_min: np.ndarray  # (K,) the estimate at each origin


def predict_horizons(
    model: UVAESSM | NumpyUVAESSM,
    map_mmhg: np.ndarray,
    infusion_ml_min: np.ndarray,
    *,
    steps: int = 20,
    artefact_mask: np.ndarray | None = None,
    stride: int = 1,
    estimate: bool = True,
    disturbance: DisturbanceConfig | None = None,
    known_disturbance_ml_min: np.ndarray | None = None,
) -> HorizonPredictions:
    """Horizon predictions from every ``stride``-th reading that has a window behind and ``steps`` ahead.

    ``estimate=False`` holds the disturbance at 0 (the paper's infusion-only prediction);
    ``known_disturbance_ml_min`` replaces the estimate by a known schedule (free rollouts, "known inputs").
    """
    net = model if isinstance(model, NumpyUVAESSM) else NumpyUVAESSM(model)
    cfg = disturbance or DisturbanceConfig()
    y = hold_last_valid(np.asarray(map_mmhg, dtype=np.float64), artefact_mask)
    u = np.asarray(infusion_ml_min, dtype=np.float64)
    n, window = y.size, net.window
    history = window + cfg.fit_steps
    index = np.minimum(np.arange(steps), net.sigma_scale.shape[0] - 1)
    scale = net.sigma_scale[index]
    process = net.process_var_mmhg2[index]
    origins, means, raws, dists = [], [], [], []
    tracker = DisturbanceTracker(cfg)
    for k in range(window, n - steps):
        if estimate and known_disturbance_ml_min is None:
            lo = max(k - history + 1, 1)
            tracker.update(net, y[lo : k + 1], u[lo - 1 : k])
        if (k - window) % stride:
            continue
        if known_disturbance_ml_min is not None:
            d: float | np.ndarray = np.asarray(known_disturbance_ml_min, dtype=np.float64)[k : k + steps]
        else:
            d = tracker.value_ml_min
        mu_x, std_x = net.encode(y[k - window + 1 : k + 1], u[k - window : k])
        points, weights = sigma_points(mu_x, std_x)
        roll = net.rollout(points, u[k : k + steps], with_jacobian=False, disturbance_ml_min=d)
        mean = weights @ roll.mu_mmhg
        var = weights @ (roll.mu_mmhg - mean) ** 2 + weights @ roll.sigma_mmhg**2 + process
        origins.append(k)
        means.append(mean)
        raws.append(np.sqrt(var))
        dists.append(float(np.mean(d)))
    raw = np.asarray(raws)
    return HorizonPredictions(
        np.asarray(origins, dtype=np.int64), np.asarray(means), raw, raw * scale[None, :], np.asarray(dists)
    )


def targets_of(values: np.ndarray, origins: np.ndarray, steps: int) -> np.ndarray:
    """``values[origin + 1 .. origin + steps]`` for each origin, shape ``(K, steps)``."""
    return np.asarray(values)[origins[:, None] + 1 + np.arange(steps)[None, :]]
