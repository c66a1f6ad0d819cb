"""Online estimate of the unmeasured disturbance (bleeding, refill, drift) for the UVAE-SSM.

The UVAE-SSM's transition takes a disturbance rate ``d`` in ml/min beside the infusion (in training,
the study protocol's recorded bleeding). At the bedside ``d`` is not measured, so it is estimated from
MAP and infusion only, by a moving-horizon estimate with a random-walk prior:

    d_k = argmin_d  sum_{j=1..M} (y_{k-M+j} - yhat_{k-M+j}(d))^2 / s_y^2  +  (d - d_{k-1})^2 / s_d^2

where ``yhat(d)`` rolls the model ``M`` steps from the state encoded at ``k - M`` under the recorded
infusion and a constant ``d``. A few Gauss-Newton steps solve it (one unknown). This is the classic
offset-free construction (Muske & Badgwell 2002; Pannocchia & Rawlings 2003): under a constant
disturbance the estimate settles where the model's predictions are unbiased, so a controller that
drives the *predicted* MAP to the target drives the *measured* MAP there too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.control.network import NumpyUVAESSM


@dataclass(frozen=True)
class DisturbanceConfig:
    fit_steps: int = 30  # M: readings the estimate explains (3 min)
    measurement_sd_mmhg: float = 0.7  # s_y: reading noise plus the model's short-term error
    random_walk_sd_ml_min: float = 3.0  # s_d: how far the disturbance may move between two readings
    lower_ml_min: float = -60.0  # net gain (refill, fluid shift) down to this
    upper_ml_min: float = 250.0  # a massive bleed
    gauss_newton_steps: int = 1  # the prediction is nearly linear in d; the prior is the last estimate
    probe_ml_min: float = 5.0  # finite-difference step for d yhat / d d

    @property
    def history_length(self) -> int:
        """Readings the estimate needs: one encoder window before the fitted stretch (added by the model)."""
        return self.fit_steps


@dataclass(frozen=True)
class DisturbanceEstimate:
    value_ml_min: float
    sd_ml_min: float  # posterior std of the estimate (Gauss-Newton)
    residual_rms_mmhg: float  # fit of the M readings at the estimate
    fitted: bool  # False: too little history, the prior was returned


def estimate_disturbance(
    model: NumpyUVAESSM,
    map_history_mmhg: np.ndarray,
    infusion_history_ml_min: np.ndarray,
    prior_ml_min: float,
    config: DisturbanceConfig | None = None,
) -> DisturbanceEstimate:
    """The moving-horizon estimate at the newest reading of the history.

    ``map_history_mmhg = y[k-T+1..k]`` and ``infusion_history_ml_min = u[k-T..k-1]`` (the encoder's
    window convention, stretched to ``T`` readings); ``T >= window + fit_steps`` fits, shorter returns
    the prior.
    """
    cfg = config or DisturbanceConfig()
    y = np.asarray(map_history_mmhg, dtype=np.float64)
    u = np.asarray(infusion_history_ml_min, dtype=np.float64)
    n, m = model.window, cfg.fit_steps
    prior = (
        float(np.clip(prior_ml_min, cfg.lower_ml_min, cfg.upper_ml_min))
        if math.isfinite(prior_ml_min)
        else 0.0
    )
    if y.shape != u.shape or y.ndim != 1:
        raise ValueError("the MAP and infusion histories must be 1-D and of equal length")
    if y.size < n + m or not (np.all(np.isfinite(y[-(n + m) :])) and np.all(np.isfinite(u[-(n + m) :]))):
        return DisturbanceEstimate(prior, cfg.random_walk_sd_ml_min, math.nan, False)
    # reading index t in the history: y[t]; the start state is encoded at t0 = T - 1 - m
    t0 = y.size - 1 - m
    mu_x, _ = model.encode(y[t0 - n + 1 : t0 + 1], u[t0 - n + 1 : t0 + 1])
    rates = u[t0 + 1 :]  # u[k-m..k-1]: the rates running after the start state
    target = y[t0 + 1 :]
    inv_y, inv_d = 1.0 / cfg.measurement_sd_mmhg**2, 1.0 / cfg.random_walk_sd_ml_min**2

    def predict(d: float) -> np.ndarray:
        return model.rollout(mu_x, rates, with_jacobian=False, disturbance_ml_min=d).mu_mmhg[0]

    d = prior
    information = inv_d
    residual = target - predict(d)
    for _ in range(cfg.gauss_newton_steps):
        slope = (predict(d + cfg.probe_ml_min) - (target - residual)) / cfg.probe_ml_min
        information = float(slope @ slope) * inv_y + inv_d
        gradient = float(slope @ residual) * inv_y - (d - prior) * inv_d
        d_new = float(np.clip(d + gradient / information, cfg.lower_ml_min, cfg.upper_ml_min))
        if not math.isfinite(d_new):
            return DisturbanceEstimate(prior, cfg.random_walk_sd_ml_min, math.nan, False)
        residual = residual - slope * (d_new - d)  # linearised: the fit at the new estimate
        d = d_new
    rms = float(np.sqrt(np.mean(residual**2)))
    return DisturbanceEstimate(d, 1.0 / math.sqrt(information), rms, True)
