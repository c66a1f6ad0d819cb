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

import numpy as np
import torch

from models.metrics import band_coverage_pct, prediction_scores
from models.physiology.cohort import SubjectRecord
from models.ssm.bnssm import BNSSM
from models.ssm.prediction import HorizonPredictions, predict_horizons, targets_of
from models.ssm.uvae_ssm import UVAESSM
from models.ssm.windows import hold_last_valid

AHEAD_STEPS = 20
N_SAMPLES = 50
BATCH_WINDOWS = 256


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


def band_coverage(record: SubjectRecord, prediction: Prediction) -> float:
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
