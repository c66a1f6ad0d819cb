"""Synthetic physiology: the sheep hemorrhage cohort (Rafie 2004) and the human cohort (Drobin & Hahn 1999).

Neither study's data are public, so the project generates its own cohorts from a physiologically
grounded simulator (``docs/cohort.md`` documents it; the shared PHYSIOLOGY.md gives the structure).

Model, per subject (all volumes in ml, times in min):

* Volume kinetics after Bighamian, Reisner & Hahn (2016), two channels, each
  ``dV/dt = w - K (V - r)``, ``dr/dt = w / (1 + alpha)``: the infusion channel is driven by the
  infused rate minus urine, the hemorrhage channel by minus the bleeding rate.  In steady state
  ``1/(1+alpha)`` of a net input stays intravascular.  Both channels are discretised exactly by a
  zero-order hold (a forward-Euler version of this recursion oscillates).
* Fluid distribution slows when MAP is low (Hahn 2021: MAP 110 -> 60 mmHg cuts distribution ~75 %).
* Urine: clearance times the dilution of plasma by retained infusate, suppressed as blood volume falls.
* Relative blood volume ``b = 1 + (V_u + V_h) / V0`` is mapped to MAP by a compensated-then-decompensated
  logistic curve, followed by a first-order lag.
* True MAP = the lagged hemodynamic MAP + slow AR(1) physiological variation (0.5-1.5 mmHg, time
  constant 1-5 min): the variation is part of the state a model may follow, not measurement noise.
* Measurement (cohort-2, the revised observation model of PHYSIOLOGY.md): the 6-s MAP is a mean over
  6-10 beats, so beat-to-beat variability averages down to white noise of 0.3-0.8 mmHg (sheep) and
  0.2-0.5 mmHg (humans); plus rare flush (high) and sampling/damping (low) artefacts.

Everything is deterministic by seed: one ``numpy.random.SeedSequence`` per cohort, spawned per subject
into independent streams for parameters, policy and sensor, so switching noise off keeps the animals.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

GENERATOR_VERSION = "cohort-2.0.0"
DEFAULT_SEED = 2004
DT_MIN = 0.1
DURATION_MIN = 180.0
N_SAMPLES = round(DURATION_MIN / DT_MIN) + 1  # 1801 samples, t = 0 .. 180 min

N_SHEEP = 16
N_SHEEP_HELD_OUT = 2
N_HUMANS = 10
N_HUMAN_EVALUATION = 6
HUMAN_CONDITIONS: dict[str, tuple[str, float]] = {
    # condition name -> (session id suffix, withdrawn blood in ml)
    "normovolemic": ("normo", 0.0),
    "hypo450": ("h450", 450.0),
    "hypo900": ("h900", 900.0),
}
HUMAN_INFUSION_ML_KG = 25.0
HUMAN_INFUSION_MIN = 30.0
HUMAN_WITHDRAWAL_MIN = 15.0  # withdrawal before the session (not recorded)
HUMAN_REST_MIN = 10.0  # rest between the end of withdrawal and the start of the infusion

# Rafie protocol: (start_min, end_min, ml/kg).  The two later bleeds last 5 min each [D].
RAFIE_BLEEDS: tuple[tuple[float, float, float], ...] = (
    (0.0, 15.0, 25.0),
    (50.0, 55.0, 5.0),
    (70.0, 75.0, 5.0),
)
RAFIE_INFUSION_START_MIN = 30.0
U_MAX_ML_MIN = 100.0

# Artefacts: ~0.3 % of ICU MAP values are artefacts; an episode lasts a few samples.
ARTEFACT_SAMPLE_FRACTION = 0.003
ARTEFACT_MEAN_SAMPLES = 4.0


@dataclass
class SubjectRecord:
    """One recorded session, sampled every ``DT_MIN``; rates apply over ``[t_k, t_k+1)``."""

    subject_id: str
    species: str
    condition: str
    weight_kg: float
    time_min: np.ndarray
    map_mmhg: np.ndarray
    infusion_ml_min: np.ndarray
    hemorrhage_ml_min: np.ndarray
    map_true_mmhg: np.ndarray
    blood_volume_ml: np.ndarray
    params: dict[str, float] = field(default_factory=dict)
    artefact_mask: np.ndarray | None = (
        None  # True where map_mmhg is an injected artefact (scoring excludes it)
    )


@dataclass
class Cohort:
    """A generated cohort with its provenance (seed, generator version) and its fixed split."""

    name: str
    seed: int
    version: str
    subjects: list[SubjectRecord]
    split: dict[str, list[str]]

    def subject(self, subject_id: str) -> SubjectRecord:
        for record in self.subjects:
            if record.subject_id == subject_id:
                return record
        known = ", ".join(r.subject_id for r in self.subjects)
        raise KeyError(f"no subject {subject_id!r} in cohort {self.name!r}; known subjects: {known}")

    def in_split(self, name: str) -> list[SubjectRecord]:
        if name not in self.split:
            raise KeyError(f"no split {name!r} in cohort {self.name!r}; splits: {', '.join(self.split)}")
        return [self.subject(subject_id) for subject_id in self.split[name]]

    def provenance(self) -> dict[str, str | int]:
        return {"cohort": self.name, "seed": self.seed, "generator_version": self.version}


# --------------------------------------------------------------------------------------------------
# Parameter distributions [D] (documented in docs/cohort.md).  Each entry: (kind, centre, spread, low, high)
# "normal": centre = mean, spread = SD; "lognormal": centre = median, spread = SD of log.
# Draws are clipped to [low, high].  Correlations act on the underlying standard normals.
# --------------------------------------------------------------------------------------------------

ParamSpec = tuple[str, float, float, float, float]

SHEEP_DISTRIBUTIONS: dict[str, ParamSpec] = {
    "weight_kg": ("normal", 40.0, 2.5, 35.0, 45.0),
    "blood_volume_ml_kg": ("normal", 62.0, 3.5, 55.0, 70.0),
    "plasma_fraction": ("normal", 0.70, 0.03, 0.62, 0.78),
    "alpha_u": ("lognormal", 3.5, 0.2, 2.0, 6.0),
    "k_u_per_min": ("lognormal", 0.06, 0.25, 0.03, 0.12),
    "alpha_h": ("lognormal", 0.75, 0.12, 0.5, 1.2),
    "k_h_per_min": ("lognormal", 0.025, 0.15, 0.015, 0.035),
    "clearance_ml_min": ("lognormal", 35.0, 0.2, 20.0, 50.0),
    "urine_b50": ("normal", 0.97, 0.01, 0.94, 1.0),
    "map_distribution_coupling": ("normal", 0.75, 0.05, 0.6, 0.9),
    "map_baseline_mmhg": ("normal", 100.0, 4.0, 94.0, 108.0),
    "loss_half": ("normal", 0.235, 0.015, 0.20, 0.27),
    "loss_width": ("normal", 0.10, 0.008, 0.08, 0.12),
    "map_depth_mmhg": ("normal", 80.0, 4.0, 70.0, 90.0),
    "overload_gain_mmhg": ("normal", 30.0, 5.0, 15.0, 45.0),
    "lag_min": ("lognormal", 1.2, 0.35, 0.5, 3.0),
    "ar_sd_mmhg": ("normal", 1.0, 0.25, 0.5, 1.5),
    "ar_tau_min": ("lognormal", 2.5, 0.35, 1.0, 5.0),
    "white_sd_mmhg": ("normal", 0.55, 0.12, 0.3, 0.8),
}

HUMAN_DISTRIBUTIONS: dict[str, ParamSpec] = {
    "weight_kg": ("normal", 72.0, 9.0, 55.0, 95.0),
    "blood_volume_ml_kg": ("normal", 70.0, 4.0, 62.0, 78.0),
    "plasma_fraction": ("normal", 0.58, 0.03, 0.52, 0.65),
    "alpha_u": ("lognormal", 2.2, 0.2, 1.4, 3.5),
    "k_u_per_min": ("lognormal", 0.06, 0.25, 0.03, 0.12),
    "alpha_h": ("lognormal", 0.75, 0.12, 0.5, 1.2),
    "k_h_per_min": ("lognormal", 0.025, 0.15, 0.015, 0.035),
    "clearance_ml_min": ("lognormal", 130.0, 0.2, 80.0, 200.0),
    "urine_b50": ("normal", 0.925, 0.008, 0.905, 0.945),
    "map_distribution_coupling": ("normal", 0.75, 0.05, 0.6, 0.9),
    "map_baseline_mmhg": ("normal", 90.0, 5.0, 80.0, 102.0),
    "loss_half": ("normal", 0.30, 0.015, 0.26, 0.34),
    "loss_width": ("normal", 0.10, 0.008, 0.08, 0.12),
    "map_depth_mmhg": ("normal", 60.0, 4.0, 50.0, 70.0),
    "overload_gain_mmhg": ("normal", 25.0, 5.0, 10.0, 40.0),
    "lag_min": ("lognormal", 1.2, 0.35, 0.5, 3.0),
    "ar_sd_mmhg": ("normal", 0.8, 0.2, 0.5, 1.2),
    "ar_tau_min": ("lognormal", 2.5, 0.35, 1.0, 5.0),
    "white_sd_mmhg": ("normal", 0.35, 0.08, 0.2, 0.5),
}

# Urine suppression remembers hypovolemia (hormonal response, slow to resolve): the suppression follows
# b_memory, which drops with b at once and recovers towards b with this time constant.  Fixed per species [D]: humans after withdrawal
# keep a low elimination (Drobin & Hahn: 133 / 100 / 34 ml/min); 0 means no memory (sheep).
URINE_MEMORY_MIN = {"sheep": 0.0, "human": 150.0}
URINE_WIDTH = {"sheep": 0.015, "human": 0.03}  # width of the suppression logistic in relative volume

# Mild correlations between underlying standard normals (same for both species).
PARAM_CORRELATIONS: tuple[tuple[str, str, float], ...] = (
    ("alpha_u", "k_u_per_min", 0.3),  # leakier capillaries: more and faster distribution
    ("alpha_h", "k_h_per_min", 0.3),  # stronger refill: larger and faster
    ("blood_volume_ml_kg", "loss_half", 0.3),  # larger blood volume tolerates a larger loss fraction
    ("map_baseline_mmhg", "map_depth_mmhg", 0.3),  # higher baseline: deeper decompensation
)


def _distributions(species: str) -> dict[str, ParamSpec]:
    if species == "sheep":
        return SHEEP_DISTRIBUTIONS
    if species == "human":
        return HUMAN_DISTRIBUTIONS
    raise ValueError(f"unknown species {species!r}; expected 'sheep' or 'human'")


def _correlation_matrix(names: list[str]) -> np.ndarray:
    index = {name: i for i, name in enumerate(names)}
    corr = np.eye(len(names))
    for a, b, rho in PARAM_CORRELATIONS:
        corr[index[a], index[b]] = corr[index[b], index[a]] = rho
    return corr


def draw_subject_params(rng: np.random.Generator, species: str) -> dict[str, float]:
    """Draw one subject's parameters from the documented distributions of ``species``.

    Returns plain floats, including the derived ``blood_volume_ml`` (weight times ml/kg).
    """
    specs = _distributions(species)
    names = list(specs)
    z = rng.multivariate_normal(np.zeros(len(names)), _correlation_matrix(names))
    params: dict[str, float] = {}
    for zi, name in zip(z, names, strict=True):
        kind, centre, spread, low, high = specs[name]
        value = centre + spread * zi if kind == "normal" else centre * math.exp(spread * zi)
        params[name] = float(min(max(value, low), high))
    params["blood_volume_ml"] = params["weight_kg"] * params["blood_volume_ml_kg"]
    params["urine_memory_min"] = URINE_MEMORY_MIN[species]
    params["urine_width"] = URINE_WIDTH[species]
    return params


# --------------------------------------------------------------------------------------------------
# Physiology
# --------------------------------------------------------------------------------------------------


def _logistic(x: float) -> float:
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def static_map_mmhg(relative_blood_volume: float, params: dict[str, float]) -> float:
    """Steady-state MAP at relative blood volume ``b`` (1 = baseline), before the first-order lag.

    Compensated-then-decompensated logistic in the loss fraction ``1 - b``, anchored so that b = 1 gives
    the baseline MAP; volume above baseline raises MAP a little (``overload_gain_mmhg`` per unit b).
    """
    half, width, depth = params["loss_half"], params["loss_width"], params["map_depth_mmhg"]
    loss = 1.0 - relative_blood_volume
    fall = depth * (_logistic((loss - half) / width) - _logistic(-half / width))
    overload = params["overload_gain_mmhg"] * max(-loss, 0.0)
    return params["map_baseline_mmhg"] - fall + overload


def _zoh_coefficients(k_per_min: float, alpha: float, dt_min: float) -> tuple[float, float, float]:
    """Exact zero-order-hold step of dV/dt = w - K (V - r), dr/dt = w / (1 + alpha).

    Returns (a, bv, br): V' = a V + (1 - a) r + bv w,  r' = r + br w.
    """
    a = math.exp(-k_per_min * dt_min)
    br = dt_min / (1.0 + alpha)
    bv = (1.0 - a) / k_per_min * alpha / (1.0 + alpha) + br
    return a, bv, br


class PhysiologyPatient:
    """Step-wise simulator of one subject (closed-loop use and cohort generation).

    ``step`` applies the given rates over one interval and returns the measured MAP at its end.
    The subject starts at baseline volume (no deficit) and baseline MAP.
    """

    def __init__(
        self, params: dict[str, float], *, seed: int, noise: bool = True, artefacts: bool = False
    ) -> None:
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self.params = dict(params)
        self.weight_kg = float(params["weight_kg"])
        self.noise = noise
        self.artefacts = artefacts
        self._rng = np.random.default_rng(seed)
        self._v0 = float(params["blood_volume_ml"])
        self._plasma_ml = self._v0 * params["plasma_fraction"]
        self._vu = 0.0  # blood-volume change from the infusion channel
        self._ru = 0.0
        self._vh = 0.0  # blood-volume change from the hemorrhage channel
        self._rh = 0.0
        self.urine_ml_min = 0.0
        self._volume_memory = 1.0  # slow memory of the relative blood volume (urine suppression)
        self.map_hemodynamic_mmhg = float(params["map_baseline_mmhg"])  # the lagged pressure curve
        self._ar_mmhg = 0.0  # slow physiological variation, part of the true state
        if noise:
            self._ar_mmhg = float(self._rng.normal(0.0, params["ar_sd_mmhg"]))
        self._artefact_left = 0
        self.last_was_artefact = False
        self._artefact_level = 0.0
        self._cached_dt = -1.0
        self._coefficients: tuple[float, ...] = ()
        self.map_mmhg = self._measure()

    @property
    def blood_volume_ml(self) -> float:
        return self._v0 + self._vu + self._vh

    @property
    def plasma_dilution(self) -> float:
        """Retained infusate per plasma volume: the dilution that drives urine (Hahn's (v1 - V1) / V1)."""
        return max(self._vu, 0.0) / self._plasma_ml

    @property
    def relative_blood_volume(self) -> float:
        return self.blood_volume_ml / self._v0

    def _coefficients_for(self, dt_min: float) -> tuple[float, ...]:
        if dt_min != self._cached_dt:
            p = self.params
            hem = _zoh_coefficients(p["k_h_per_min"], p["alpha_h"], dt_min)
            lag = 1.0 - math.exp(-dt_min / p["lag_min"])
            ar = math.exp(-dt_min / p["ar_tau_min"])
            self._coefficients = (*hem, lag, ar, p["ar_sd_mmhg"] * math.sqrt(1.0 - ar * ar))
            self._cached_dt = dt_min
        return self._coefficients

    def step(self, infusion_ml_min: float, hemorrhage_ml_min: float = 0.0, dt_min: float = DT_MIN) -> float:
        """Advance one interval with the rates held constant; return the measured MAP at its end."""
        if not (infusion_ml_min >= 0.0 and hemorrhage_ml_min >= 0.0 and dt_min > 0.0):
            raise ValueError(
                f"rates must be non-negative and dt positive, got infusion={infusion_ml_min}, "
                f"hemorrhage={hemorrhage_ml_min}, dt={dt_min}"
            )
        p = self.params
        a_h, bv_h, br_h, lag, ar, ar_innovation = self._coefficients_for(dt_min)
        # Distribution slows at low MAP (Hahn 2021); the infusion channel's K depends on MAP, so
        # its exact ZOH coefficients are recomputed each step with the current MAP held.
        map_factor = min(max((self.map_hemodynamic_mmhg - 60.0) / 50.0, 0.0), 1.0)
        k_u = p["k_u_per_min"] * (1.0 - p["map_distribution_coupling"] * (1.0 - map_factor))
        a_u, bv_u, br_u = _zoh_coefficients(k_u, p["alpha_u"], dt_min)
        b = self.relative_blood_volume
        memory_min = p.get("urine_memory_min", 0.0)
        if memory_min > 0.0:
            # Falls are remembered at once, recovery only slowly.
            self._volume_memory = min(
                b, self._volume_memory + (1.0 - math.exp(-dt_min / memory_min)) * (b - self._volume_memory)
            )
            b = self._volume_memory
        dilution = self.plasma_dilution
        suppression = _logistic((b - p["urine_b50"]) / p.get("urine_width", 0.015))
        self.urine_ml_min = p["clearance_ml_min"] * dilution * suppression
        w_u = infusion_ml_min - self.urine_ml_min
        self._vu, self._ru = a_u * self._vu + (1.0 - a_u) * self._ru + bv_u * w_u, self._ru + br_u * w_u
        w_h = -hemorrhage_ml_min
        self._vh, self._rh = a_h * self._vh + (1.0 - a_h) * self._rh + bv_h * w_h, self._rh + br_h * w_h
        target = static_map_mmhg(self.relative_blood_volume, p)
        self.map_hemodynamic_mmhg += lag * (target - self.map_hemodynamic_mmhg)
        if self.noise:
            self._ar_mmhg = ar * self._ar_mmhg + ar_innovation * float(self._rng.standard_normal())
        self.map_mmhg = self._measure()
        return self.map_mmhg

    @property
    def map_true_mmhg(self) -> float:
        """The true MAP: hemodynamic pressure plus the slow physiological variation (no sensor noise)."""
        return self.map_hemodynamic_mmhg + self._ar_mmhg

    def _measure(self) -> float:
        value = self.map_true_mmhg
        if self.noise:
            value += self.params["white_sd_mmhg"] * float(self._rng.standard_normal())
        if self.artefacts:
            value = self._apply_artefact(value)
        return value

    def _apply_artefact(self, value: float) -> float:
        self.last_was_artefact = False
        if self._artefact_left == 0:
            if self._rng.random() < ARTEFACT_SAMPLE_FRACTION / ARTEFACT_MEAN_SAMPLES:
                self._artefact_left = int(self._rng.integers(2, 7))
                if self._rng.random() < 0.5:  # flush: the transducer sees the pressure bag
                    self._artefact_level = float(self._rng.uniform(180.0, 300.0))
                else:  # blood sampling or a closed stopcock: a damped, near-zero reading
                    self._artefact_level = float(self._rng.uniform(0.0, 25.0))
            else:
                return value
        self._artefact_left -= 1
        self.last_was_artefact = True
        return max(self._artefact_level + float(self._rng.normal(0.0, 2.0)), 0.0)


# --------------------------------------------------------------------------------------------------
# Protocols and policies
# --------------------------------------------------------------------------------------------------


def rafie_hemorrhage_ml_min(time_min: np.ndarray, weight_kg: float) -> np.ndarray:
    """Bleeding rate of the Rafie protocol over each interval starting at ``time_min``."""
    rate = np.zeros_like(time_min, dtype=float)
    for start, end, ml_kg in RAFIE_BLEEDS:
        inside = (time_min >= start - 1e-9) & (time_min < end - 1e-9)
        rate[inside] = ml_kg * weight_kg / (end - start)
    return rate


Policy = Callable[[int, float, float], float]
"""A titration policy: (step index, time_min, latest measured MAP) -> infusion rate for the next interval."""


class ClinicianPolicy:
    """Clinician-like LR titration from 30 min: reassess every few minutes, step the rate, pause sometimes.

    Varies targets (65 or 90 mmHg, with an occasional switch), gains, rate steps and pauses per animal so
    that the recorded data excite the dynamics.  Reads only the measured MAP (median of the last minute,
    as a clinician reads through artefacts).
    """

    def __init__(self, rng: np.random.Generator, target_mmhg: float) -> None:
        self.target_mmhg = target_mmhg
        self.switch_min = float(rng.uniform(95.0, 140.0)) if rng.random() < 0.35 else math.inf
        self.switch_target_mmhg = 65.0 if target_mmhg >= 80.0 else 90.0
        self.gain = float(rng.uniform(1.0, 3.0))  # ml/min change per mmHg of error at a reassessment
        choices = [50.0, 70.0, 100.0] if target_mmhg >= 80.0 else [20.0, 30.0, 50.0]
        self.initial_rate = float(rng.choice(choices))
        self.pause_probability = float(rng.uniform(0.05, 0.2))
        self._rng = rng
        self._rate = 0.0
        self._next_review_min = RAFIE_INFUSION_START_MIN
        self._paused_until = -math.inf
        self._recent: list[float] = []

    def target_at(self, time_min: float) -> float:
        return self.switch_target_mmhg if time_min >= self.switch_min else self.target_mmhg

    def __call__(self, step: int, time_min: float, measured_mmhg: float) -> float:
        self._recent.append(measured_mmhg)
        del self._recent[:-10]
        if time_min < RAFIE_INFUSION_START_MIN - 1e-9:
            return 0.0
        if time_min + 1e-9 < self._next_review_min:
            return self._rate
        rng = self._rng
        self._next_review_min = time_min + float(rng.uniform(2.0, 6.0))
        reading = float(np.median(self._recent))
        error = self.target_at(time_min) - reading
        if time_min < RAFIE_INFUSION_START_MIN + 1e-9:
            self._rate = self.initial_rate if error > 0 else 0.0
        elif time_min < self._paused_until:
            self._rate = 0.0
        elif error <= 0.0 and rng.random() < self.pause_probability:
            self._paused_until = time_min + float(rng.uniform(3.0, 10.0))
            self._rate = 0.0
        elif error < -5.0:  # clearly above target: stop or halve the fluids
            self._rate = 0.0 if rng.random() < 0.5 else round(self._rate / 10.0) * 5.0
        else:
            proposal = self._rate + self.gain * error * float(rng.uniform(0.7, 1.3))
            self._rate = float(min(max(round(proposal / 5.0) * 5.0, 0.0), U_MAX_ML_MIN))
        return self._rate


class FixedSchedule:
    """An open-loop policy: the prescribed rate of each interval, whatever the MAP."""

    def __init__(self, rates_ml_min: np.ndarray) -> None:
        self.rates_ml_min = np.asarray(rates_ml_min, dtype=float)

    def __call__(self, step: int, time_min: float, measured_mmhg: float) -> float:
        return float(self.rates_ml_min[step])


class ReferenceTitration:
    """Deterministic PI titration on the noiseless MAP: the calibration's 'hold MAP at target' controller."""

    def __init__(
        self,
        target_mmhg: float,
        *,
        kp: float = 4.0,
        ki: float = 0.4,
        start_min: float = RAFIE_INFUSION_START_MIN,
        u_max: float = U_MAX_ML_MIN,
    ) -> None:
        self.target_mmhg, self.kp, self.ki, self.start_min, self.u_max = target_mmhg, kp, ki, start_min, u_max
        self._integral = 0.0

    def __call__(self, step: int, time_min: float, map_mmhg: float) -> float:
        if time_min < self.start_min - 1e-9:
            return 0.0
        error = self.target_mmhg - map_mmhg
        raw = self.kp * error + self._integral
        rate = min(max(raw, 0.0), self.u_max)
        if raw == rate or (raw > self.u_max) != (error > 0):  # integrate unless it would wind up
            self._integral = min(max(self._integral + self.ki * error * DT_MIN, 0.0), self.u_max)
        return rate


# --------------------------------------------------------------------------------------------------
# Running sessions
# --------------------------------------------------------------------------------------------------


def run_session(
    patient: PhysiologyPatient,
    hemorrhage_ml_min: np.ndarray,
    policy: Policy,
    *,
    observe_true_map: bool = False,
) -> dict[str, np.ndarray]:
    """Run one recorded session of ``len(hemorrhage_ml_min)`` samples; the policy sets each interval's rate."""
    n = len(hemorrhage_ml_min)
    time_min = np.round(np.arange(n) * DT_MIN, 10)
    measured = np.empty(n)
    true_map = np.empty(n)
    volume = np.empty(n)
    infusion = np.zeros(n)
    artefact = np.zeros(n, dtype=bool)
    measured[0], true_map[0], volume[0] = patient.map_mmhg, patient.map_true_mmhg, patient.blood_volume_ml
    artefact[0] = patient.last_was_artefact
    for k in range(n - 1):
        reading = true_map[k] if observe_true_map else measured[k]
        infusion[k] = policy(k, float(time_min[k]), float(reading))
        measured[k + 1] = patient.step(infusion[k], float(hemorrhage_ml_min[k]))
        true_map[k + 1] = patient.map_true_mmhg
        volume[k + 1] = patient.blood_volume_ml
        artefact[k + 1] = patient.last_was_artefact
    infusion[n - 1] = infusion[n - 2]  # the last rate keeps running beyond the record
    return {
        "time_min": time_min,
        "map_mmhg": measured,
        "infusion_ml_min": infusion,
        "hemorrhage_ml_min": np.asarray(hemorrhage_ml_min, dtype=float),
        "map_true_mmhg": true_map,
        "blood_volume_ml": volume,
        "artefact_mask": artefact,
    }


def _subject_streams(seed: int, n: int, salt: int) -> list[list[np.random.SeedSequence]]:
    """Per-subject independent streams [params, policy, sensor] derived from the cohort seed."""
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    root = np.random.SeedSequence([seed, salt])
    return [child.spawn(3) for child in root.spawn(n + 1)]


def _sensor_seed(sequence: np.random.SeedSequence) -> int:
    return int(sequence.generate_state(1, dtype=np.uint32)[0])


def make_sheep_cohort(seed: int = DEFAULT_SEED, *, noise: bool = True, artefacts: bool = True) -> Cohort:
    """16 sheep under the Rafie protocol with clinician-like titration; 14 train / 2 held out (by seed).

    Generated once per (seed, noise, artefacts) and process; every call returns an independent copy.
    """
    return copy.deepcopy(_sheep_cohort(seed, noise, artefacts))


@functools.lru_cache(maxsize=8)
def _sheep_cohort(seed: int, noise: bool, artefacts: bool) -> Cohort:
    streams = _subject_streams(seed, N_SHEEP, salt=1)
    split_rng = np.random.default_rng(streams[-1][0])
    targets = split_rng.permutation([65.0, 90.0] * (N_SHEEP // 2))
    time_min = np.round(np.arange(N_SAMPLES) * DT_MIN, 10)
    subjects = []
    for i in range(N_SHEEP):
        params_ss, policy_ss, sensor_ss = streams[i]
        params = draw_subject_params(np.random.default_rng(params_ss), "sheep")
        policy = ClinicianPolicy(np.random.default_rng(policy_ss), float(targets[i]))
        params["policy_target_mmhg"] = policy.target_mmhg
        params["policy_switch_min"] = policy.switch_min if math.isfinite(policy.switch_min) else -1.0
        patient = PhysiologyPatient(params, seed=_sensor_seed(sensor_ss), noise=noise, artefacts=artefacts)
        data = run_session(patient, rafie_hemorrhage_ml_min(time_min, params["weight_kg"]), policy)
        subjects.append(
            SubjectRecord(f"sheep-{i + 1:02d}", "sheep", "rafie", params["weight_kg"], params=params, **data)
        )
    ids = [s.subject_id for s in subjects]
    held_out = sorted(split_rng.choice(ids, size=N_SHEEP_HELD_OUT, replace=False).tolist())
    split = {"train": [i for i in ids if i not in held_out], "held_out": held_out}
    return Cohort("sheep-rafie", seed, GENERATOR_VERSION, subjects, split)


def human_infusion_ml_min(time_min: np.ndarray, weight_kg: float) -> np.ndarray:
    rate = np.where(
        time_min < HUMAN_INFUSION_MIN - 1e-9, HUMAN_INFUSION_ML_KG * weight_kg / HUMAN_INFUSION_MIN, 0.0
    )
    return rate.astype(float)


def prepare_human_session(patient: PhysiologyPatient, withdrawn_ml: float) -> None:
    """Withdraw ``withdrawn_ml`` over 15 min, then rest 10 min (not recorded): the session starts hypovolemic."""
    n_withdraw = round(HUMAN_WITHDRAWAL_MIN / DT_MIN)
    for _ in range(n_withdraw):
        patient.step(0.0, withdrawn_ml / HUMAN_WITHDRAWAL_MIN)
    for _ in range(round(HUMAN_REST_MIN / DT_MIN)):
        patient.step(0.0, 0.0)


def make_human_cohort(seed: int = DEFAULT_SEED, *, noise: bool = True, artefacts: bool = True) -> Cohort:
    """10 volunteers x 3 conditions; 25 ml/kg LR over 30 min from t = 0, followed to 180 min.

    Six evaluation sessions (two per condition, six different volunteers) are chosen by seed and are
    never used for training; the other 24 are kept as "other".  Cached like ``make_sheep_cohort``.
    """
    return copy.deepcopy(_human_cohort(seed, noise, artefacts))


@functools.lru_cache(maxsize=8)
def _human_cohort(seed: int, noise: bool, artefacts: bool) -> Cohort:
    streams = _subject_streams(seed, N_HUMANS, salt=2)
    time_min = np.round(np.arange(N_SAMPLES) * DT_MIN, 10)
    no_bleeding = np.zeros(N_SAMPLES)
    subjects = []
    for i in range(N_HUMANS):
        params_ss, _, sensor_ss = streams[i]
        params = draw_subject_params(np.random.default_rng(params_ss), "human")
        sensor_seeds = [_sensor_seed(s) for s in sensor_ss.spawn(len(HUMAN_CONDITIONS))]
        infusion = human_infusion_ml_min(time_min, params["weight_kg"])
        for (condition, (suffix, withdrawn_ml)), sensor_seed in zip(
            HUMAN_CONDITIONS.items(), sensor_seeds, strict=True
        ):
            patient = PhysiologyPatient(params, seed=sensor_seed, noise=noise, artefacts=artefacts)
            prepare_human_session(patient, withdrawn_ml)
            data = run_session(patient, no_bleeding, FixedSchedule(infusion))
            session_params = {**params, "withdrawn_ml": withdrawn_ml}
            subjects.append(
                SubjectRecord(
                    f"human-{i + 1:02d}-{suffix}",
                    "human",
                    condition,
                    params["weight_kg"],
                    params=session_params,
                    **data,
                )
            )
    split_rng = np.random.default_rng(streams[-1][0])
    volunteers = split_rng.permutation(N_HUMANS)[:N_HUMAN_EVALUATION]
    suffixes = [suffix for suffix, _ in HUMAN_CONDITIONS.values()]
    evaluation = [f"human-{v + 1:02d}-{suffixes[j % len(suffixes)]}" for j, v in enumerate(volunteers)]
    ids = [s.subject_id for s in subjects]
    split = {"evaluation": evaluation, "other": [i for i in ids if i not in evaluation]}
    return Cohort("human-drobin-hahn", seed, GENERATOR_VERSION, subjects, split)


def report_names(cohort: Cohort) -> dict[str, str]:
    """Paper names of the evaluated subjects: held-out sheep / human evaluation sessions -> "Subject1".. ."""
    key = "held_out" if "held_out" in cohort.split else "evaluation"
    return {f"Subject{j + 1}": subject_id for j, subject_id in enumerate(cohort.split[key])}
