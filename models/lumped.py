"""The lumped hemodynamic baseline the paper compares against (after Bighamian et al. 2018).

Blood-volume kinetics (Bighamian, Reisner & Hahn 2016), one channel for infused fluid and one for
hemorrhage, each ``dV/dt = w - K (V - r)``, ``dr/dt = w / (1 + alpha)`` discretised exactly by a
zero-order hold; then a *linear* volume-to-pressure gain and a first-order lag:

    MAP_k = MAP0 + p_k,   p_{k+1} = p_k + c (G (V_u + V_h)_{k+1} / weight - p_k),   c = 1 - exp(-dt / tau)

It is deliberately simpler than the generator (no urine, no nonlinear pressure curve, no MAP-dependent
distribution).  Two ways of scoring it (issue 10, item 6):

* in-sample, the lumped model's best case (``evaluate_record``): each subject fitted on its own record
  with ``scipy.optimize.least_squares``, hemorrhage known, predicted open loop from the known inputs;
* population (``fit_population``, ``lumped_population_report``): one shared parameter set fitted on the
  training sheep, applied to held-out subjects with only the infusion known.  Protocol A, as the
  UVAE-SSM: a Kalman filter on the linear lumped state space with an unmeasured-disturbance state
  (``state_space``, ``kalman_filter``) estimates the state from the past readings, then the model
  predicts 20 readings (2 min) ahead under the measured infusion (``predict_ahead``).  Protocol B: the
  whole record open loop under the infusion only (``predict_free``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from models.cohort import DEFAULT_SEED, DT_MIN, Cohort, SubjectRecord, report_names
from models.metrics import prediction_scores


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
    a = math.exp(-k_per_min * dt_min)
    br = dt_min / (1.0 + alpha)
    bv = (1.0 - a) / k_per_min * alpha / (1.0 + alpha) + br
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


def lumped_report(
    sheep: Cohort,
    human: Cohort,
    subject: str | None = None,
    *,
    population: bool = True,
    model: PopulationModel | None = None,
) -> dict[str, Any]:
    """The ``lumped evaluate`` payload.

    ``animal`` / ``human``: the in-sample best case (each subject fitted on its own record with its
    hemorrhage known); ``population``: the shared-parameter model scored like the UVAE-SSM
    (``lumped_population_report``); ``noise_floor``: the noiseless MAP scored against the measured one;
    ``protocol``: what each section is; ``cohort``: provenance.
    """
    from models.noise_floor import noise_floor_scores

    animal_names = report_names(sheep)
    human_names = report_names(human)
    animal = evaluate_cohort(sheep, subject) if subject is None or subject in animal_names else {}
    humans = evaluate_cohort(human, subject) if subject is None or subject in human_names else {}
    floors = {
        group: {name: _rounded(noise_floor_scores(cohort.subject(names[name]))) for name in scores}
        for group, cohort, names, scores in (
            ("animal", sheep, animal_names, animal),
            ("human", human, human_names, humans),
        )
    }
    report: dict[str, Any] = {
        "animal": {k: _rounded(s) for k, s in animal.items()},
        "human": {k: _rounded(s) for k, s in humans.items()},
        "in_sample": {
            "animal": {k: _rounded(s) for k, s in animal.items()},
            "human": {k: _rounded(s) for k, s in humans.items()},
        },
        "noise_floor": floors,
        "protocol": {"animal": POPULATION_PROTOCOL["in_sample"], "human": POPULATION_PROTOCOL["in_sample"]},
        "cohort": {
            "generator_version": sheep.version,
            "seed": sheep.seed,
            "animal_subjects": ",".join(animal_names[k] for k in animal),
            "human_subjects": ",".join(human_names[k] for k in humans),
        },
    }
    report["protocol"]["in_sample"] = POPULATION_PROTOCOL["in_sample"]
    if population:
        report["population"] = lumped_population_report(sheep, human, subject, model=model)
        report["protocol"].update(report["population"]["protocol"])
    return report


# --------------------------------------------------------------------------------------------------
# Population model: one shared parameter set fitted on the training sheep, applied to held-out subjects
# with only the infusion known (hemorrhage unmeasured), scored like the UVAE-SSM.
# --------------------------------------------------------------------------------------------------

AHEAD_STEPS = 20  # protocol A horizon (2 min), as models.evaluation
WINDOW = 20  # the UVAE-SSM encoder window: protocol A targets start at WINDOW + AHEAD_STEPS
MAP0_READINGS = 10  # map0 of a record = median of its first 10 valid readings (1 min)
SHARED_NAMES = PARAM_NAMES[:-1]  # every parameter but map0_mmhg
STATE_NAMES = ("v_u", "r_u", "v_h", "r_h", "p", "e", "d", "m0")
D_PRIOR_SD = 1.0  # ml/kg/min: prior SD of the unmeasured net loss rate at the start of a record
M0_PRIOR_SD = 3.0  # mmHg: prior SD of the baseline around the first valid reading


def estimate_map0(record: SubjectRecord, n_readings: int = MAP0_READINGS) -> float:
    """The record's baseline MAP as it is known at the bedside: median of its first valid readings."""
    y = np.asarray(record.map_mmhg, dtype=float)
    valid = np.ones(y.size, bool) if record.artefact_mask is None else ~np.asarray(record.artefact_mask)
    return float(np.median(y[valid][:n_readings]))


