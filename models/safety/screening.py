"""Score the signal-quality monitor against the synthetic cohorts' injected artefacts.

The cohort generator marks every sample it corrupted (``SubjectRecord.artefact_mask``: flush-like
highs and sampling/damping lows). Feeding each record through ``SignalQualityMonitor`` gives the
share of artefact samples held out of the model and the share of clean samples held out needlessly.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

from models.safety.checks import Reading
from models.safety.config import QualityConfig
from models.safety.quality import SignalQualityMonitor


@dataclass
class ScreeningRow:
    cohort: str
    subjects: int
    artefact_samples: int
    artefact_held_out: int
    clean_samples: int
    clean_held_out: int
    held_out_codes: dict[str, int] = field(default_factory=dict)  # codes on clean samples held out

    @property
    def sensitivity_pct(self) -> float:
        return 100.0 * self.artefact_held_out / self.artefact_samples if self.artefact_samples else 100.0

    @property
    def false_hold_pct(self) -> float:
        return 100.0 * self.clean_held_out / self.clean_samples if self.clean_samples else 0.0

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["sensitivity_pct"] = round(self.sensitivity_pct, 2)
        out["false_hold_pct"] = round(self.false_hold_pct, 4)
        return out


def screen_cohorts(
    seed: int, cfg: QualityConfig | None = None, species: tuple[str, ...] = ("sheep", "human")
) -> dict[str, Any]:
    from models.physiology.cohort import GENERATOR_VERSION, make_human_cohort, make_sheep_cohort

    cfg = cfg or QualityConfig(sample_interval_s=6.0)
    makers = {"sheep": make_sheep_cohort, "human": make_human_cohort}
    rows = []
    for cohort in (makers[name](seed) for name in species):
        row = ScreeningRow(cohort.name, len(cohort.subjects), 0, 0, 0, 0)
        codes: Counter[str] = Counter()
        for subject in cohort.subjects:
            if subject.artefact_mask is None:
                continue
            monitor = SignalQualityMonitor(cfg)
            for k, (t_min, value) in enumerate(zip(subject.time_min, subject.map_mmhg, strict=True)):
                rate = float(subject.infusion_ml_min[k - 1]) if k else 0.0
                t_s = float(t_min) * 60.0
                verdict = monitor.observe(Reading(k, t_s, float(value), rate), now_s=t_s)
                if subject.artefact_mask[k]:
                    row.artefact_samples += 1
                    row.artefact_held_out += not verdict.usable
                else:
                    row.clean_samples += 1
                    if not verdict.usable:
                        row.clean_held_out += 1
                        codes.update(verdict.codes())
        row.held_out_codes = dict(codes)
        rows.append(row)
    return {"generator_version": GENERATOR_VERSION, "seed": seed, "cohorts": [r.to_dict() for r in rows]}
