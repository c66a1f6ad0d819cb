"""Training data: recorded series, their encoder windows and the training/validation split.

Window convention (docs/CONTRACTS.md): at step k the encoder sees ``y[k-N+1..k]`` and ``u[k-N..k-1]``.
Encoder windows hold artefact-repaired readings (``hold_last_valid``); samples flagged as artefacts are
never used as targets.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class Series:
    """One recorded subject: MAP readings and the rate running over each following interval."""

    subject_id: str
    map_mmhg: np.ndarray
    infusion_ml_min: np.ndarray
    artefact_mask: np.ndarray | None = None
    hemorrhage_ml_min: np.ndarray | None = None  # the protocol's bleeding over each interval (None: none)


@dataclass
class WindowSet:
    """All encoder windows of a list of series, contiguous per subject (index i+j is step k+j).

    Encoder windows hold the artefact-repaired readings (``hold_last_valid``); ``y_now`` the recorded ones.

    ``map_win[i] = y[k-N+1..k]``, ``inf_win[i] = u[k-N..k-1]``, ``y_now[i] = y[k]``, ``u_now[i] = u[k]``,
    ``h_now[i] = h[k]`` (the bleeding over the interval after reading k: the disturbance input),
    ``valid[i]`` is False where ``y[k]`` is an artefact, ``left[i]`` is how many further steps of the same
    subject follow (so a rollout of H steps from i needs ``left[i] >= H``).
    """

    map_win: torch.Tensor
    inf_win: torch.Tensor
    y_now: torch.Tensor
    u_now: torch.Tensor
    h_now: torch.Tensor
    valid: torch.Tensor
    left: torch.Tensor
    subject: np.ndarray

    def __len__(self) -> int:
        return int(self.y_now.shape[0])

    def starts(self, horizon: int) -> np.ndarray:
        """Indices from which a ``horizon``-step rollout stays inside one subject."""
        return np.flatnonzero(self.left.numpy() >= horizon)


def hold_last_valid(map_mmhg: np.ndarray, artefact_mask: np.ndarray | None) -> np.ndarray:
    """MAP with each flagged artefact replaced by the last valid reading (the first valid one at the start).

    This is what a bedside signal-quality filter feeds the encoder; targets flagged as artefacts are
    excluded from every loss and score instead.
    """
    y = np.asarray(map_mmhg, dtype=np.float64).copy()
    if artefact_mask is None:
        return y
    bad = np.asarray(artefact_mask, dtype=bool) | ~np.isfinite(y)
    if not bad.any():
        return y
    if bad.all():
        raise ValueError("every reading is flagged as an artefact")
    idx = np.where(~bad, np.arange(y.size), -1)
    np.maximum.accumulate(idx, out=idx)
    first_valid = int(np.flatnonzero(~bad)[0])
    idx[idx < 0] = first_valid
    return y[idx]


def build_windows(series: Sequence[Series], window: int) -> WindowSet:
    maps, infs, ys, us, hs, valid, left, subj = [], [], [], [], [], [], [], []
    for s in series:
        raw = np.asarray(s.map_mmhg, dtype=np.float64)
        y = hold_last_valid(raw, s.artefact_mask)
        u = np.asarray(s.infusion_ml_min, dtype=np.float64)
        h = (
            np.zeros_like(u)
            if s.hemorrhage_ml_min is None
            else np.asarray(s.hemorrhage_ml_min, dtype=np.float64)
        )
        if y.shape != u.shape or y.ndim != 1 or h.shape != u.shape:
            raise ValueError(f"{s.subject_id}: MAP and infusion must be 1-D arrays of equal length")
        if y.size <= window + 1:
            raise ValueError(f"{s.subject_id}: {y.size} samples are too few for a window of {window}")
        ks = np.arange(window, y.size)
        y_view = np.lib.stride_tricks.sliding_window_view(y, window)  # row j = y[j..j+N-1]
        u_view = np.lib.stride_tricks.sliding_window_view(u, window)
        maps.append(y_view[ks - window + 1])
        infs.append(u_view[ks - window])
        ys.append(y[ks])
        us.append(u[ks])
        hs.append(h[ks])
        mask = (
            np.zeros(y.size, dtype=bool)
            if s.artefact_mask is None
            else np.asarray(s.artefact_mask, dtype=bool)
        )
        valid.append(~mask[ks] & np.isfinite(y[ks]))
        left.append(y.size - 1 - ks)
        subj.append(np.full(ks.size, s.subject_id, dtype=object))
    return WindowSet(
        map_win=torch.tensor(np.concatenate(maps), dtype=torch.float32),
        inf_win=torch.tensor(np.concatenate(infs), dtype=torch.float32),
        y_now=torch.tensor(np.concatenate(ys), dtype=torch.float32),
        u_now=torch.tensor(np.concatenate(us), dtype=torch.float32),
        h_now=torch.tensor(np.concatenate(hs), dtype=torch.float32),
        valid=torch.tensor(np.concatenate(valid)),
        left=torch.tensor(np.concatenate(left)),
        subject=np.concatenate(subj),
    )


def normalisation_of(series: Sequence[Series]) -> tuple[float, float]:
    """Mean and std of the non-artefact MAP readings (call with training subjects only)."""
    values = []
    for s in series:
        y = np.asarray(s.map_mmhg, dtype=np.float64)
        mask = (
            np.zeros(y.size, dtype=bool)
            if s.artefact_mask is None
            else np.asarray(s.artefact_mask, dtype=bool)
        )
        values.append(y[~mask & np.isfinite(y)])
    flat = np.concatenate(values)
    return float(flat.mean()), float(flat.std())


def split_validation(
    series: Sequence[Series], n_validation: int, seed: int
) -> tuple[list[Series], list[Series]]:
    """Seeded choice of ``n_validation`` of the training subjects for early stopping (the rest fit)."""
    if n_validation <= 0:
        return list(series), []
    if n_validation >= len(series):
        raise ValueError(f"need more than {n_validation} training subjects, got {len(series)}")
    rng = np.random.default_rng(seed + 7919)
    chosen = set(rng.choice(len(series), size=n_validation, replace=False).tolist())
    return [s for i, s in enumerate(series) if i not in chosen], [
        s for i, s in enumerate(series) if i in chosen
    ]


def series_from_records(
    records: Sequence[Any], *, rest_baseline_min: float = 0.0, seed: int = 0
) -> list[Series]:
    """``Series`` from ``models.physiology.cohort.SubjectRecord``-like objects, optionally with a rest baseline.

    The Rafie records start with the bleed at t = 0, so a window of steady baseline MAP without fluid
    never occurs in them and a model trained on them alone extrapolates a fall from any steady state.
    With ``rest_baseline_min > 0`` each record is preceded by that many minutes of instrumented rest
    (no bleed, no fluid) simulated by ``models.physiology.patient.PhysiologyPatient`` with the subject's own
    parameters and fresh sensor noise (seeded by subject id and ``seed``).
    """
    out = []
    for r in records:
        y = np.asarray(r.map_mmhg, dtype=np.float64)
        u = np.asarray(r.infusion_ml_min, dtype=np.float64)
        mask = getattr(r, "artefact_mask", None)
        bleed = getattr(r, "hemorrhage_ml_min", None)
        h = np.zeros_like(u) if bleed is None else np.asarray(bleed, dtype=np.float64)
        n_rest = round(rest_baseline_min / 0.1)
        if n_rest > 0:
            from models.physiology.patient import PhysiologyPatient

            sensor_seed = (zlib.crc32(r.subject_id.encode()) + seed) % 2**31
            patient = PhysiologyPatient(r.params, seed=sensor_seed, noise=True)
            rest = [patient.map_mmhg] + [patient.step(0.0, 0.0) for _ in range(n_rest - 1)]
            y = np.concatenate((rest, y))
            u = np.concatenate((np.zeros(n_rest), u))
            h = np.concatenate((np.zeros(n_rest), h))
            base = np.zeros(r.map_mmhg.size, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
            mask = np.concatenate((np.zeros(n_rest, dtype=bool), base))
        out.append(Series(r.subject_id, y, u, mask, h))
    return out