def _valid(record: SubjectRecord) -> np.ndarray:
    n = record.map_mmhg.size
    return np.ones(n, bool) if record.artefact_mask is None else ~np.asarray(record.artefact_mask, bool)


@dataclass(frozen=True)
class PopulationFit:
    """Shared lumped parameters (``params.map0_mmhg`` is unused: each record has its own)."""

    params: LumpedParams
    success: bool
    cost: float
    n_records: int
    n_samples_used: int
    map0_mmhg: dict[str, float]  # per training record, from its first readings


def fit_population(records: list[SubjectRecord], *, dt_min: float = DT_MIN) -> PopulationFit:
    """Fit one set of the six shared lumped parameters jointly on ``records`` (the training sheep).

    Each record keeps its own baseline ``map0`` = median of its first ``MAP0_READINGS`` valid readings
    (fixed, not fitted: what a bedside model knows at the start of a record).  The training records'
    hemorrhage rates are known (they are part of the training data), so the fit is the open-loop
    simulation with both inputs, soft-L1 loss, artefacts excluded, two starting gains.
    """
    map0 = np.array([estimate_map0(r) for r in records])
    valid = [_valid(r) for r in records]
    free = np.arange(len(SHARED_NAMES))

    def residuals(theta: np.ndarray) -> np.ndarray:
        parts = []
        for record, m0, use in zip(records, map0, valid, strict=True):
            params = LumpedParams.from_vector(np.append(theta, m0))
            predicted = simulate_lumped(
                params, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg, dt_min
            )
            parts.append((predicted - record.map_mmhg)[use])
        return np.concatenate(parts)

    best = None
    for gain in (1.5, 0.5):
        start = np.clip(LumpedParams(gain_mmhg_per_ml_kg=gain).as_vector(), LOWER, UPPER)[free]
        result = least_squares(
            residuals,
            start,
            bounds=(LOWER[free], UPPER[free]),
            loss="soft_l1",
            f_scale=5.0,
            x_scale="jac",
            max_nfev=400,
        )
        if best is None or result.cost < best.cost:
            best = result
    assert best is not None
    return PopulationFit(
        LumpedParams.from_vector(np.append(best.x, float(np.mean(map0)))),
        bool(best.success),
        float(best.cost),
        len(records),
        int(sum(int(v.sum()) for v in valid)),
        {r.subject_id: round(float(m), 4) for r, m in zip(records, map0, strict=True)},
    )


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
    a_u = math.exp(-params.k_u_per_min * dt_min)
    br_u = dt_min / (1.0 + params.alpha_u)
    bv_u = (1.0 - a_u) / params.k_u_per_min * params.alpha_u / (1.0 + params.alpha_u) + br_u
    a_h = math.exp(-params.k_h_per_min * dt_min)
    br_h = dt_min / (1.0 + params.alpha_h)
    bv_h = (1.0 - a_h) / params.k_h_per_min * params.alpha_h / (1.0 + params.alpha_h) + br_h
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
        params, noise, record.map_mmhg, record.infusion_ml_min, np.array([record.weight_kg]), _valid(record)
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
    keep = _valid(record)[index]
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
    ok = np.stack([_valid(r) for r in records])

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


@dataclass(frozen=True)
class PopulationModel:
    fit: PopulationFit
    noise: FilterNoise
    loglik: float
    training_subjects: tuple[str, ...]


_POPULATION_CACHE: dict[tuple[str, int, str, tuple[str, ...]], PopulationModel] = {}


def population_model(sheep: Cohort) -> PopulationModel:
    """Shared parameters and filter noise fitted on ``sheep.in_split("train")`` (cached per cohort)."""
    train = sheep.in_split("train")
    key = (sheep.name, sheep.seed, sheep.version, tuple(r.subject_id for r in train))
    if key not in _POPULATION_CACHE:
        fit = fit_population(train)
        noise, loglik = fit_filter_noise(fit.params, train)
        _POPULATION_CACHE[key] = PopulationModel(fit, noise, loglik, key[3])
    return _POPULATION_CACHE[key]


