"""The lumped hemodynamic baseline the paper compares against (after Bighamian et al. 2018).

Blood-volume kinetics (Bighamian, Reisner & Hahn 2016), one channel for infused fluid and one for
hemorrhage, each ``dV/dt = w - K (V - r)``, ``dr/dt = w / (1 + alpha)`` discretised exactly by a
zero-order hold; then a *linear* volume-to-pressure gain and a first-order lag:

    MAP_k = MAP0 + p_k,   p_{k+1} = p_k + c (G (V_u + V_h)_{k+1} / weight - p_k),   c = 1 - exp(-dt / tau)

It is deliberately simpler than the generator (no urine, no nonlinear pressure curve, no MAP-dependent
distribution).  Two ways of scoring it (issue 10, item 6):

* in-sample, the lumped model's best case (``evaluate_record``): each subject fitted on its own record
  with ``scipy.optimize.least_squares``, hemorrhage known, predicted open loop from the known inputs;
* population (``models.physiology.lumped_population``): one shared parameter set fitted on the
  training sheep, applied to held-out subjects with only the infusion known.  Protocol A, as the
  UVAE-SSM: a Kalman filter on the linear lumped state space with an unmeasured-disturbance state
  (``models.physiology.lumped_kalman``) estimates the state from the past readings, then the model
  predicts 20 readings (2 min) ahead under the measured infusion (``predict_ahead``).  Protocol B: the
  whole record open loop under the infusion only (``predict_free``).

This module holds the model itself (``simulate_lumped``) and the per-subject fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from models.metrics import prediction_scores
from models.physiology.cohort import Cohort, SubjectRecord, report_names
from models.physiology.patient import DT_MIN, zoh_coefficients


@dataclass(frozen=True)
class LumpedParams:
    alpha_u: float = 3.0  # infused fluid: interstitial / intravascular steady-state ratio
    k_u_per_min: float = 0.05  # infused fluid: distribution rate
    alpha_h: float = 1.0  # hemorrhage refill: ratio
    k_h_per_min: float = 0.03  # hemorrhage refill: rate
    gain_mmhg_per_ml_kg: float = 1.5  # MAP change per ml/kg of blood-volume change
    lag_min: float = 1.0  # first-order lag of MAP behind volume
    map0_mmhg: float = 90.0  # MAP at the start of the record (volume change zero)

    def as_vector(self) -> np.ndarray:
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=float)

    @classmethod
    def from_vector(cls, vector: np.ndarray) -> LumpedParams:
        return cls(*(float(v) for v in vector))


PARAM_NAMES = tuple(f.name for f in fields(LumpedParams))
LOWER = np.array([0.3, 0.005, 0.1, 0.002, 0.0, 0.1, 30.0])
UPPER = np.array([12.0, 0.5, 6.0, 0.3, 10.0, 10.0, 160.0])
HEMORRHAGE_PARAMS = ("alpha_h", "k_h_per_min")


def _channel_volume(w_ml_min: np.ndarray, alpha: float, k_per_min: float, dt_min: float) -> np.ndarray:
    """Blood-volume change V_{k+1} for k = 0..n-1 of one ZOH-discretised Bighamian channel driven by w."""
    a, bv, br = zoh_coefficients(k_per_min, alpha, dt_min)
    # State x = (V, r): V' = a V + (1 - a) r + bv w, r' = r + br w. Transfer function w -> V':
    # V'(z) = (bv + ((1 - a) br - bv) z^-1) / (1 - (1 + a) z^-1 + a z^-2) w(z)
    return lfilter([bv, (1.0 - a) * br - bv], [1.0, -(1.0 + a), a], w_ml_min)


def simulate_lumped(
    params: LumpedParams,
    infusion_ml_min: np.ndarray,
    hemorrhage_ml_min: np.ndarray,
    weight_kg: float,
    dt_min: float = DT_MIN,
) -> np.ndarray:
    """Open-loop MAP prediction over a record of n samples from its n rates (the last one is unused)."""
    u = np.asarray(infusion_ml_min, dtype=float)[:-1]
    h = np.asarray(hemorrhage_ml_min, dtype=float)[:-1]
    volume = _channel_volume(u, params.alpha_u, params.k_u_per_min, dt_min)
    volume = volume + _channel_volume(-h, params.alpha_h, params.k_h_per_min, dt_min)
    c = 1.0 - math.exp(-dt_min / params.lag_min)
    pressure = lfilter([c], [1.0, -(1.0 - c)], params.gain_mmhg_per_ml_kg * volume / weight_kg)
    return params.map0_mmhg + np.concatenate([[0.0], pressure])


@dataclass(frozen=True)
class LumpedFit:
    params: LumpedParams
    success: bool
    cost: float
    n_samples_used: int
    message: str


def fit_lumped(
    map_mmhg: np.ndarray,
    infusion_ml_min: np.ndarray,
    hemorrhage_ml_min: np.ndarray,
    weight_kg: float,
    *,
    valid: np.ndarray | None = None,
    dt_min: float = DT_MIN,
) -> LumpedFit:
    """Least-squares fit of the lumped model to one record (robust soft-L1 loss against stray outliers).

    ``valid`` masks the samples used (e.g. excludes known artefacts).  Without bleeding in the record the
    hemorrhage-channel parameters are not identifiable and stay at their defaults.  Two starting points
    are tried; the lower cost wins.
    """
    y = np.asarray(map_mmhg, dtype=float)
    use = np.ones(y.size, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    has_bleeding = bool(np.any(np.asarray(hemorrhage_ml_min)[:-1] > 0))
    free = np.array([has_bleeding or name not in HEMORRHAGE_PARAMS for name in PARAM_NAMES])
    map0_guess = float(np.median(y[use][: max(10, use[:10].sum())]))

    def residuals(theta: np.ndarray, base: np.ndarray) -> np.ndarray:
        vector = base.copy()
        vector[free] = theta
        predicted = simulate_lumped(
            LumpedParams.from_vector(vector), infusion_ml_min, hemorrhage_ml_min, weight_kg, dt_min
        )
        return (predicted - y)[use]

    best = None
    for gain in (1.5, 0.5):
        base = LumpedParams(gain_mmhg_per_ml_kg=gain, map0_mmhg=map0_guess).as_vector()
        base = np.clip(base, LOWER, UPPER)
        result = least_squares(
            residuals,
            base[free],
            bounds=(LOWER[free], UPPER[free]),
            args=(base,),
            loss="soft_l1",
            f_scale=5.0,
            x_scale="jac",
            max_nfev=400,
        )
        if best is None or result.cost < best[0].cost:
            best = (result, base)
    assert best is not None
    result, base = best
    vector = base.copy()
    vector[free] = result.x
    return LumpedFit(
        LumpedParams.from_vector(vector),
        bool(result.success),
        float(result.cost),
        int(use.sum()),
        str(result.message),
    )


def fit_record(record: SubjectRecord) -> LumpedFit:
    valid = None if record.artefact_mask is None else ~record.artefact_mask
    return fit_lumped(
        record.map_mmhg, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg, valid=valid
    )


def evaluate_record(record: SubjectRecord) -> tuple[dict[str, float], LumpedFit]:
    """Fit on the subject's own record, predict open loop, score against the measured MAP (artefacts excluded)."""
    fit = fit_record(record)
    predicted = simulate_lumped(
        fit.params, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg
    )
    valid = np.ones(record.map_mmhg.size, bool) if record.artefact_mask is None else ~record.artefact_mask
    return prediction_scores(predicted[valid], record.map_mmhg[valid]), fit


def evaluate_cohort(cohort: Cohort, only: str | None = None) -> dict[str, dict[str, float]]:
    """Scores per report name ("Subject1", ...) of the cohort's held-out / evaluation subjects."""
    names = report_names(cohort)
    if only is not None:
        names = {only: names[only]}
    return {name: evaluate_record(cohort.subject(subject_id))[0] for name, subject_id in names.items()}
