"""Calibration of the synthetic physiology against published facts (``python -m models cohort validate``).

Each fact is measured on the noiseless physiology of the cohort's own subjects (same seed, so the same
animals and volunteers as the generated data) under a fixed experiment, and compared with the
published range.  The cohort value is the mean over subjects, as the papers report group means.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from models.physiology.cohort import (
    DEFAULT_SEED,
    N_SAMPLES,
    Cohort,
    SubjectRecord,
    make_human_cohort,
    make_sheep_cohort,
)
from models.physiology.patient import DT_MIN, PhysiologyPatient
from models.physiology.protocols import (
    RAFIE_BLEEDS,
    ReferenceTitration,
    prepare_human_session,
    rafie_hemorrhage_ml_min,
    run_session,
)

MAP_FALL_MMHG = 30.0
REFILL_FOLLOW_UP_MIN = (60.0, 180.0)


@dataclass(frozen=True)
class Fact:
    fact: str
    value: float
    low: float
    high: float
    within: bool
    source: str

    def as_dict(self) -> dict[str, str | float | bool]:
        return asdict(self)


def _fact(name: str, value: float, low: float, high: float, source: str) -> Fact:
    return Fact(
        name, round(float(value), 4), round(low, 4), round(high, 4), bool(low <= value <= high), source
    )


def _noiseless_patient(record: SubjectRecord) -> PhysiologyPatient:
    return PhysiologyPatient(record.params, seed=0, noise=False, artefacts=False)


def _no_infusion(step: int, time_min: float, map_mmhg: float) -> float:
    return 0.0


def first_bleed_only(weight_kg: float, n_samples: int) -> np.ndarray:
    """Rafie's first hemorrhage (25 ml/kg over 0-15 min) and nothing else."""
    start, end, ml_kg = RAFIE_BLEEDS[0]
    time_min = np.arange(n_samples) * DT_MIN
    inside = (time_min >= start - 1e-9) & (time_min < end - 1e-9)
    return np.where(inside, ml_kg * weight_kg / (end - start), 0.0)


def loss_fraction_at_fall(record: SubjectRecord) -> float:
    """Removed blood as a fraction of blood volume when the noiseless MAP first falls 30 mmHg."""
    hemorrhage = first_bleed_only(record.weight_kg, round(30.0 / DT_MIN) + 1)
    data = run_session(_noiseless_patient(record), hemorrhage, _no_infusion)
    baseline = data["map_true_mmhg"][0]
    fallen = np.flatnonzero(data["map_true_mmhg"] <= baseline - MAP_FALL_MMHG)
    if fallen.size == 0:
        return float("nan")
    removed_ml = float(np.sum(hemorrhage[: fallen[0]]) * DT_MIN)
    return removed_ml / record.params["blood_volume_ml"]


def nadir_after_first_bleed(record: SubjectRecord) -> float:
    """Lowest noiseless MAP in 0-30 min (Rafie: 25 ml/kg over 15 min, no fluid before 30 min)."""
    hemorrhage = first_bleed_only(record.weight_kg, round(30.0 / DT_MIN) + 1)
    return float(run_session(_noiseless_patient(record), hemorrhage, _no_infusion)["map_true_mmhg"].min())


def refill_fractions(record: SubjectRecord) -> tuple[float, ...]:
    """Fraction of the lost volume back in the circulation 1 h and 3 h after the end of the first bleed."""
    end_of_bleed = RAFIE_BLEEDS[0][1]
    n = round((end_of_bleed + max(REFILL_FOLLOW_UP_MIN)) / DT_MIN) + 1
    hemorrhage = first_bleed_only(record.weight_kg, n)
    data = run_session(_noiseless_patient(record), hemorrhage, _no_infusion)
    lost_ml = float(np.sum(hemorrhage) * DT_MIN)
    fractions = []
    for after in REFILL_FOLLOW_UP_MIN:
        k = round((end_of_bleed + after) / DT_MIN)
        deficit_ml = record.params["blood_volume_ml"] - data["blood_volume_ml"][k]
        fractions.append(1.0 - deficit_ml / lost_ml)
    return tuple(fractions)


def lr_to_hold(record: SubjectRecord, target_mmhg: float) -> float:
    """LR (ml/kg) the reference PI titration gives from 30 to 180 min to hold ``target_mmhg`` (Rafie)."""
    time_min = np.arange(N_SAMPLES) * DT_MIN
    hemorrhage = rafie_hemorrhage_ml_min(time_min, record.weight_kg)
    data = run_session(
        _noiseless_patient(record), hemorrhage, ReferenceTitration(target_mmhg), observe_true_map=True
    )
    return float(np.sum(data["infusion_ml_min"][:-1]) * DT_MIN / record.weight_kg)


