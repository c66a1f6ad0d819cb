"""Open-loop evaluation of the UVAE-SSM and the VPG (BNSSM) on held-out sheep and human sessions.

Two prediction protocols (both reported; the "animal"/"human" tables use protocol A):

A. ``ahead``: the 20-step-ahead (2-min) prediction from re-encoded measured windows, the way the
   controller uses the model. For every target reading ``y[t]`` the window ending at ``k = t - 20``
   (``y[k-19..k]``, ``u[k-20..k-1]``) is encoded and rolled 20 steps through the transition under the
   measured infusion ``u[k..t-1]``. UVAE-SSM: T = 50 draws from the encoder posterior; mean and the
   total predictive sigma (spread of the draws + decoder sigma). VPG: 50 virtual patients (one
   transition-weight draw each); ensemble mean and std.
B. ``free``: the free 180-min rollout from the first window (k = 20) under the measured infusion
   only, never corrected by measurements. Hemorrhage is not a model input, so the later bleeds are
   invisible to it: this shows long-horizon drift, not the controller's use.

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

from models.bnssm import BNSSM
from models.cohort import Cohort, SubjectRecord, report_names
from models.metrics import band_coverage_pct, prediction_scores
from models.training import hold_last_valid
from models.uvae_ssm import UVAESSM

AHEAD_STEPS = 20
N_SAMPLES = 50
BATCH_WINDOWS = 256

PROTOCOL = (
    "Tables ('animal', 'human'): protocol A, the 20-step-ahead (2-min) prediction of every reading from "
    "the measured window that ended 20 steps earlier, re-encoded at every step and rolled through the "
    "transition under the measured infusion (what the controller uses); UVAE-SSM mean and total sigma "
    "from T=50 encoder-posterior draws plus the decoder sigma; VPG ensemble mean and std of 50 virtual "
    "patients (one transition-weight draw each). 'free_rollout': protocol B, the free 180-min rollout "
    "from the first window under the measured infusion only (hemorrhage is not a model input). Lumped: "
    "models.lumped fitted to each subject's own record, open loop with the known infusion and hemorrhage "
    "(no coverage). Percent of measured MAP; readings flagged as artefacts are excluded from scoring and replaced in "
    "the encoder windows by the last valid reading; "
    "the same held-out subjects for every model (never used in training, nor in normalisation)."
)


@dataclass
class Prediction:
    """Predicted mean and sigma (mmHg) for the readings ``y[index]``."""

    index: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray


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


@torch.no_grad()
def uvae_ahead(
    model: UVAESSM,
    record: SubjectRecord,
    *,
    steps: int = AHEAD_STEPS,
    n_samples: int = N_SAMPLES,
    seed: int = 0,
) -> Prediction:
    """Protocol A for the UVAE-SSM: the ``steps``-ahead prediction of every reading it can reach."""
    n = record.map_mmhg.size
    targets = np.arange(model.window + steps, n)
    gen = torch.Generator().manual_seed(seed)
    means, sigmas = [], []
    for chunk in np.array_split(targets, max(1, targets.size // BATCH_WINDOWS)):
        ks = chunk - steps
        map_win, inf_win = _windows(record, ks, model.window)
        future = _future(record, ks, steps)
        mu_x, std_x = model.encode(map_win, inf_win)
        b = ks.size
        x = model.sample_latent(mu_x.expand(n_samples, -1, -1), std_x.expand(n_samples, -1, -1), gen)
        x = x.reshape(n_samples * b, -1)
        u_rep = future.repeat(n_samples, 1)
        for j in range(steps):
            x = model.transition(x, u_rep[:, j])
        mu_y, sigma_y = model.decode(x)
        mu_y, sigma_y = mu_y.reshape(n_samples, b), sigma_y.reshape(n_samples, b)
        means.append(mu_y.mean(0))
        sigmas.append(torch.sqrt((sigma_y**2).mean(0) + mu_y.var(0, unbiased=False)))
    return Prediction(targets, torch.cat(means).double().numpy(), torch.cat(sigmas).double().numpy())


@torch.no_grad()
def uvae_free(
    model: UVAESSM, record: SubjectRecord, *, n_samples: int = N_SAMPLES, seed: int = 0
) -> Prediction:
    """Protocol B for the UVAE-SSM: free rollout from the first window to the end of the record."""
    n = record.map_mmhg.size
    k0 = model.window
    steps = n - 1 - k0
    map_win, inf_win = _windows(record, np.array([k0]), model.window)
    future = torch.tensor(record.infusion_ml_min[k0 : k0 + steps], dtype=torch.float32)
    mean, std = model.predict(
        map_win[0].numpy(), inf_win[0].numpy(), future.numpy(), n_samples=n_samples, seed=seed
    )
    return Prediction(np.arange(k0 + 1, n), mean[0], std[0])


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
    means, sigmas = [], []
    for chunk in np.array_split(targets, max(1, targets.size // BATCH_WINDOWS)):
        ks = chunk - steps
        map_win, inf_win = _windows(record, ks, bnssm.window)
        future = _future(record, ks, steps)
        x = bnssm.encode(map_win, inf_win).expand(n_patients, -1, -1)
        for j in range(steps):
            x = bnssm.transition(x, future[:, j].expand(n_patients, -1), weights)
        y = bnssm.decode(x)  # [patients, windows]
        means.append(y.mean(0))
        sigmas.append(y.std(0, unbiased=False))
    return Prediction(targets, torch.cat(means).double().numpy(), torch.cat(sigmas).double().numpy())


@torch.no_grad()
def vpg_free(
    bnssm: BNSSM, record: SubjectRecord, *, n_patients: int = N_SAMPLES, seed: int = 0
) -> tuple[Prediction, np.ndarray]:
    """Protocol B for the VPG; also returns every patient's trajectory ``[patients, steps]``."""
    n = record.map_mmhg.size
    k0 = bnssm.window
    map_win, inf_win = _windows(record, np.array([k0]), bnssm.window)
    future = torch.tensor(record.infusion_ml_min[k0 : n - 1], dtype=torch.float32).unsqueeze(0)
    weights = bnssm.transition_net.sample_weights(n_patients, torch.Generator().manual_seed(seed))
    x0 = bnssm.encode(map_win, inf_win).expand(n_patients, -1, -1)
    ys = bnssm.rollout(x0, future.expand(n_patients, -1).unsqueeze(1), weights)[:, 0, :]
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
        "free_rollout": {"uvae_ssm": {}, "vpg": {}},
    }
    curves: dict[str, dict[str, dict[str, Any]]] = {}
    for group, cohort in cohorts.items():
        names = report_names(cohort)
        for table in ("uvae_ssm", "vpg"):
            out[table][group] = {}
            out["free_rollout"][table][group] = {}
        curves[group] = {}
        for name, subject_id in names.items():
            record = cohort.subject(subject_id)
            a_uvae = uvae_ahead(uvae, record, seed=seed)
            a_vpg = vpg_ahead(bnssm, record, seed=seed)
            b_uvae = uvae_free(uvae, record, seed=seed)
            b_vpg, b_vpg_all = vpg_free(bnssm, record, seed=seed)
            out["uvae_ssm"][group][name] = score(record, a_uvae)
            out["vpg"][group][name] = score(record, a_vpg)
            out["free_rollout"]["uvae_ssm"][group][name] = score(record, b_uvae)
            out["free_rollout"]["vpg"][group][name] = score(record, b_vpg)
            curves[group][name] = {
                "record": record,
                "uvae_ahead": a_uvae,
                "vpg_ahead": a_vpg,
                "uvae_free": b_uvae,
                "vpg_free": b_vpg,
                "vpg_free_all": b_vpg_all,
            }
    out["lumped"] = _lumped(sheep, human, curves) if include_lumped else {}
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


def _lumped(sheep: Cohort, human: Cohort, curves: dict[str, dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """The lumped baseline's scores via ``models.lumped`` (absent until that module exists)."""
    try:
        from models import lumped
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
    """Lumped RMSE / UVAE-SSM RMSE per held-out animal (the issue asks for >= 1.5)."""
    ratios: dict[str, float] = {}
    for name, scores in out.get("lumped", {}).get("animal", {}).items():
        ours = out["uvae_ssm"]["animal"].get(name, {}).get("rmse")
        if ours:
            ratios[f"lumped_over_uvae_rmse_{name}"] = round(scores["rmse"] / ours, 3)
    return ratios
