"""The Kalman predictor of the population lumped model (protocols A and B on a held-out record).

A linear lumped state space with an unmeasured-disturbance state (``state_space``); ``kalman_filter``
estimates the state from the past readings with only the infusion known (never the hemorrhage);
``predict_ahead`` predicts 20 readings (2 min) ahead under the measured infusion (protocol A);
``predict_free`` runs the whole record open loop under the infusion only (protocol B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from models.metrics import prediction_scores
from models.physiology.cohort import SubjectRecord
from models.physiology.lumped import LumpedParams, simulate_lumped
from models.physiology.patient import DT_MIN, zoh_coefficients

AHEAD_STEPS = 20  # protocol A horizon (2 min), as models.evaluation.predictions
WINDOW = 20  # the UVAE-SSM encoder window: protocol A targets start at WINDOW + AHEAD_STEPS
MAP0_READINGS = 10  # map0 of a record = median of its first 10 valid readings (1 min)
D_PRIOR_SD = 1.0  # ml/kg/min: prior SD of the unmeasured net loss rate at the start of a record
M0_PRIOR_SD = 3.0  # mmHg: prior SD of the baseline around the first valid reading


def estimate_map0(record: SubjectRecord, n_readings: int = MAP0_READINGS) -> float:
    """The record's baseline MAP as it is known at the bedside: median of its first valid readings."""
    y = np.asarray(record.map_mmhg, dtype=float)
    valid = np.ones(y.size, bool) if record.artefact_mask is None else ~np.asarray(record.artefact_mask)
    return float(np.median(y[valid][:n_readings]))


def valid_readings(record: SubjectRecord) -> np.ndarray:
    n = record.map_mmhg.size
    return np.ones(n, bool) if record.artefact_mask is None else ~np.asarray(record.artefact_mask, bool)


@dataclass(frozen=True)
class FilterNoise:
    """Noise model of the population Kalman predictor (estimated on the training sheep)."""

    disturbance_sd: float = 0.05  # ml/kg/min per step: random-walk SD of the unmeasured net loss rate d
    measurement_sd_mmhg: float = 0.5  # white measurement noise
    variation_sd_mmhg: float = 1.0  # stationary SD of the slow AR(1) variation of the true MAP
    variation_tau_min: float = 2.5  # its time constant


