"""Open-loop evaluation of the UVAE-SSM and the VPG (BNSSM) on held-out sheep and human sessions.

Two prediction protocols (both reported; the "animal"/"human" tables use protocol A):

A. ``ahead``: the 20-step-ahead (2-min) prediction from re-encoded measured windows, the way the
   controller uses the model. UVAE-SSM: exactly the controller's prediction
   (``models.ssm.prediction.predict_horizons``): at every reading the disturbance is estimated online from
   MAP and infusion only, the window is encoded, and the sigma points are rolled 20 steps under the
   measured infusion with the disturbance held at its estimate; mean and the calibrated predictive
   sigma. VPG (the simulator): 50 virtual patients (one transition-weight draw each) with the
   record's hemorrhage as their known input; ensemble mean and std.
B. ``free``: the free 180-min rollout from the first window (k = 20) under the known inputs (measured
   infusion and the protocol's hemorrhage), never corrected by measurements.

Scores are percent of the measured MAP (``models.metrics``) over the readings not flagged as
artefacts (the encoder windows carry the last valid reading in their place, as a bedside
signal-quality filter would); ``coverage_2sigma`` is the percent of those readings inside mean +- 2 sigma.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.metrics import band_coverage_pct, prediction_scores
from models.physiology.cohort import Cohort, SubjectRecord, report_names
from models.physiology.noise_floor import noise_floor_scores
from models.ssm.bnssm import BNSSM, VirtualPatientGenerator
from models.ssm.prediction import HorizonPredictions, predict_horizons, targets_of
from models.ssm.uvae_ssm import UVAESSM
from models.ssm.windows import hold_last_valid

AHEAD_STEPS = 20
N_SAMPLES = 50
BATCH_WINDOWS = 256

PROTOCOL = (
    "Tables ('animal', 'human'): protocol A, the 20-step-ahead (2-min) prediction of every reading from "
    "the measured window that ended 20 steps earlier, re-encoded at every step and rolled through the "
    "transition under the measured infusion. UVAE-SSM: the controller's own prediction (disturbance "
    "estimated online from MAP and infusion only, 13 sigma points, process noise, per-step calibrated "
    "sigma). VPG: ensemble mean and std of 50 virtual patients (one transition-weight draw each) with "
    "the record's hemorrhage as their known input. 'free_rollout': protocol B, the free 180-min rollout "
    "from the first window under the known inputs (infusion and hemorrhage). 'noise_floor': the "
    "noiseless true MAP scored as a prediction of the measured MAP. 'lumped': models.lumped fitted to "
    "each subject's own record with the hemorrhage known (in-sample, the lumped model's best case); "
    "'lumped_population': one parameter set fitted on the training sheep, scored by protocol A with a "
    "Kalman filter on the infusion only (like the UVAE-SSM). Percent of measured MAP; readings flagged "
    "as artefacts are excluded from scoring and replaced in the encoder windows by the last valid "
    "reading; the same held-out subjects for every model (never used in training, nor in normalisation)."
)


@dataclass
class Prediction:
    """Predicted mean and sigma (mmHg) for the readings ``y[index]``."""

    index: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    band: tuple[np.ndarray, np.ndarray] | None = None  # (low, high): the ensemble's 2.5-97.5 % band


def _windows(record: SubjectRecord, ks: np.ndarray, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    y = hold_last_valid(record.map_mmhg, record.artefact_mask)
    u = np.asarray(record.infusion_ml_min, dtype=np.float64)
    offsets = np.arange(window)
    map_win = y[ks[:, None] - window + 1 + offsets]
    inf_win = u[ks[:, None] - window + offsets]
    return torch.tensor(map_win, dtype=torch.float32), torch.tensor(inf_win, dtype=torch.float32)


def _future(record: SubjectRecord, ks: np.ndarray, steps: int) -> torch.Tensor:
    u = np.asarray(record.infusion_ml_min, dtype=np.float64)
    return torch.tensor(u[ks[:, None] + np.arange(steps)], dtype=torch.float32)


def uvae_horizons(model: UVAESSM, record: SubjectRecord, *, steps: int = AHEAD_STEPS) -> HorizonPredictions:
    """The controller's horizon predictions from every reading of ``record``."""
    return predict_horizons(
        model, record.map_mmhg, record.infusion_ml_min, steps=steps, artefact_mask=record.artefact_mask
    )


