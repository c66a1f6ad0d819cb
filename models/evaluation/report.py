"""The ``python -m models evaluate`` report: every model's tables on the held-out subjects, the lumped
baseline beside them, the ratios between them and (optionally) the figures.

The predictions and their scores are ``models.evaluation.predictions``; the figures are
``models.evaluation.figures``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.evaluation.predictions import (
    band_coverage,
    lower_bound_violation_by_step,
    score,
    uvae_ahead,
    uvae_free,
    uvae_horizons,
    vpg_ahead,
    vpg_free,
)
from models.physiology.cohort import Cohort, report_names
from models.physiology.lumped import evaluate_record, simulate_lumped
from models.physiology.lumped_population import lumped_population_report
from models.physiology.noise_floor import noise_floor_scores
from models.ssm.bnssm import BNSSM, VirtualPatientGenerator
from models.ssm.uvae_ssm import UVAESSM

PROTOCOL = (
    "Tables ('animal', 'human'): protocol A, the 20-step-ahead (2-min) prediction of every reading from "
    "the measured window that ended 20 steps earlier, re-encoded at every step and rolled through the "
    "transition under the measured infusion. UVAE-SSM: the controller's own prediction (disturbance "
    "estimated online from MAP and infusion only, 13 sigma points, process noise, per-step calibrated "
    "sigma). VPG: ensemble mean and std of 50 virtual patients (one transition-weight draw each) with "
    "the record's hemorrhage as their known input. 'free_rollout': protocol B, the free 180-min rollout "
    "from the first window under the known inputs (infusion and hemorrhage). 'noise_floor': the "
    "noiseless true MAP scored as a prediction of the measured MAP. 'lumped': models.physiology.lumped fitted to "
    "each subject's own record with the hemorrhage known (in-sample, the lumped model's best case); "
    "'lumped_population': one parameter set fitted on the training sheep, scored by protocol A with a "
    "Kalman filter on the infusion only (like the UVAE-SSM). Percent of measured MAP; readings flagged "
    "as artefacts are excluded from scoring and replaced in the encoder windows by the last valid "
    "reading; the same held-out subjects for every model (never used in training, nor in normalisation)."
)


def rest_drift(
    bnssm: BNSSM, *, baseline_mmhg: float = 100.0, minutes: float = 60.0, draws: int = 20
) -> dict[str, Any]:
    """The virtual patient left alone: normovolemic steady window, no bleed, no fluid, for ``minutes``."""
    generator = VirtualPatientGenerator(bnssm)
    steps = round(minutes / bnssm.dt_min)

    def drift(patient: Any) -> tuple[float, float]:
        start = patient.reset(np.full(bnssm.window, baseline_mmhg), np.zeros(bnssm.window))
        path = np.array([patient.step(0.0, 0.0) for _ in range(steps)])
        return float(path[-1] - start), float(np.max(np.abs(path - start)))

    end, worst = drift(generator.nominal())
    spread = np.array([drift(p)[0] for p in generator.draw(draws, seed=0)])
    return {
        "baseline_mmhg": baseline_mmhg,
        "minutes": minutes,
        "nominal_change_mmhg": round(end, 3),
        "nominal_max_abs_deviation_mmhg": round(worst, 3),
        f"draws_{draws}_change_mmhg_p5_p50_p95": [
            round(float(v), 3) for v in np.percentile(spread, [5, 50, 95])
        ],
    }


def evaluate(
    uvae: UVAESSM,
    bnssm: BNSSM,
    sheep: Cohort,
    human: Cohort,
    *,
    figures_dir: Path | None = None,
    seed: int = 0,
    include_lumped: bool = True,
) -> dict[str, Any]:
    """The ``evaluate --json`` payload (and the figures when ``figures_dir`` is given)."""
    cohorts = {"animal": sheep, "human": human}
    out: dict[str, Any] = {
        "uvae_ssm": {},
        "vpg": {},
        "lumped": {},
        "noise_floor": {},
        "free_rollout": {"uvae_ssm": {}, "vpg": {}, "vpg_nominal": {}},
        "coverage_lower95_by_step": {},
        "vpg_band_coverage_pct": {},
    }
    curves: dict[str, dict[str, dict[str, Any]]] = {}
    nominal = _nominal_bnssm(bnssm)
    for group, cohort in cohorts.items():
        names = report_names(cohort)
        for table in ("uvae_ssm", "vpg", "noise_floor", "vpg_band_coverage_pct"):
            out[table][group] = {}
        for table in out["free_rollout"]:
            out["free_rollout"][table][group] = {}
        curves[group] = {}
        records, horizons = [], []
        for name, subject_id in names.items():
            record = cohort.subject(subject_id)
            horizon = uvae_horizons(uvae, record)
            a_uvae = uvae_ahead(uvae, record, horizons=horizon)
            a_vpg = vpg_ahead(bnssm, record, seed=seed)
            b_uvae = uvae_free(uvae, record, seed=seed)
            b_vpg, b_vpg_all = vpg_free(bnssm, record, seed=seed)
            b_nominal, _ = vpg_free(nominal, record, n_patients=1, seed=seed)
            records.append(record)
            horizons.append(horizon)
            out["uvae_ssm"][group][name] = score(record, a_uvae)
            out["vpg"][group][name] = score(record, a_vpg)
            out["vpg_band_coverage_pct"][group][name] = band_coverage(record, a_vpg)
            out["noise_floor"][group][name] = {
                k: round(float(v), 3) for k, v in noise_floor_scores(record, a_uvae.index).items()
            }
            out["free_rollout"]["uvae_ssm"][group][name] = score(record, b_uvae, with_coverage=False)
            out["free_rollout"]["vpg"][group][name] = score(record, b_vpg)
            out["free_rollout"]["vpg_nominal"][group][name] = score(record, b_nominal, with_coverage=False)
            curves[group][name] = {
                "record": record,
                "uvae_ahead": a_uvae,
                "vpg_ahead": a_vpg,
                "uvae_free": b_uvae,
                "vpg_free": b_vpg,
                "vpg_free_all": b_vpg_all,
            }
        out["coverage_lower95_by_step"][group] = lower_bound_violation_by_step(records, horizons)
    out["rest_drift_mmhg"] = rest_drift(bnssm)
    out["lumped"] = _lumped(sheep, human, curves) if include_lumped else {}
    if include_lumped:
        out["lumped_population"] = lumped_population_report(sheep, human)
    out["protocol"] = PROTOCOL
    out["cohort"] = {
        "animal": {
            "name": sheep.name,
            "generator_version": sheep.version,
            "seed": sheep.seed,
            "subjects": report_names(sheep),
        },
        "human": {
            "name": human.name,
            "generator_version": human.version,
            "seed": human.seed,
            "subjects": report_names(human),
        },
    }
    out["ratios"] = _ratios(out)
    if figures_dir is not None:
        from models.evaluation.figures import write_figures  # matplotlib: only when asked

        out["figures"] = [str(p) for p in write_figures(curves, figures_dir, out["cohort"])]
    return out


def _nominal_bnssm(bnssm: BNSSM) -> BNSSM:
    """A copy whose posterior stds are zero: every weight draw is the posterior mean (the nominal patient)."""
    nominal = copy.deepcopy(bnssm)
    with torch.no_grad():
        for name, parameter in nominal.transition_net.named_parameters():
            if name.endswith("_rho"):
                parameter.fill_(-60.0)
    return nominal


def _lumped(sheep: Cohort, human: Cohort, curves: dict[str, dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """The lumped baseline's in-sample scores (``models.physiology.lumped``) and its curves for the figures."""
    result: dict[str, Any] = {}
    for group, cohort in (("animal", sheep), ("human", human)):
        result[group] = {}
        for name, subject_id in report_names(cohort).items():
            record = cohort.subject(subject_id)
            scores, fit = evaluate_record(record)
            result[group][name] = {k: round(float(v), 3) for k, v in scores.items()}
            predicted = simulate_lumped(
                fit.params, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg
            )
            curves[group][name]["lumped"] = np.asarray(predicted, dtype=np.float64)
    return result


def _ratios(out: dict[str, Any]) -> dict[str, float]:
    """Lumped RMSE / UVAE-SSM RMSE per held-out animal: in-sample (best case) and population (the
    like-for-like comparison; the issue asks for >= 1.5)."""
    ratios: dict[str, float] = {}
    for name, scores in out.get("lumped", {}).get("animal", {}).items():
        ours = out["uvae_ssm"]["animal"].get(name, {}).get("rmse")
        if ours:
            ratios[f"lumped_over_uvae_rmse_{name}"] = round(scores["rmse"] / ours, 3)
    population = out.get("lumped_population", {}).get("animal", {})
    for name, scores in population.items():
        ours = out["uvae_ssm"]["animal"].get(name, {}).get("rmse")
        rmse = scores.get("ahead", {}).get("rmse") if isinstance(scores, dict) else None
        if ours and rmse:
            ratios[f"population_lumped_over_uvae_rmse_{name}"] = round(rmse / ours, 3)
    return ratios