POPULATION_PROTOCOL = {
    "in_sample": (
        "'animal'/'human': the lumped model's best case. Each subject fitted on its own record with its "
        "hemorrhage known, then simulated open loop with the known infusion and hemorrhage; scored on the "
        "same record (in-sample), all non-artefact readings."
    ),
    "population_ahead": (
        "'population'.<group>.<subject>.'ahead': protocol A as the UVAE-SSM. One shared parameter set "
        "fitted on the 14 training sheep (per-record baseline = median of the first 10 valid readings); "
        "on a held-out subject only the measured MAP and the infusion are known: a Kalman filter on the "
        "linear lumped model (infusion channel, hemorrhage channel driven by an unmeasured net loss rate "
        "d modelled as a random walk, pressure lag, AR(1) slow variation, baseline) estimates the state "
        "from the readings up to k; the model then predicts reading k+20 (2 min) under the measured "
        "infusion with d held at its estimate. Targets k+20 = 40..1800, artefacts excluded from scoring "
        "and given no measurement update. Noise variances: maximum likelihood on the training sheep."
    ),
    "population_free": (
        "'population'.<group>.<subject>.'free': protocol B. The shared parameters open loop over the whole "
        "record from t = 0 under the measured infusion only (no hemorrhage, never corrected), baseline from "
        "the first 10 valid readings; scored on readings 21..1800 (as the UVAE-SSM free rollout)."
    ),
    "noise_floor": (
        "'noise_floor': the noiseless true MAP (map_true_mmhg) scored as a prediction of the measured MAP, "
        "all non-artefact readings ('all') and the protocol-A targets 40..1800 ('ahead_targets')."
    ),
}


def _rounded(scores: dict[str, float]) -> dict[str, float]:
    return {k: round(float(v), 3) for k, v in scores.items()}


def population_scores(model: PopulationModel, record: SubjectRecord) -> dict[str, dict[str, float]]:
    """Protocol A and B scores of the population model and the noise floor for one record."""
    from models.noise_floor import noise_floor_scores

    params = model.fit.params
    targets, ahead = predict_ahead(params, model.noise, record)
    index, free = predict_free(params, record)
    return {
        "ahead": _rounded(score_prediction(record, targets, ahead)),
        "free": _rounded(score_prediction(record, index, free)),
        "noise_floor": _rounded(noise_floor_scores(record)),
        "noise_floor_ahead_targets": _rounded(noise_floor_scores(record, targets)),
    }


def lumped_population_report(
    sheep: Cohort, human: Cohort, subject: str | None = None, *, model: PopulationModel | None = None
) -> dict[str, Any]:
    """Population lumped model on the held-out sheep and the human evaluation sessions (report names).

    Returns ``{"animal": {name: {"ahead", "free", "noise_floor", "noise_floor_ahead_targets"}}, "human":
    {...}, "params": shared parameters, "filter_noise": ..., "training_subjects": [...], "protocol": ...}``;
    "ahead" (protocol A) is the figure comparable with the UVAE-SSM tables.
    """
    if model is None:
        model = population_model(sheep)
    out: dict[str, Any] = {}
    for group, cohort in (("animal", sheep), ("human", human)):
        names = report_names(cohort)
        out[group] = {
            name: {"subject_id": subject_id, **population_scores(model, cohort.subject(subject_id))}
            for name, subject_id in names.items()
            if subject is None or subject == name
        }
    shared = {k: round(v, 6) for k, v in params_dict(model.fit.params).items() if k != "map0_mmhg"}
    out["params"] = shared
    out["filter_noise"] = {k: round(v, 6) for k, v in asdict(model.noise).items()}
    out["fit"] = {
        "success": model.fit.success,
        "n_records": model.fit.n_records,
        "n_samples_used": model.fit.n_samples_used,
        "training_map0_mmhg": model.fit.map0_mmhg,
        "filter_loglik": round(model.loglik, 2),
    }
    out["training_subjects"] = list(model.training_subjects)
    out["protocol"] = {
        k: POPULATION_PROTOCOL[k] for k in ("population_ahead", "population_free", "noise_floor")
    }
    return out


def params_dict(params: LumpedParams) -> dict[str, float]:
    return asdict(params)


__all__ = [
    "DEFAULT_SEED",
    "FilterNoise",
    "LumpedFit",
    "LumpedParams",
    "PopulationFit",
    "PopulationModel",
    "evaluate_cohort",
    "evaluate_record",
    "fit_filter_noise",
    "fit_lumped",
    "fit_population",
    "fit_record",
    "kalman_filter",
    "lumped_population_report",
    "lumped_report",
    "population_model",
    "predict_ahead",
    "predict_free",
    "simulate_lumped",
]