def uvae_ahead(
    model: UVAESSM,
    record: SubjectRecord,
    *,
    steps: int = AHEAD_STEPS,
    horizons: HorizonPredictions | None = None,
) -> Prediction:
    """Protocol A for the UVAE-SSM: the ``steps``-ahead prediction of every reading it can reach."""
    pred = horizons if horizons is not None else uvae_horizons(model, record, steps=steps)
    return Prediction(pred.origins + steps, pred.mean[:, steps - 1], pred.sigma[:, steps - 1])


def lower_bound_violation_by_step(
    records: list[SubjectRecord], horizons: list[HorizonPredictions], *, z: float = 1.645
) -> dict[str, list[float]]:
    """Percent of true (and of measured) MAP below ``mean - z sigma`` at each horizon step, pooled."""
    below_true, below_measured, counts = [], [], []
    for record, pred in zip(records, horizons, strict=True):
        steps = pred.mean.shape[1]
        lower = pred.mean - z * pred.sigma
        keep = ~targets_of(
            np.zeros(record.map_mmhg.size, bool) if record.artefact_mask is None else record.artefact_mask,
            pred.origins,
            steps,
        )
        below_true.append(((targets_of(record.map_true_mmhg, pred.origins, steps) < lower) & keep).sum(0))
        below_measured.append(((targets_of(record.map_mmhg, pred.origins, steps) < lower) & keep).sum(0))
        counts.append(keep.sum(0))
    n = np.sum(counts, axis=0)
    return {
        "true_map_pct": [round(float(v), 2) for v in 100.0 * np.sum(below_true, axis=0) / n],
        "measured_map_pct": [round(float(v), 2) for v in 100.0 * np.sum(below_measured, axis=0) / n],
    }


@torch.no_grad()
def uvae_free(
    model: UVAESSM, record: SubjectRecord, *, n_samples: int = N_SAMPLES, seed: int = 0
) -> Prediction:
    """Protocol B for the UVAE-SSM: free rollout from the first window to the end of the record, under
    the known inputs (measured infusion, the protocol's hemorrhage as the disturbance)."""
    n = record.map_mmhg.size
    k0 = model.window
    steps = n - 1 - k0
    map_win, inf_win = _windows(record, np.array([k0]), model.window)
    future = torch.tensor(record.infusion_ml_min[k0 : k0 + steps], dtype=torch.float32)[None]
    bleed = torch.tensor(record.hemorrhage_ml_min[k0 : k0 + steps], dtype=torch.float32)[None]
    mu_x, _ = model.encode(map_win, inf_win)
    mean, _ = model.rollout(mu_x, future, bleed)
    std = np.sqrt(model.process_var_mmhg2(steps))
    return Prediction(np.arange(k0 + 1, n), mean[0].double().numpy(), std)


