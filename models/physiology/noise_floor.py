"""The measurement-noise floor of an error table (PHYSIOLOGY.md, "Observation model (revised)").

The floor is the noiseless true MAP (``SubjectRecord.map_true_mmhg``: hemodynamic pressure plus the
slow physiological variation) scored as a *prediction* of the measured MAP, with the same metrics as
every model (``models.metrics.prediction_scores``: RMSE, MAE, MDAPE in percent of the measured MAP) over
the readings not flagged as artefacts.  It is what a predictor that knew the true state exactly would
score; it is set by the white 6-s measurement noise alone.
"""

from __future__ import annotations

import numpy as np

from models.metrics import prediction_scores
from models.physiology.cohort import SubjectRecord


def noise_floor_scores(record: SubjectRecord, index: np.ndarray | None = None) -> dict[str, float]:
    """RMSE / MAE / MDAPE (%) of ``map_true_mmhg`` against ``map_mmhg``, artefacts excluded.

    ``index`` restricts the readings scored (e.g. the targets of a prediction protocol); default all.
    """
    measured = np.asarray(record.map_mmhg, dtype=float)
    true = np.asarray(record.map_true_mmhg, dtype=float)
    keep = np.ones(measured.size, dtype=bool)
    if record.artefact_mask is not None:
        keep &= ~np.asarray(record.artefact_mask, dtype=bool)
    if index is not None:
        selected = np.zeros(measured.size, dtype=bool)
        selected[np.asarray(index)] = True
        keep &= selected
    return prediction_scores(true[keep], measured[keep])


__all__ = ["noise_floor_scores"]