def human_pressure_drop(cohort: Cohort, volunteer: str) -> float:
    """Noiseless MAP before the infusion: normovolemic session minus the session after 900 ml withdrawal."""
    normo = cohort.subject(f"{volunteer}-normo")
    patient = _noiseless_patient(normo)
    prepare_human_session(patient, 900.0)
    return normo.params["map_baseline_mmhg"] - patient.map_true_mmhg


def elimination_clearance(record: SubjectRecord) -> float:
    """Effective elimination clearance (ml/min) of a human session: urine / integral of plasma dilution.

    The same quantity as Drobin & Hahn's clearance k_r in urine = k_r (v1 - V1) / V1, over 0-180 min.
    """
    patient = _noiseless_patient(record)
    prepare_human_session(patient, record.params["withdrawn_ml"])
    urine_ml = dilution_min = 0.0
    for rate in record.infusion_ml_min[:-1]:
        dilution_min += patient.plasma_dilution * DT_MIN
        patient.step(float(rate))
        urine_ml += patient.urine_ml_min * DT_MIN
    return urine_ml / dilution_min


def validate(seed: int = DEFAULT_SEED) -> list[Fact]:
    """Measure every calibration fact on the cohorts generated with ``seed`` (cached per process)."""
    return list(_validate(seed))


@functools.lru_cache(maxsize=4)
def _validate(seed: int) -> tuple[Fact, ...]:
    sheep = make_sheep_cohort(seed, noise=False, artefacts=False)
    human = make_human_cohort(seed, noise=False, artefacts=False)
    animals = sheep.subjects
    refills = np.array([refill_fractions(r) for r in animals])
    volunteers = sorted({s.subject_id.rsplit("-", 1)[0] for s in human.subjects})
    clearance = {
        condition: float(
            np.mean([elimination_clearance(s) for s in human.subjects if s.condition == condition])
        )
        for condition in ("normovolemic", "hypo450", "hypo900")
    }
    elimination_facts = [
        _fact(
            f"elimination clearance, ml/min (human, {condition})",
            clearance[condition],
            0.75 * published,
            1.25 * published,
            f"Drobin & Hahn 1999 Anesthesiology: {published:.0f} ml/min (range: +-25 %, a design choice)",
        )
        for condition, published in (("normovolemic", 133.0), ("hypo450", 100.0), ("hypo900", 34.0))
    ]
    return (
        _fact(
            "loss fraction at which MAP has fallen 30 mmHg (sheep)",
            float(np.mean([loss_fraction_at_fall(r) for r in animals])),
            0.22,
            0.32,
            "Scully et al. 2016 Physiol Rep: 30 mmHg fall after ~27 % of blood volume removed",
        ),
        _fact(
            "nadir MAP after the first bleed, mmHg (sheep, 25 ml/kg over 15 min)",
            float(np.mean([nadir_after_first_bleed(r) for r in animals])),
            35.0,
            55.0,
            "Rafie et al. 2004 Shock (severe hypotension before resuscitation); range from PHYSIOLOGY.md design check (~45 mmHg)",
        ),
        _fact(
            "LR volume to hold MAP 90 mmHg, ml/kg (Rafie protocol, reference titration)",
            float(np.mean([lr_to_hold(r, 90.0) for r in animals])),
            61.4 - 11.3,
            61.4 + 11.3,
            "Rafie et al. 2004 Shock: 61.4 +- 11.3 ml/kg",
        ),
        _fact(
            "LR volume to hold MAP 65 mmHg, ml/kg (Rafie protocol, reference titration)",
            float(np.mean([lr_to_hold(r, 65.0) for r in animals])),
            18.0 - 5.9,
            18.0 + 5.9,
            "Rafie et al. 2004 Shock: 18.0 +- 5.9 ml/kg",
        ),
        _fact(
            "spontaneous refill 1 h after a 25 ml/kg bleed, fraction of lost volume (sheep)",
            float(refills[:, 0].mean()),
            0.29,
            0.39,
            "sheep restitution study (PHYSIOLOGY.md): ~34 % by 1 h",
        ),
        _fact(
            "spontaneous refill 3 h after a 25 ml/kg bleed, fraction of lost volume (sheep)",
            float(refills[:, 1].mean()),
            0.36,
            0.46,
            "sheep restitution study (PHYSIOLOGY.md): ~41 % by 3 h",
        ),
        _fact(
            "MAP drop after 900 ml withdrawal, mmHg (human, before the infusion)",
            float(np.mean([human_pressure_drop(human, v) for v in volunteers])),
            3.0,
            15.0,
            "Drobin & Hahn 1999 Anesthesiology: hypovolemia lowered SBP and DBP by only ~10 mmHg",
        ),
        *elimination_facts,
    )
