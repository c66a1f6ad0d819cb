"""Synthetic physiology: the sheep hemorrhage cohort (Rafie 2004) and the human cohort (Drobin & Hahn 1999).

Neither study's data are public, so the project generates its own cohorts from a physiologically

The physiology of one subject is ``models.physiology.patient``, its parameters are drawn by
``models.physiology.params``, the protocols and titration policies live in ``models.physiology.protocols``;
this module assembles the two cohorts with their fixed splits.

Everything is deterministic by seed: one ``numpy.random.SeedSequence`` per cohort, spawned per subject
into independent streams for parameters, policy and sensor, so switching noise off keeps the animals.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from models.physiology.params import draw_subject_params
from models.physiology.patient import DT_MIN, PhysiologyPatient
from models.physiology.protocols import (
    HUMAN_CONDITIONS,
    ClinicianPolicy,
    FixedSchedule,
    human_infusion_ml_min,
    prepare_human_session,
    rafie_hemorrhage_ml_min,
    run_session,
)

GENERATOR_VERSION = "cohort-2.0.0"
DEFAULT_SEED = 2004
DURATION_MIN = 180.0
N_SAMPLES = round(DURATION_MIN / DT_MIN) + 1  # 1801 samples, t = 0 .. 180 min

N_SHEEP = 16
N_SHEEP_HELD_OUT = 2
N_HUMANS = 10
N_HUMAN_EVALUATION = 6


@dataclass
class SubjectRecord:
    """One recorded session, sampled every ``DT_MIN``; rates apply over ``[t_k, t_k+1)``."""

    subject_id: str
    species: str
    condition: str
    weight_kg: float
    time_min: np.ndarray
    map_mmhg: np.ndarray
    infusion_ml_min: np.ndarray
    hemorrhage_ml_min: np.ndarray
    map_true_mmhg: np.ndarray
    blood_volume_ml: np.ndarray
    params: dict[str, float] = field(default_factory=dict)
    artefact_mask: np.ndarray | None = (
        None  # True where map_mmhg is an injected artefact (scoring excludes it)
    )


@dataclass
class Cohort:
    """A generated cohort with its provenance (seed, generator version) and its fixed split."""

    name: str
    seed: int
    version: str
    subjects: list[SubjectRecord]
    split: dict[str, list[str]]

    def subject(self, subject_id: str) -> SubjectRecord:
        for record in self.subjects:
            if record.subject_id == subject_id:
                return record
        known = ", ".join(r.subject_id for r in self.subjects)
        raise KeyError(f"no subject {subject_id!r} in cohort {self.name!r}; known subjects: {known}")

    def in_split(self, name: str) -> list[SubjectRecord]:
        if name not in self.split:
            raise KeyError(f"no split {name!r} in cohort {self.name!r}; splits: {', '.join(self.split)}")
        return [self.subject(subject_id) for subject_id in self.split[name]]

    def provenance(self) -> dict[str, str | int]:
        return {"cohort": self.name, "seed": self.seed, "generator_version": self.version}


def _subject_streams(seed: int, n: int, salt: int) -> list[list[np.random.SeedSequence]]:
    """Per-subject independent streams [params, policy, sensor] derived from the cohort seed."""
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    root = np.random.SeedSequence([seed, salt])
    return [child.spawn(3) for child in root.spawn(n + 1)]


def _sensor_seed(sequence: np.random.SeedSequence) -> int:
    return int(sequence.generate_state(1, dtype=np.uint32)[0])


def make_sheep_cohort(seed: int = DEFAULT_SEED, *, noise: bool = True, artefacts: bool = True) -> Cohort:
    """16 sheep under the Rafie protocol with clinician-like titration; 14 train / 2 held out (by seed).

    Generated once per (seed, noise, artefacts) and process; every call returns an independent copy.
    """
    return copy.deepcopy(_sheep_cohort(seed, noise, artefacts))


@functools.lru_cache(maxsize=8)
def _sheep_cohort(seed: int, noise: bool, artefacts: bool) -> Cohort:
    streams = _subject_streams(seed, N_SHEEP, salt=1)
    split_rng = np.random.default_rng(streams[-1][0])
    targets = split_rng.permutation([65.0, 90.0] * (N_SHEEP // 2))
    time_min = np.round(np.arange(N_SAMPLES) * DT_MIN, 10)
    subjects = []
    for i in range(N_SHEEP):
        params_ss, policy_ss, sensor_ss = streams[i]
        params = draw_subject_params(np.random.default_rng(params_ss), "sheep")
        policy = ClinicianPolicy(np.random.default_rng(policy_ss), float(targets[i]))
        params["policy_target_mmhg"] = policy.target_mmhg
        params["policy_switch_min"] = policy.switch_min if math.isfinite(policy.switch_min) else -1.0
        patient = PhysiologyPatient(params, seed=_sensor_seed(sensor_ss), noise=noise, artefacts=artefacts)
        data = run_session(patient, rafie_hemorrhage_ml_min(time_min, params["weight_kg"]), policy)
        subjects.append(
            SubjectRecord(f"sheep-{i + 1:02d}", "sheep", "rafie", params["weight_kg"], params=params, **data)
        )
    ids = [s.subject_id for s in subjects]
    held_out = sorted(split_rng.choice(ids, size=N_SHEEP_HELD_OUT, replace=False).tolist())
    split = {"train": [i for i in ids if i not in held_out], "held_out": held_out}
    return Cohort("sheep-rafie", seed, GENERATOR_VERSION, subjects, split)


def make_human_cohort(seed: int = DEFAULT_SEED, *, noise: bool = True, artefacts: bool = True) -> Cohort:
    """10 volunteers x 3 conditions; 25 ml/kg LR over 30 min from t = 0, followed to 180 min.

    Six evaluation sessions (two per condition, six different volunteers) are chosen by seed and are
    never used for training; the other 24 are kept as "other".  Cached like ``make_sheep_cohort``.
    """
    return copy.deepcopy(_human_cohort(seed, noise, artefacts))


@functools.lru_cache(maxsize=8)
def _human_cohort(seed: int, noise: bool, artefacts: bool) -> Cohort:
    streams = _subject_streams(seed, N_HUMANS, salt=2)
    time_min = np.round(np.arange(N_SAMPLES) * DT_MIN, 10)
    no_bleeding = np.zeros(N_SAMPLES)
    subjects = []
    for i in range(N_HUMANS):
        params_ss, _, sensor_ss = streams[i]
        params = draw_subject_params(np.random.default_rng(params_ss), "human")
        sensor_seeds = [_sensor_seed(s) for s in sensor_ss.spawn(len(HUMAN_CONDITIONS))]
        infusion = human_infusion_ml_min(time_min, params["weight_kg"])
        for (condition, (suffix, withdrawn_ml)), sensor_seed in zip(
            HUMAN_CONDITIONS.items(), sensor_seeds, strict=True
        ):
            patient = PhysiologyPatient(params, seed=sensor_seed, noise=noise, artefacts=artefacts)
            prepare_human_session(patient, withdrawn_ml)
            data = run_session(patient, no_bleeding, FixedSchedule(infusion))
            session_params = {**params, "withdrawn_ml": withdrawn_ml}
            subjects.append(
                SubjectRecord(
                    f"human-{i + 1:02d}-{suffix}",
                    "human",
                    condition,
                    params["weight_kg"],
                    params=session_params,
                    **data,
                )
            )
    split_rng = np.random.default_rng(streams[-1][0])
    volunteers = split_rng.permutation(N_HUMANS)[:N_HUMAN_EVALUATION]
    suffixes = [suffix for suffix, _ in HUMAN_CONDITIONS.values()]
    evaluation = [f"human-{v + 1:02d}-{suffixes[j % len(suffixes)]}" for j, v in enumerate(volunteers)]
    ids = [s.subject_id for s in subjects]
    split = {"evaluation": evaluation, "other": [i for i in ids if i not in evaluation]}
    return Cohort("human-drobin-hahn", seed, GENERATOR_VERSION, subjects, split)


def report_names(cohort: Cohort) -> dict[str, str]:
    """Paper names of the evaluated subjects: held-out sheep / human evaluation sessions -> "Subject1".. ."""
    key = "held_out" if "held_out" in cohort.split else "evaluation"
    return {f"Subject{j + 1}": subject_id for j, subject_id in enumerate(cohort.split[key])}
