"""PI titration: the bedside standard the MPCs must beat (docs/control.md, "PI titration").

A proportional-integral law on the latest measured MAP, in position form,

    e_k = target - y_k,      u_k = clip(kp e_k + I_k, 0, u_max),
    I_{k+1} = clip(I_k + ki e_k dt, -u_max, u_max)   only while that does not deepen a saturation,

with dt the window cadence (0.1 min). Anti-windup is conditional integration (the integrator is frozen
while the output sits on a bound and the error pushes further into it) plus back-calculation on the
rate actually applied: when the rate that ran differs from this controller's last output (a safety cap,
a fallback, a clinician override), the integrator is re-seeded so the next output continues from the
applied rate instead of jumping back (bumpless transfer).

The shipped gains come from ``python -m models tune-pi --json`` (``models.control.pi_tuning``): a grid
then Nelder-Mead search on closed-loop runs of the 14 training sheep of ``make_sheep_cohort()``
(cohort-2.0.0, seed 2004) bled by the paper's four scenarios, minimising mean RMSE to 80 mmHg plus the
mean overshoot. The MPCs have no rate-change limit, so none is applied by default either.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from models.control.config import ControllerConfig, ControlResult

PI_NAME = "PI"
# From `python -m models tune-pi --json` (cohort-2.0.0 seed 2004, train split, scenarios 1-4, 180 min,
# grid 4 + 12 Nelder-Mead evaluations): score 12.33 = RMSE 6.56 % + overshoot 5.77 %, 56 runs.
# ki sits on the search range's lower edge (0.02): on these animals integral action mostly buys
# overshoot once spontaneous refill starts, so the tuned law is nearly proportional.
DEFAULT_KP_ML_MIN_PER_MMHG = 4.7943
DEFAULT_KI_ML_MIN2_PER_MMHG = 0.02
BUMPLESS_TOL_ML_MIN = 1e-6


@dataclass(frozen=True)
class PIGains:
    """``kp`` in (ml/min)/mmHg, ``ki`` in (ml/min)/(mmHg min); ``max_step_ml_min`` limits |u_k - u_k-1|."""

    kp: float = DEFAULT_KP_ML_MIN_PER_MMHG
    ki: float = DEFAULT_KI_ML_MIN2_PER_MMHG
    max_step_ml_min: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.kp) and np.isfinite(self.ki)) or self.kp < 0.0 or self.ki < 0.0:
            raise ValueError(f"PI gains must be finite and >= 0, got kp={self.kp}, ki={self.ki}")
        if self.max_step_ml_min is not None and not self.max_step_ml_min > 0.0:
            raise ValueError(f"max_step_ml_min must be positive, got {self.max_step_ml_min}")


class PIController:
    """PI titration with the MPC's interface (``solve``/``reset``/``update_model``, ``name``, ``kind``)."""

    kind = "pi"
    name = PI_NAME

    def __init__(self, gains: PIGains | None = None, config: ControllerConfig | None = None) -> None:
        self.gains = gains or PIGains()
        self.config = config or ControllerConfig()
        self._lock = threading.Lock()
        self._integral = 0.0
        self._last_output: float | None = None
        self._last_error = 0.0

    def update_model(self, model: Any) -> None:
        """No model: a fine-tune swap changes nothing."""

    def reset(self) -> None:
        with self._lock:
            self._integral = 0.0
            self._last_output = None
            self._last_error = 0.0

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult:
        """The rate for the interval starting now, from the last finite MAP reading of the window."""
        started = time.perf_counter()
        cfg, gains = self.config, self.gains
        y_win = np.asarray(map_window, dtype=np.float64).reshape(-1)
        finite = y_win[np.isfinite(y_win)]
        if finite.size == 0:
            raise ValueError("the MAP window holds no finite reading")
        y = float(finite[-1])
        prev = float(previous_rate_ml_min) if np.isfinite(previous_rate_ml_min) else 0.0
        prev = min(max(prev, 0.0), cfg.u_max_ml_min)
        error = cfg.target_mmhg - y
        with self._lock:
            if self._last_output is not None and abs(prev - self._last_output) > BUMPLESS_TOL_ML_MIN:
                # Back-calculation: the rate that ran was not ours; continue from it.
                self._integral = min(
                    max(prev - gains.kp * self._last_error, -cfg.u_max_ml_min), cfg.u_max_ml_min
                )
            raw = gains.kp * error + self._integral
            rate = min(max(raw, 0.0), cfg.u_max_ml_min)
            if gains.max_step_ml_min is not None:  # relative to the rate running now
                rate = min(max(rate, prev - gains.max_step_ml_min), prev + gains.max_step_ml_min)
            saturated_high = raw > cfg.u_max_ml_min and error > 0.0
            saturated_low = raw < 0.0 and error < 0.0
            if not (saturated_high or saturated_low):  # conditional integration
                self._integral = min(
                    max(self._integral + gains.ki * error * cfg.dt_min, -cfg.u_max_ml_min), cfg.u_max_ml_min
                )
            self._last_output = rate
            self._last_error = error
        bound = []
        if rate >= cfg.u_max_ml_min - 1e-9:
            bound.append("u_max")
        if rate <= 1e-9:
            bound.append("u_min")
        # PI makes no prediction: the prediction arrays are empty (not NaN, which the safety
        # supervisor rightly reads as a broken model), the plan is the rate held over the horizon.
        none = np.zeros(0)
        return ControlResult(
            controller=self.name,
            rate_ml_min=float(rate),
            planned_ml_min=np.full(cfg.horizon, float(rate)),
            mean_mmhg=none,
            sigma_mmhg=none.copy(),
            lower_mmhg=none.copy(),
            margin_mmhg=none.copy(),
            min_margin_mmhg=float("nan"),
            constraint_enforced=False,
            constraint_satisfied=False,  # nothing predicted, nothing verified
            solver_status="optimal",
            solver_message=f"PI kp={gains.kp:g} ki={gains.ki:g} on MAP {y:.1f} mmHg",
            iterations=0,
            solve_ms=(time.perf_counter() - started) * 1e3,
            bound=bound,
        )
