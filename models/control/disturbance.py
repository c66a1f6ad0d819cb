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
    fit_steps: int = 150  # M: readings the estimate explains (15 min: slow variation averages out)
    min_fit_steps: int = 30  # a shorter history fits over what there is, down to this many readings
    # a change (a bleed starting or stopping): the newest min_fit_steps readings sit further than this
    # from the prediction at the last estimate, on average; the fit then restarts on them alone
    change_threshold_mmhg: float = 6.0
    # the same for readings *above* the prediction (the patient recovering: a bleed stopped, refill);
    # None: change_threshold_mmhg (symmetric: the offline predictions and the training calibration).
    # The controllers use CONTROL_DISTURBANCE, which sets it lower.
    recovery_threshold_mmhg: float | None = None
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


# The controllers' estimate: a recovery restarts the fit at 1.5 mmHg above the prediction, a fall at 6 below.
# The controller's answer to a recovery seen early, less fluid, cannot overshoot, while fluid given on a
# phantom bleed cannot be taken back. 1.5 was chosen on tuning seeds 100-102 (docs/closed_loop.md,
# "Recovery seen sooner").
CONTROL_DISTURBANCE = DisturbanceConfig(recovery_threshold_mmhg=1.5)


@dataclass(frozen=True)
class DisturbanceEstimate:
    value_ml_min: float
    sd_ml_min: float  # posterior std of the estimate (Gauss-Newton)
    residual_rms_mmhg: float  # fit of the M readings at the estimate
    fitted: bool  # False: too little history, the prior was returned
    change_detected: bool = False  # the newest readings left the last estimate: refitted on them alone
    fit_steps: int = 0  # readings the fit explained


def estimate_disturbance(
    model: NumpyUVAESSM,
    map_history_mmhg: np.ndarray,
    infusion_history_ml_min: np.ndarray,
    prior_ml_min: float,
    config: DisturbanceConfig | None = None,
    fit_limit: int | None = None,
) -> DisturbanceEstimate:
    """The moving-horizon estimate at the newest reading of the history.

    ``map_history_mmhg = y[k-T+1..k]`` and ``infusion_history_ml_min = u[k-T..k-1]`` (the encoder's
    window convention, stretched to ``T`` readings). The fit explains the newest ``fit_steps`` readings,
    or fewer where the history is shorter or holds a non-finite value (a flagged reading): the finite
    stretch after it, down to ``min_fit_steps``; below that the prior is returned. ``fit_limit`` caps
    the fit at the readings since the last detected change (the caller counts them).

    Change detection: a long fit averages out the slow variation of MAP, which a 3-min fit mistakes for
    bleeding and refill (and the controller, which cannot give negative fluid, answers every phantom
    bleed with fluid it cannot take back). But a real change must still show at once: when the newest
    ``min_fit_steps`` readings sit further than ``change_threshold_mmhg`` below the prediction at the
    prior on average, or further than ``recovery_threshold_mmhg`` above it, the fit restarts on them
    alone. The asymmetry is the fluid's: a recovery seen early only stops fluid sooner.
    """
    cfg = config or DisturbanceConfig()
    y = np.asarray(map_history_mmhg, dtype=np.float64)
    u = np.asarray(infusion_history_ml_min, dtype=np.float64)
    prior = (
        float(np.clip(prior_ml_min, cfg.lower_ml_min, cfg.upper_ml_min))
        if math.isfinite(prior_ml_min)
        else 0.0
    )
    if y.shape != u.shape or y.ndim != 1:
        raise ValueError("the MAP and infusion histories must be 1-D and of equal length")
    n = model.window
    bad = np.flatnonzero(~(np.isfinite(y) & np.isfinite(u)))
    finite_tail = y.size - (int(bad[-1]) + 1 if bad.size else 0)
    shortest = max(1, min(cfg.min_fit_steps, cfg.fit_steps))
    m = min(
        cfg.fit_steps, finite_tail - n, max(fit_limit, shortest) if fit_limit is not None else cfg.fit_steps
    )
    if m < shortest:
        return DisturbanceEstimate(prior, cfg.random_walk_sd_ml_min, math.nan, False)
    changed = False
    if m > shortest:
        bias = _recent_bias_mmhg(model, y, u, prior, shortest)
        up = cfg.change_threshold_mmhg if cfg.recovery_threshold_mmhg is None else cfg.recovery_threshold_mmhg
        if bias > up or -bias > cfg.change_threshold_mmhg:
            m, changed = shortest, True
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
    return DisturbanceEstimate(d, 1.0 / math.sqrt(information), rms, True, changed, m)


def _recent_bias_mmhg(model: NumpyUVAESSM, y: np.ndarray, u: np.ndarray, d: float, steps: int) -> float:
    """``mean(y - yhat)`` over the newest ``steps`` readings, predicted from the state ``steps`` back
    (positive: MAP above the prediction)."""
    n = model.window
    t0 = y.size - 1 - steps
    mu_x, _ = model.encode(y[t0 - n + 1 : t0 + 1], u[t0 - n + 1 : t0 + 1])
    predicted = model.rollout(mu_x, u[t0 + 1 :], with_jacobian=False, disturbance_ml_min=d).mu_mmhg[0]
    return float(np.mean(y[t0 + 1 :] - predicted))


class DisturbanceTracker:
    """The sequential estimate as a controller runs it, one call per reading: the last estimate is the
    next one's prior, and after a detected change the fit grows back one reading per call."""

    def __init__(self, config: DisturbanceConfig | None = None) -> None:
        self.config = config or DisturbanceConfig()
        self.value_ml_min = 0.0
        self._since_change: int | None = None  # readings since the last detected change (None: none seen)

    def reset(self) -> None:
        self.value_ml_min = 0.0
        self._since_change = None

    def update(
        self, model: NumpyUVAESSM, map_history_mmhg: np.ndarray, infusion_history_ml_min: np.ndarray
    ) -> DisturbanceEstimate:
        estimate = estimate_disturbance(
            model,
            map_history_mmhg,
            infusion_history_ml_min,
            self.value_ml_min,
            self.config,
            fit_limit=self._since_change,
        )
        self.value_ml_min = estimate.value_ml_min
        if estimate.change_detected:
            self._since_change = estimate.fit_steps
        if self._since_change is not None:
            self._since_change += 1
        return estimate
