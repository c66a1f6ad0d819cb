"""Performance metrics shared by every report.

Errors are percent of a reference: the measured MAP when scoring a prediction, the target MAP when
scoring a controller.  With prediction/measurement ``y`` and reference ``r`` the performance error of
sample ``i`` is ``PE_i = 100 (y_i - r_i) / r_i`` (Varvel et al. 1992).  All functions are pure numpy,
take 1-D arrays of equal length (a scalar reference is broadcast) and ignore nothing silently: NaN in
an input gives NaN out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

DT_MIN = 0.1


def _pe(values: ArrayLike, reference: ArrayLike) -> np.ndarray:
    """PE_i = 100 (y_i - r_i) / |r_i|, the per-sample performance error in percent."""
    y = np.asarray(values, dtype=float)
    r = np.broadcast_to(np.asarray(reference, dtype=float), y.shape)
    if y.ndim != 1 or y.size == 0:
        raise ValueError(f"expected a non-empty 1-D array, got shape {y.shape}")
    return 100.0 * (y - r) / np.abs(r)


def rmse_pct(values: ArrayLike, reference: ArrayLike) -> float:
    """Root-mean-square percentage error: sqrt(mean(PE_i^2))."""
    return float(np.sqrt(np.mean(_pe(values, reference) ** 2)))


def mae_pct(values: ArrayLike, reference: ArrayLike) -> float:
    """Mean absolute percentage error: mean(|PE_i|)."""
    return float(np.mean(np.abs(_pe(values, reference))))


def mdape_pct(values: ArrayLike, reference: ArrayLike) -> float:
    """Median absolute performance error (MDAPE): median(|PE_i|)."""
    return float(np.median(np.abs(_pe(values, reference))))


def mdpe_pct(values: ArrayLike, reference: ArrayLike) -> float:
    """Median performance error (MDPE, bias): median(PE_i); positive means above the reference."""
    return float(np.median(_pe(values, reference)))


def wobble_pct(values: ArrayLike, reference: ArrayLike) -> float:
    """Wobble (Varvel): median(|PE_i - MDPE|), the intra-individual variability of the error."""
    pe = _pe(values, reference)
    return float(np.median(np.abs(pe - np.median(pe))))


def _after(time_min: ArrayLike, start_min: float, n: int) -> np.ndarray:
    t = np.asarray(time_min, dtype=float)
    if t.shape != (n,):
        raise ValueError(f"time_min has shape {t.shape}, expected ({n},)")
    return t >= start_min - 1e-9


def b60_pct(
    map_mmhg: ArrayLike, time_min: ArrayLike, *, start_min: float = 30.0, floor_mmhg: float = 60.0
) -> float:
    """B60: percent of samples at or after controller activation (``start_min``) with MAP < ``floor_mmhg``."""
    y = np.asarray(map_mmhg, dtype=float)
    active = _after(time_min, start_min, y.size)
    if not active.any():
        raise ValueError(f"no samples at or after start_min={start_min}")
    return float(100.0 * np.mean(y[active] < floor_mmhg))


def total_infusion_ml(infusion_ml_min: ArrayLike, dt_min: float = DT_MIN) -> float:
    """Total infused volume: sum of rate_k * dt over the intervals (rates hold over [t_k, t_k+1)).

    Pass the rates of the intervals actually run (for a record of n samples, the first n - 1 rates).
    """
    return float(np.sum(np.asarray(infusion_ml_min, dtype=float)) * dt_min)


def _target_reached(
    map_mmhg: ArrayLike, time_min: ArrayLike, target_mmhg: float, start_min: float, tolerance_mmhg: float
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """(MAP, time, index of the first sample from ``start_min`` with MAP >= target - tolerance or None)."""
    y = np.asarray(map_mmhg, dtype=float)
    t = np.asarray(time_min, dtype=float)
    hit = np.flatnonzero(_after(t, start_min, y.size) & (y >= target_mmhg - tolerance_mmhg))
    return y, t, int(hit[0]) if hit.size else None


def time_to_target_min(
    map_mmhg: ArrayLike,
    time_min: ArrayLike,
    target_mmhg: float,
    *,
    start_min: float = 30.0,
    tolerance_mmhg: float = 5.0,
) -> float:
    """Minutes from ``start_min`` to the first sample with MAP >= target - tolerance; NaN if never reached."""
    _, t, hit = _target_reached(map_mmhg, time_min, target_mmhg, start_min, tolerance_mmhg)
    return float(t[hit] - start_min) if hit is not None else float("nan")


def overshoot_pct(
    map_mmhg: ArrayLike,
    time_min: ArrayLike,
    target_mmhg: float,
    *,
    start_min: float = 30.0,
    tolerance_mmhg: float = 5.0,
) -> float:
    """Overshoot: 100 max(0, max MAP after reaching the target - target) / target; 0 if never reached.

    "Reaching the target" is the first sample counted by ``time_to_target_min``.
    """
    y, _, hit = _target_reached(map_mmhg, time_min, target_mmhg, start_min, tolerance_mmhg)
    if hit is None:
        return 0.0
    return float(100.0 * max(0.0, float(np.max(y[hit:])) - target_mmhg) / target_mmhg)


def band_coverage_pct(reference: ArrayLike, mean: ArrayLike, sigma: ArrayLike, *, k: float = 2.0) -> float:
    """Percent of reference samples inside the band mean +- k sigma (k = 2 for the paper's +-2 sigma band)."""
    r = np.asarray(reference, dtype=float)
    m = np.broadcast_to(np.asarray(mean, dtype=float), r.shape)
    s = np.broadcast_to(np.asarray(sigma, dtype=float), r.shape)
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f"expected a non-empty 1-D array, got shape {r.shape}")
    if np.any(s < 0):
        raise ValueError("sigma must be non-negative")
    return float(100.0 * np.mean(np.abs(r - m) <= k * s))


def prediction_scores(predicted: ArrayLike, measured: ArrayLike) -> dict[str, float]:
    """The paper's prediction table entries: RMSE, MAE and MDAPE in percent of the measured MAP."""
    return {
        "rmse": rmse_pct(predicted, measured),
        "mae": mae_pct(predicted, measured),
        "mdape": mdape_pct(predicted, measured),
    }