def state_space(
    params: LumpedParams, noise: FilterNoise, dt_min: float = DT_MIN
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The linear lumped model with an unmeasured disturbance, volumes per kg: (A, B, C, Q).

    State ``x = (V_u, r_u, V_h, r_h, p, e, d, m0)``: the infusion channel (driven by the known infusion
    u / weight), the hemorrhage channel driven by ``-d`` (``d``: unmeasured net loss rate in ml/kg/min,
    bleeding minus anything the model misses, a random walk), the lagged pressure deviation ``p``, the
    slow AR(1) variation ``e`` of the true MAP, and the baseline ``m0`` (constant).  Reading
    ``y = m0 + p + e + white noise``; ``x' = A x + B u / weight``.
    """
    a_u, bv_u, br_u = zoh_coefficients(params.k_u_per_min, params.alpha_u, dt_min)
    a_h, bv_h, br_h = zoh_coefficients(params.k_h_per_min, params.alpha_h, dt_min)
    c = 1.0 - math.exp(-dt_min / params.lag_min)
    cg = c * params.gain_mmhg_per_ml_kg
    phi = math.exp(-dt_min / noise.variation_tau_min)
    A = np.zeros((8, 8))
    A[0, 0], A[0, 1] = a_u, 1.0 - a_u
    A[1, 1] = 1.0
    A[2, 2], A[2, 3], A[2, 6] = a_h, 1.0 - a_h, -bv_h
    A[3, 3], A[3, 6] = 1.0, -br_h
    A[4, :4] = cg * A[0, :4] + cg * A[2, :4]
    A[4, 4], A[4, 6] = 1.0 - c, cg * A[2, 6]
    A[5, 5] = phi
    A[6, 6] = 1.0
    A[7, 7] = 1.0
    B = np.zeros(8)
    B[0], B[1], B[4] = bv_u, br_u, cg * bv_u
    C = np.zeros(8)
    C[4] = C[5] = C[7] = 1.0
    Q = np.zeros((8, 8))
    Q[5, 5] = noise.variation_sd_mmhg**2 * (1.0 - phi * phi)
    Q[6, 6] = noise.disturbance_sd**2
    return A, B, C, Q


def kalman_filter(
    params: LumpedParams,
    noise: FilterNoise,
    map_mmhg: np.ndarray,
    infusion_ml_min: np.ndarray,
    weight_kg: np.ndarray,
    valid: np.ndarray,
    dt_min: float = DT_MIN,
) -> tuple[np.ndarray, float]:
    """Filtered states ``x_{k|k}`` (records x n x 8) of a batch of equal-length records, and the log-likelihood.

    Only the measured MAP and the infusion are used (never the hemorrhage).  Invalid readings
    (artefacts) get no measurement update.  The baseline starts at the first valid reading.
    """
    y = np.atleast_2d(np.asarray(map_mmhg, dtype=float))
    u = np.atleast_2d(np.asarray(infusion_ml_min, dtype=float)) / np.asarray(weight_kg, float).reshape(-1, 1)
    ok = np.atleast_2d(np.asarray(valid, dtype=bool))
    n_rec, n = y.shape
    A, B, C, Q = state_space(params, noise, dt_min)
    r = noise.measurement_sd_mmhg**2
    x = np.zeros((n_rec, 8))
    x[:, 7] = [row[m][0] for row, m in zip(y, ok, strict=True)]
    P0 = np.zeros((8, 8))
    P0[5, 5] = noise.variation_sd_mmhg**2
    P0[6, 6] = D_PRIOR_SD**2
    P0[7, 7] = M0_PRIOR_SD**2
    P = np.repeat(P0[None], n_rec, axis=0)
    states = np.empty((n_rec, n, 8))
    loglik = 0.0
    for k in range(n):
        if k > 0:
            x = x @ A.T + u[:, k - 1, None] * B
            P = A @ P @ A.T + Q
        pc = P @ C  # (n_rec, 8)
        s = pc @ C + r
        innovation = y[:, k] - x @ C
        use = ok[:, k]
        gain = np.where(use[:, None], pc / s[:, None], 0.0)
        x = x + gain * np.where(use, innovation, 0.0)[:, None]
        P = P - gain[:, :, None] * pc[:, None, :]
        loglik -= 0.5 * float(np.sum(np.where(use, np.log(2 * math.pi * s) + innovation**2 / s, 0.0)))
        states[:, k] = x
    return states, loglik


def predict_ahead(
    params: LumpedParams,
    noise: FilterNoise,
    record: SubjectRecord,
    steps: int = AHEAD_STEPS,
    window: int = WINDOW,
) -> tuple[np.ndarray, np.ndarray]:
    """Protocol A: for every target reading t >= window + steps, the ``steps``-ahead prediction from the
    state filtered on the readings up to k = t - steps, rolled forward under the measured infusion
    u[k..t-1] (the disturbance held at its estimate).  Returns (target indices, predicted MAP)."""
    states, _ = kalman_filter(
        params,
        noise,
        record.map_mmhg,
        record.infusion_ml_min,
        np.array([record.weight_kg]),
        valid_readings(record),
    )
    A, B, C, _ = state_space(params, noise)
    n = record.map_mmhg.size
    targets = np.arange(window + steps, n)
    ks = targets - steps
    x = states[0, ks]
    u = np.asarray(record.infusion_ml_min, dtype=float) / record.weight_kg
    for j in range(steps):
        x = x @ A.T + u[ks + j, None] * B
    return targets, x @ C


def predict_free(
    params: LumpedParams, record: SubjectRecord, window: int = WINDOW
) -> tuple[np.ndarray, np.ndarray]:
    """Protocol B: the whole record open loop from t = 0 under the measured infusion only (no hemorrhage),
    baseline from the first readings; scored on the readings after the first window (as the UVAE-SSM)."""
    params = LumpedParams.from_vector(np.append(params.as_vector()[:-1], estimate_map0(record)))
    predicted = simulate_lumped(
        params, record.infusion_ml_min, np.zeros(record.map_mmhg.size), record.weight_kg
    )
    index = np.arange(window + 1, record.map_mmhg.size)
    return index, predicted[index]


def score_prediction(record: SubjectRecord, index: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    """RMSE / MAE / MDAPE (% of measured MAP) of ``predicted`` for the readings ``index``, artefacts excluded."""
    keep = valid_readings(record)[index]
    return prediction_scores(np.asarray(predicted)[keep], np.asarray(record.map_mmhg, float)[index][keep])


def _noise_from_vector(theta: np.ndarray) -> FilterNoise:
    return FilterNoise(*(float(v) for v in np.exp(theta)))


def fit_filter_noise(
    params: LumpedParams, records: list[SubjectRecord], *, max_iter: int = 120
) -> tuple[FilterNoise, float]:
    """Maximum-likelihood noise model of the Kalman predictor on ``records`` (the training sheep).

    The filter runs as it does at prediction time (infusion only, hemorrhage unmeasured), so the
    disturbance random walk is sized to the bleeds it must absorb.  Nelder-Mead on the log parameters.
    """
    from scipy.optimize import minimize

    y = np.stack([r.map_mmhg for r in records])
    u = np.stack([r.infusion_ml_min for r in records])
    w = np.array([r.weight_kg for r in records])
    ok = np.stack([valid_readings(r) for r in records])

    def negative_loglik(theta: np.ndarray) -> float:
        if np.any(np.abs(theta) > 8.0):
            return 1e12
        return -kalman_filter(params, _noise_from_vector(theta), y, u, w, ok)[1]

    start = np.log(np.array(_noise_vector(FilterNoise())))
    result = minimize(
        negative_loglik,
        start,
        method="Nelder-Mead",
        options={"maxiter": max_iter, "xatol": 1e-3, "fatol": 0.5},
    )
    return _noise_from_vector(result.x), float(-result.fun)


def _noise_vector(noise: FilterNoise) -> tuple[float, ...]:
    return tuple(getattr(noise, f.name) for f in fields(noise))
