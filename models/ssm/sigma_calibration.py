"""Split-conformal calibration of the UVAE-SSM's predictive sigma, one scale per horizon step.

Training learns the decoder's noise and the transition's process noise, but the controller's
predictive sigma also has to carry what training does not see: the error of the online disturbance
estimate, which grows along the horizon. So after training, on the validation animals (training
subjects never fitted, the same ones early stopping used), the controller's own predictions
(``models.ssm.prediction.predict_horizons``) are compared with the readings, and for each step ``j`` the
scale ``c_j`` is the one that makes the one-sided 95 % bound ``mean - 1.645 c_j sigma_j`` fail on 5 %
of the validation readings (a split-conformal quantile, Vovk et al. 2005; Angelopoulos & Bates 2021).
The scales are stored in the checkpoint (``UVAESSM.sigma_scale``) and applied wherever sigma is used.
"""

from __future__ import annotations

from collections.abc import Sequence
from statistics import NormalDist
from typing import Any

import numpy as np
import torch

from models.ssm.prediction import predict_horizons, targets_of
from models.ssm.uvae_ssm import MAX_SIGMA_STEPS, UVAESSM

LOWER_TAIL = 0.05


def fit_sigma_scale(
    model: UVAESSM, records: Sequence[Any], *, steps: int = MAX_SIGMA_STEPS, stride: int = 2
) -> dict[str, Any]:
    """Fit ``model.sigma_scale`` in place on ``records``; returns the fitted scales and their support.

    ``records`` carry ``map_mmhg``, ``infusion_ml_min`` and ``artefact_mask`` (cohort records).
    """
    buffer = model.get_buffer("sigma_scale")
    with torch.no_grad():
        buffer.fill_(1.0)
    z = NormalDist().inv_cdf(1.0 - LOWER_TAIL)
    standardised = []
    for record in records:
        pred = predict_horizons(
            model, record.map_mmhg, record.infusion_ml_min, steps=steps, artefact_mask=record.artefact_mask,
            stride=stride,
        )  # fmt: skip
        measured = targets_of(record.map_mmhg, pred.origins, steps)
        mask = record.artefact_mask
        bad = np.zeros_like(measured, dtype=bool) if mask is None else targets_of(mask, pred.origins, steps)
        score = (pred.mean - measured) / pred.sigma_raw  # > 0 where the reading fell below the mean
        score[bad] = np.nan
        standardised.append(score)
    scores = np.concatenate(standardised)
    n = np.sum(np.isfinite(scores), axis=0)
    # conformal quantile with the finite-sample correction ceil((n + 1)(1 - alpha)) / n
    level = np.minimum(np.ceil((n + 1) * (1.0 - LOWER_TAIL)) / np.maximum(n, 1), 1.0)
    quantiles = np.array([np.nanquantile(scores[:, j], level[j]) for j in range(steps)])
    scale = np.maximum(quantiles / z, 0.05)
    with torch.no_grad():
        buffer[:steps] = torch.tensor(scale, dtype=buffer.dtype)
    return {
        "method": "split-conformal, one-sided 5 % lower quantile per horizon step",
        "subjects": [getattr(r, "subject_id", "?") for r in records],
        "n_per_step": [int(v) for v in n[[0, 9, 19, min(49, steps - 1), steps - 1]]],
        "scale_steps_1_10_20_50_100": [
            round(float(v), 4) for v in scale[[0, 9, 19, min(49, steps - 1), steps - 1]]
        ],
    }
