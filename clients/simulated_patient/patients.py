"""Building the simulated patients: VPG draws and cohort-generator subjects with a hemorrhage scenario.

Both kinds come from ``models.simulation.patients.make_scenario_patient`` (the closed-loop area's
factory), so the patients here bleed exactly as in the offline closed-loop reports:

* ``vpg``: one BNSSM weight draw per patient (``models.ssm.bnssm.VirtualPatientGenerator``), screened for plausibility
  (``models.simulation.virtual_population``), the bleed given as its hemorrhage input; the shipped BNSSM checkpoint is loaded once for all patients.
* ``cohort``: one cohort-generator subject (``models.physiology.patient.PhysiologyPatient``) per patient, bled in
  ml/min at rates calibrated to the scenario's MAP falls; dynamics the models never saw.
* ``mixed``: even-numbered patients VPG, odd-numbered cohort.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from models.simulation.patients import ScenarioPatient, make_scenario_patient
from models.simulation.scenarios import get_scenario

PATIENT_KINDS = ("vpg", "cohort", "mixed")
DEFAULT_VPG_WEIGHT_KG = 40.0  # the VPG has no body weight; a typical sheep of the training study


@dataclass
class SimulatedPatient:
    label: str
    kind: str
    scenario: str
    seed: int
    weight_kg: float
    patient: ScenarioPatient

    def describe(self) -> dict[str, Any]:
        return {"label": self.label, "scenario": self.scenario, **self.patient.describe()}


def patient_kind(kind: str, index: int) -> str:
    if kind == "mixed":
        return "vpg" if index % 2 == 0 else "cohort"
    if kind not in ("vpg", "cohort"):
        raise ValueError(f"unknown patient kind {kind!r}; use one of {', '.join(PATIENT_KINDS)}")
    return kind


def make_patients(
    n: int, *, kind: str = "mixed", scenarios: Sequence[str] = ("1",), seed: int = 0
) -> list[SimulatedPatient]:
    """``n`` patients; patient i uses ``scenarios[i % len(scenarios)]`` and seed ``seed + i``."""
    if n < 1:
        raise ValueError(f"need at least one patient, got {n}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if not scenarios:
        raise ValueError("need at least one scenario")
    for name in scenarios:
        try:
            get_scenario(name)
        except KeyError as exc:
            raise ValueError(str(exc.args[0] if exc.args else exc)) from None
    kinds = [patient_kind(kind, i) for i in range(n)]
    bnssm = None
    if "vpg" in kinds:
        from models.ssm.checkpoints import load_bnssm

        bnssm, _ = load_bnssm()
    patients = []
    for i, kind_i in enumerate(kinds):
        scenario = scenarios[i % len(scenarios)]
        patient = make_scenario_patient(scenario, kind_i, seed=seed + i, bnssm=bnssm)
        weight = float(getattr(patient, "weight_kg", DEFAULT_VPG_WEIGHT_KG))
        patients.append(
            SimulatedPatient(f"sim-{i:04d}-{kind_i}-s{scenario}", kind_i, scenario, seed + i, weight, patient)
        )
    return patients


def provenance(kind: str, seed: int) -> dict[str, Any]:
    """Which generator and weights produced the patients (every report must say so)."""
    from models.physiology.cohort import GENERATOR_VERSION

    out: dict[str, Any] = {"patient_kind": kind, "seed": seed, "cohort_generator_version": GENERATOR_VERSION}
    if kind in ("vpg", "mixed"):
        from models.ssm.checkpoints import load_bnssm

        _, card = load_bnssm()
        out["bnssm_version"] = card.version
        out["bnssm_training_cohort"] = card.cohort
    return out
