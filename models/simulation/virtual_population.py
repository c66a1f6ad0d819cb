"""A plausible virtual population: BNSSM weight draws screened against physiological acceptance criteria.

Single posterior draws of the shipped BNSSM are not all physiological over hours (docs/models.md, "Why
the misses"): some drift by tens of mmHg at rest, others collapse towards 0 mmHg with no bleed at all.
PHYSIOLOGY.md asks for a generator whose virtual patient "at rest is stable". The field's way to get a
population that meets such constraints from a parameter distribution is acceptance sampling against
plausibility criteria (the "plausible patients" of quantitative systems pharmacology, Allen, Rieger &
Musante, CPT Pharmacometrics Syst Pharmacol 2016). Every report that uses screened patients records the
criteria and the acceptance rate (``VirtualPopulationScreen.describe``), so the filter is never hidden.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from models.ssm.bnssm import VirtualPatient, VirtualPatientGenerator

# The scenario patients start from a steady baseline in VPG_BASELINE_RANGE_MMHG (88-98 mmHg).
SCREEN_BASELINE_MMHG = 93.0


@dataclass(frozen=True)
class PlausibilityCriteria:
    """What a virtual patient must do to join the population (all from a steady baseline window)."""

    rest_minutes: float = 180.0  # the scenarios' length
    rest_band_mmhg: float = 10.0  # no fluid, no bleed: MAP stays within baseline +- this
    responsive_rate_ml_min: float = 25.0  # a moderate bolus rate ...
    responsive_minutes: float = 30.0  # ... given this long ...
    responsive_rise_mmhg: float = 2.0  # ... raises MAP by at least this much over the rest course
    map_bounds_mmhg: tuple[float, float] = (20.0, 200.0)  # under that rate, MAP never leaves these
    max_draws: int = 200  # candidates tried per seed before giving up (an error, never a silent fallback)


@dataclass(frozen=True)
class ScreenResult:
    accepted: bool
    reason: str  # "accepted" or the first criterion that failed, with its number
    criterion: str  # "accepted", or which check failed: "rest excursion" | "fluid rise" | "MAP left"
    rest_excursion_mmhg: float
    fluid_rise_mmhg: float


def _course(
    patient: VirtualPatient, baseline: float, rate: float, steps: int, band: float | None = None
) -> np.ndarray:
    """MAP over ``steps`` readings from a steady baseline; with ``band``, stops at the first reading that
    leaves baseline +- band (most raw draws do within the first hour: that keeps screening cheap)."""
    trial = copy.deepcopy(patient)
    trial.reset(np.full(trial.window, baseline), np.zeros(trial.window))
    out = np.empty(steps)
    for i in range(steps):
        out[i] = trial.step(rate, 0.0)
        if band is not None and not abs(out[i] - baseline) <= band:
            return out[: i + 1]
    return out


def screen_patient(
    patient: VirtualPatient, criteria: PlausibilityCriteria, baseline_mmhg: float = SCREEN_BASELINE_MMHG
) -> ScreenResult:
    """Run the rest course, then (if it passed) the fluid course, and judge them; the patient is not changed."""
    dt_min = 0.1
    steps = round(criteria.rest_minutes / dt_min)
    rest = _course(patient, baseline_mmhg, 0.0, steps, band=criteria.rest_band_mmhg)
    excursion = float(np.max(np.abs(rest - baseline_mmhg))) if np.all(np.isfinite(rest)) else float("inf")
    if rest.size < steps or not excursion <= criteria.rest_band_mmhg:
        return ScreenResult(
            False,
            f"rest excursion {excursion:.1f} mmHg > {criteria.rest_band_mmhg} after {rest.size * dt_min:.1f} min",
            "rest excursion",
            excursion,
            float("nan"),
        )
    fluid = _course(patient, baseline_mmhg, criteria.responsive_rate_ml_min, steps)
    k = round(criteria.responsive_minutes / dt_min) - 1
    rise = float(fluid[k] - rest[k])
    low, high = criteria.map_bounds_mmhg
    if not rise >= criteria.responsive_rise_mmhg:
        return ScreenResult(
            False,
            f"fluid rise {rise:.1f} mmHg < {criteria.responsive_rise_mmhg} after "
            f"{criteria.responsive_minutes:g} min at {criteria.responsive_rate_ml_min:g} ml/min",
            "fluid rise",
            excursion,
            rise,
        )
    if not (np.all(np.isfinite(fluid)) and fluid.min() >= low and fluid.max() <= high):
        return ScreenResult(
            False, f"MAP left [{low:g}, {high:g}] mmHg under fluid", "MAP left", excursion, rise
        )
    return ScreenResult(True, "accepted", "accepted", excursion, rise)


@dataclass(frozen=True)
class ScreenedDraw:
    patient: VirtualPatient
    seed: int
    candidate_index: int  # which candidate of the seed's stream was accepted (0 = the raw draw)
    rejected: tuple[str, ...]  # why each earlier candidate was refused


class VirtualPopulationScreen:
    """Deterministic acceptance sampling: seed s tries candidates 0, 1, ... of ``draw(max_draws, seed=s)``."""

    def __init__(
        self, generator: VirtualPatientGenerator, criteria: PlausibilityCriteria | None = None
    ) -> None:
        self.generator = generator
        self.criteria = criteria or PlausibilityCriteria()

    def draw(self, seed: int) -> ScreenedDraw:
        candidates = self.generator.draw(self.criteria.max_draws, seed=seed)
        rejected: list[str] = []
        for index, candidate in enumerate(candidates):
            result = screen_patient(candidate, self.criteria)
            if result.accepted:
                return ScreenedDraw(candidate, seed, index, tuple(rejected))
            rejected.append(result.reason)
        raise RuntimeError(
            f"no plausible virtual patient in {self.criteria.max_draws} draws of seed {seed}; "
            f"last refusal: {rejected[-1]}"
        )

    def acceptance(self, n_candidates: int, seed: int = 0) -> dict[str, Any]:
        """Acceptance rate and refusal reasons over ``n_candidates`` raw draws (for reports and the model card)."""
        results = [screen_patient(p, self.criteria) for p in self.generator.draw(n_candidates, seed=seed)]
        reasons: dict[str, int] = {}
        for r in results:
            if not r.accepted:
                reasons[r.criterion] = reasons.get(r.criterion, 0) + 1
        return {
            "candidates": n_candidates,
            "accepted": sum(r.accepted for r in results),
            "acceptance_pct": round(100.0 * sum(r.accepted for r in results) / n_candidates, 1),
            "refusals": reasons,
            "criteria": self.describe_criteria(),
        }

    def describe_criteria(self) -> dict[str, Any]:
        return {"baseline_mmhg": SCREEN_BASELINE_MMHG, **asdict(self.criteria)}
