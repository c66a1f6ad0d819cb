"""The two study protocols (Rafie 2004 sheep, Drobin & Hahn 1999 volunteers), the titration policies
that fill the infusion column, and ``run_session``, which records one session of a subject.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from models.physiology.patient import DT_MIN, PhysiologyPatient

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
