"""PNG figures like the paper's Figs. 4-7 for ``python -m models evaluate --figures DIR``.

Fig. 4: UVAE-SSM on the held-out animals (with the lumped model); Fig. 5: UVAE-SSM on the human
sessions; Fig. 6 / 7: the VPG (ensemble of 50 virtual patients) on the same subjects. Each figure is
drawn twice: ``*_ahead.png`` for protocol A (20-step-ahead from re-encoded windows, the tables) and
``*_free.png`` for protocol B (free 180-min rollout). Every figure names its cohort (generator
version, seed) in the title.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

DT_MIN = 0.1


def _panel(ax: Any, entry: dict[str, Any], key: str, label: str, lumped: bool, ensemble: bool) -> None:
    record = entry["record"]
    t = np.asarray(record.time_min)
    measured = np.asarray(record.map_mmhg, dtype=np.float64).copy()
    if record.artefact_mask is not None:  # artefacts are not scored; drawn as gaps
        measured[np.asarray(record.artefact_mask, dtype=bool)] = np.nan
    ax.plot(t, measured, color="0.45", lw=0.6, label="measured MAP (artefacts blanked)")
    pred = entry[key]
    tp = t[pred.index]
    if ensemble and key == "vpg_free":
        for trajectory in entry["vpg_free_all"]:
            ax.plot(tp, trajectory, color="tab:green", lw=0.3, alpha=0.15)
    colour = "tab:green" if key.startswith("vpg") else "tab:blue"
    ax.fill_between(
        tp,
        pred.mean - 2 * pred.sigma,
        pred.mean + 2 * pred.sigma,
        color=colour,
        alpha=0.25,
        lw=0,
        label="+-2 sigma",
    )
    ax.plot(tp, pred.mean, color=colour, lw=1.0, ls="--" if ensemble else "-", label=label)
    if lumped and "lumped" in entry:
        ax.plot(t, entry["lumped"], color="tab:red", lw=0.9, label="lumped model")
    ax.set_ylim(20, 160)
    ax.grid(alpha=0.3)


def _figure(
    curves: dict[str, dict[str, Any]],
    key: str,
    label: str,
    title: str,
    path: Path,
    lumped: bool,
    ensemble: bool,
) -> Path:
    names = list(curves)
    cols = 2 if len(names) <= 2 else 3
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.2 * rows), squeeze=False, sharex=True)
    for ax, name in zip(axes.flat, names, strict=False):
        _panel(ax, curves[name], key, label, lumped, ensemble)
        ax.set_title(f"{name} ({curves[name]['record'].subject_id})", fontsize=9)
        ax.set_ylabel("MAP (mmHg)")
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (min)")
    axes.flat[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(
    curves: dict[str, dict[str, dict[str, Any]]], directory: Path, cohort: dict[str, Any]
) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    specs = [
        ("fig4_uvae_ssm_animal", "animal", "uvae", "UVAE-SSM", True, False),
        ("fig5_uvae_ssm_human", "human", "uvae", "UVAE-SSM", False, False),
        ("fig6_vpg_animal", "animal", "vpg", "VPG ensemble mean (50 patients)", False, True),
        ("fig7_vpg_human", "human", "vpg", "VPG ensemble mean (50 patients)", False, True),
    ]
    for stem, group, model, label, lumped, ensemble in specs:
        if group not in curves or not curves[group]:
            continue
        c = cohort[group]
        source = f"synthetic cohort {c['name']} ({c['generator_version']}, seed {c['seed']})"
        for protocol, what in (
            ("ahead", "20-step-ahead (2 min) from re-encoded measured windows"),
            ("free", "free rollout from the first window"),
        ):
            title = f"{label}: {what}\n{source}"
            written.append(
                _figure(
                    curves[group],
                    f"{model}_{protocol}",
                    label,
                    title,
                    directory / f"{stem}_{protocol}.png",
                    lumped,
                    ensemble,
                )
            )
    return written