@torch.no_grad()
def vpg_ahead(
    bnssm: BNSSM,
    record: SubjectRecord,
    *,
    steps: int = AHEAD_STEPS,
    n_patients: int = N_SAMPLES,
    seed: int = 0,
) -> Prediction:
    """Protocol A for the VPG: 50 virtual patients (weight draws) from every re-encoded window."""
    n = record.map_mmhg.size
    targets = np.arange(bnssm.window + steps, n)
    weights = bnssm.transition_net.sample_weights(n_patients, torch.Generator().manual_seed(seed))
    means, sigmas, lows, highs = [], [], [], []
    for chunk in np.array_split(targets, max(1, targets.size // BATCH_WINDOWS)):
        ks = chunk - steps
        map_win, inf_win = _windows(record, ks, bnssm.window)
        future = _future(record, ks, steps)
        bleed = torch.tensor(record.hemorrhage_ml_min[ks[:, None] + np.arange(steps)], dtype=torch.float32)
        x = bnssm.encode(map_win, inf_win).expand(n_patients, -1, -1)
        for j in range(steps):
            x = bnssm.transition(
                x, future[:, j].expand(n_patients, -1), weights, bleed[:, j].expand(n_patients, -1)
            )
        y = bnssm.decode(x)  # [patients, windows]
        means.append(y.mean(0))
        sigmas.append(y.std(0, unbiased=False))
        lows.append(torch.quantile(y, 0.025, dim=0))
        highs.append(torch.quantile(y, 0.975, dim=0))
    pred = Prediction(targets, torch.cat(means).double().numpy(), torch.cat(sigmas).double().numpy())
    pred.band = (torch.cat(lows).double().numpy(), torch.cat(highs).double().numpy())
    return pred


@torch.no_grad()
def vpg_free(
    bnssm: BNSSM, record: SubjectRecord, *, n_patients: int = N_SAMPLES, seed: int = 0
) -> tuple[Prediction, np.ndarray]:
    """Protocol B for the VPG; also returns every patient's trajectory ``[patients, steps]``."""
    n = record.map_mmhg.size
    k0 = bnssm.window
    map_win, inf_win = _windows(record, np.array([k0]), bnssm.window)
    future = torch.tensor(record.infusion_ml_min[k0 : n - 1], dtype=torch.float32).unsqueeze(0)
    bleed = torch.tensor(record.hemorrhage_ml_min[k0 : n - 1], dtype=torch.float32).unsqueeze(0)
    weights = bnssm.transition_net.sample_weights(n_patients, torch.Generator().manual_seed(seed))
    x0 = bnssm.encode(map_win, inf_win).expand(n_patients, -1, -1)
    ys = bnssm.rollout(
        x0, future.expand(n_patients, -1).unsqueeze(1), weights, bleed.expand(n_patients, -1).unsqueeze(1)
    )[:, 0, :]
    index = np.arange(k0 + 1, n)
    return Prediction(
        index, ys.mean(0).double().numpy(), ys.std(0, unbiased=False).double().numpy()
    ), ys.double().numpy()


def score(record: SubjectRecord, prediction: Prediction, *, with_coverage: bool = True) -> dict[str, float]:
    """RMSE / MAE / MDAPE (percent of measured MAP) and +-2 sigma coverage over non-artefact readings."""
    measured = np.asarray(record.map_mmhg, dtype=np.float64)[prediction.index]
    mask = record.artefact_mask
    keep = (
        np.ones(measured.size, dtype=bool)
        if mask is None
        else ~np.asarray(mask, dtype=bool)[prediction.index]
    )
    scores = prediction_scores(prediction.mean[keep], measured[keep])
    if with_coverage:
        scores["coverage_2sigma"] = band_coverage_pct(
            measured[keep], prediction.mean[keep], prediction.sigma[keep], k=2.0
        )
    return {k: round(float(v), 3) for k, v in scores.items()}


def _band_coverage(record: SubjectRecord, prediction: Prediction) -> float:
    """Percent of the non-artefact measured readings inside the ensemble's 2.5-97.5 % band."""
    assert prediction.band is not None
    measured = np.asarray(record.map_mmhg, dtype=np.float64)[prediction.index]
    keep = (
        np.ones(measured.size, bool)
        if record.artefact_mask is None
        else ~record.artefact_mask[prediction.index]
    )
    low, high = prediction.band
    inside = (measured >= low) & (measured <= high)
    return round(100.0 * float(inside[keep].mean()), 2)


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
            out["vpg_band_coverage_pct"][group][name] = _band_coverage(record, a_vpg)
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
        from models.physiology.lumped_population import lumped_population_report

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
        from models.evaluation_figures import write_figures

        out["figures"] = [str(p) for p in write_figures(curves, figures_dir, out["cohort"])]
    return out


def _nominal_bnssm(bnssm: BNSSM) -> BNSSM:
    """A copy whose posterior stds are zero: every weight draw is the posterior mean (the nominal patient)."""
    import copy

    nominal = copy.deepcopy(bnssm)
    with torch.no_grad():
        for name, parameter in nominal.transition_net.named_parameters():
            if name.endswith("_rho"):
                parameter.fill_(-60.0)
    return nominal


def _lumped(sheep: Cohort, human: Cohort, curves: dict[str, dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """The lumped baseline's scores via ``models.lumped`` (absent until that module exists)."""
    try:
        from models.physiology import lumped
    except ImportError:
        return {}
    result: dict[str, Any] = {}
    for group, cohort in (("animal", sheep), ("human", human)):
        result[group] = {}
        for name, subject_id in report_names(cohort).items():
            record = cohort.subject(subject_id)
            scores, fit = lumped.evaluate_record(record)
            result[group][name] = {k: round(float(v), 3) for k, v in scores.items()}
            predicted = lumped.simulate_lumped(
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
