"""Tune the PI titration's gains once, on the training cohort (``python -m models tune-pi``).

Runs: every training sheep of ``make_sheep_cohort(seed)`` (split "train", 14 animals) as a
``CohortScenarioPatient`` (its own parameters, bleeds calibrated in ml/min to each paper scenario's MAP
fall), scenarios 1-4, the closed-loop protocol of ``models.simulation.engine`` (no infusion before
30 min, then one PI step per 0.1-min reading). Score of a gain pair = mean over runs of
``RMSE % + OVERSHOOT_WEIGHT * overshoot %`` on the noiseless MAP at t >= 30 min (Table IV's window).
Search: a log-spaced grid over (kp, ki), then Nelder-Mead in log-gains from the best grid point.
Held-out sheep and the report's patients are never used.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize

from models import metrics
from models.control.pi import PIController, PIGains
from models.simulation.patients import CohortScenarioPatient
from models.simulation.scenarios import DT_MIN, get_scenario, step_index

OVERSHOOT_WEIGHT = 1.0
TARGET_MMHG = 80.0
KP_RANGE = (0.5, 20.0)  # (ml/min)/mmHg
KI_RANGE = (0.02, 5.0)  # (ml/min)/(mmHg min)
ENCODER_WINDOW = 20


@dataclass(frozen=True)
class TuningResult:
    kp: float
    ki: float
    score: float
    mean_rmse_pct: float
    mean_overshoot_pct: float
    n_runs: int
    evaluations: int
    cohort: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {
            "kp": round(self.kp, 4),
            "ki": round(self.ki, 4),
            "score": round(self.score, 4),
            "mean_rmse_pct": round(self.mean_rmse_pct, 4),
            "mean_overshoot_pct": round(self.mean_overshoot_pct, 4),
            "n_runs": self.n_runs,
            "evaluations": self.evaluations,
            "objective": f"mean(RMSE % + {OVERSHOOT_WEIGHT:g} * overshoot %), noiseless MAP, t >= 30 min",
            "cohort": self.cohort,
        }


def training_patients(
    cohort_seed: int, scenarios: Iterable[str], duration_min: float | None = None
) -> list[CohortScenarioPatient]:
    """One calibrated patient per (training sheep, scenario); sensor seeds 0.. in that order."""
    from models.physiology.cohort import make_sheep_cohort

    cohort = make_sheep_cohort(cohort_seed, noise=True, artefacts=False)
    out = []
    for i, subject in enumerate(cohort.in_split("train")):
        for name in scenarios:
            scenario = get_scenario(name)
            if duration_min is not None:
                scenario = scenario.shortened(duration_min)
            out.append(CohortScenarioPatient(subject.params, scenario, seed=i))
    return out


def run_pi(patient: CohortScenarioPatient, gains: PIGains) -> tuple[np.ndarray, np.ndarray]:
    """The engine's protocol with a PI controller; returns (time_min, noiseless MAP)."""
    scenario = patient.scenario
    n = step_index(scenario.duration_min)
    k_on = step_index(scenario.control_start_min)
    controller = PIController(gains)
    y = np.zeros(n + 1)
    y_true = np.zeros(n + 1)
    u = np.zeros(n + 1)
    y[0] = patient.reset()
    y_true[0] = patient.map_true_mmhg
    for k in range(n):
        if k >= k_on:
            window = y[k - ENCODER_WINDOW + 1 : k + 1]
            u[k] = controller.solve(window, u[k - ENCODER_WINDOW : k], float(u[k - 1])).rate_ml_min
        y[k + 1] = patient.step(float(u[k]))
        y_true[k + 1] = patient.map_true_mmhg
    return np.arange(n + 1) * DT_MIN, y_true


def score_gains(patients: list[CohortScenarioPatient], gains: PIGains) -> tuple[float, float, float]:
    """(score, mean RMSE %, mean overshoot %) of ``gains`` over ``patients``."""
    rmse, over = [], []
    for patient in patients:
        t, y_true = run_pi(copy.deepcopy(patient), gains)
        start = patient.scenario.control_start_min
        active = t >= start - 1e-9
        rmse.append(metrics.rmse_pct(y_true[active], TARGET_MMHG))
        over.append(metrics.overshoot_pct(y_true, t, TARGET_MMHG, start_min=start))
    mean_rmse, mean_over = float(np.mean(rmse)), float(np.mean(over))
    return mean_rmse + OVERSHOOT_WEIGHT * mean_over, mean_rmse, mean_over


def tune_pi(
    *,
    cohort_seed: int = 2004,
    scenarios: Iterable[str] = ("1", "2", "3", "4"),
    grid: int = 4,
    max_evals: int = 12,
    duration_min: float | None = None,
) -> TuningResult:
    """Grid then Nelder-Mead (log-gains) on the training sheep; deterministic for given arguments."""
    from models.physiology.cohort import GENERATOR_VERSION

    names = list(scenarios)
    patients = training_patients(cohort_seed, names, duration_min)
    cache: dict[tuple[float, float], tuple[float, float, float]] = {}

    def evaluate(log_kp: float, log_ki: float) -> tuple[float, float, float]:
        kp = float(np.clip(math.exp(log_kp), *KP_RANGE))
        ki = float(np.clip(math.exp(log_ki), *KI_RANGE))
        key = (round(kp, 6), round(ki, 6))
        if key not in cache:
            cache[key] = score_gains(patients, PIGains(kp=kp, ki=ki))
        return cache[key]

    kp_grid = np.geomspace(*KP_RANGE, grid)
    ki_grid = np.geomspace(*KI_RANGE, grid)
    start = min(
        ((math.log(kp), math.log(ki)) for kp in kp_grid for ki in ki_grid),
        key=lambda p: evaluate(*p)[0],
    )
    if max_evals > 0:
        res = minimize(
            lambda v: evaluate(float(v[0]), float(v[1]))[0],
            np.array(start),
            method="Nelder-Mead",
            options={"maxfev": max_evals, "xatol": 0.02, "fatol": 0.01},
        )
        best = (float(res.x[0]), float(res.x[1]))
        if evaluate(*best)[0] > evaluate(*start)[0]:
            best = start
    else:
        best = start
    score, mean_rmse, mean_over = evaluate(*best)
    return TuningResult(
        kp=float(np.clip(math.exp(best[0]), *KP_RANGE)),
        ki=float(np.clip(math.exp(best[1]), *KI_RANGE)),
        score=score,
        mean_rmse_pct=mean_rmse,
        mean_overshoot_pct=mean_over,
        n_runs=len(patients),
        evaluations=len(cache),
        cohort={
            "name": "sheep-rafie",
            "generator_version": GENERATOR_VERSION,
            "seed": cohort_seed,
            "split": "train",
            "scenarios": names,
            "duration_min": duration_min or 180.0,
        },
    )
