"""The population lumped model: one shared parameter set fitted on the training sheep, applied to
held-out subjects with only the infusion known (hemorrhage unmeasured), scored like the UVAE-SSM; and
``lumped_report``, the ``python -m models lumped evaluate`` payload (in-sample best case + population).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from models.physiology.cohort import Cohort, SubjectRecord, report_names
from models.physiology.lumped import LOWER, PARAM_NAMES, UPPER, LumpedParams, evaluate_cohort, simulate_lumped
from models.physiology.lumped_kalman import (
    FilterNoise,
    estimate_map0,
    fit_filter_noise,
    predict_ahead,
    predict_free,
    score_prediction,
    valid_readings,
)
from models.physiology.noise_floor import noise_floor_scores
from models.physiology.patient import DT_MIN

SHARED_NAMES = PARAM_NAMES[:-1]  # every parameter but map0_mmhg


@dataclass(frozen=True)
class PopulationFit:
    """Shared lumped parameters (``params.map0_mmhg`` is unused: each record has its own)."""

    params: LumpedParams
    success: bool
    cost: float
    n_records: int
    n_samples_used: int
    map0_mmhg: dict[str, float]  # per training record, from its first readings


def fit_population(records: list[SubjectRecord], *, dt_min: float = DT_MIN) -> PopulationFit:
    """Fit one set of the six shared lumped parameters jointly on ``records`` (the training sheep).

    Each record keeps its own baseline ``map0`` = median of its first ``MAP0_READINGS`` valid readings
    (fixed, not fitted: what a bedside model knows at the start of a record).  The training records'
    hemorrhage rates are known (they are part of the training data), so the fit is the open-loop
    simulation with both inputs, soft-L1 loss, artefacts excluded, two starting gains.
    """
    map0 = np.array([estimate_map0(r) for r in records])
    valid = [valid_readings(r) for r in records]
    free = np.arange(len(SHARED_NAMES))

    def residuals(theta: np.ndarray) -> np.ndarray:
        parts = []
        for record, m0, use in zip(records, map0, valid, strict=True):
            params = LumpedParams.from_vector(np.append(theta, m0))
            predicted = simulate_lumped(
                params, record.infusion_ml_min, record.hemorrhage_ml_min, record.weight_kg, dt_min
            )
            parts.append((predicted - record.map_mmhg)[use])
        return np.concatenate(parts)

    best = None
    for gain in (1.5, 0.5):
        start = np.clip(LumpedParams(gain_mmhg_per_ml_kg=gain).as_vector(), LOWER, UPPER)[free]
        result = least_squares(
            residuals,
            start,
            bounds=(LOWER[free], UPPER[free]),
            loss="soft_l1",
            f_scale=5.0,
            x_scale="jac",
            max_nfev=400,
        )
        if best is None or result.cost < best.cost:
            best = result
    assert best is not None
    return PopulationFit(
        LumpedParams.from_vector(np.append(best.x, float(np.mean(map0)))),
        bool(best.success),
        float(best.cost),
        len(records),
        int(sum(int(v.sum()) for v in valid)),
        {r.subject_id: round(float(m), 4) for r, m in zip(records, map0, strict=True)},
    )


@dataclass(frozen=True)
class PopulationModel:
    fit: PopulationFit
    noise: FilterNoise
    loglik: float
    training_subjects: tuple[str, ...]


_POPULATION_CACHE: dict[tuple[str, int, str, tuple[str, ...]], PopulationModel] = {}


def population_model(sheep: Cohort) -> PopulationModel:
    """Shared parameters and filter noise fitted on ``sheep.in_split("train")`` (cached per cohort)."""
    train = sheep.in_split("train")
    key = (sheep.name, sheep.seed, sheep.version, tuple(r.subject_id for r in train))
    if key not in _POPULATION_CACHE:
        fit = fit_population(train)
        noise, loglik = fit_filter_noise(fit.params, train)
        _POPULATION_CACHE[key] = PopulationModel(fit, noise, loglik, key[3])
    return _POPULATION_CACHE[key]


POPULATION_PROTOCOL = {
    "in_sample": (
        "'animal'/'human': the lumped model's best case. Each subject fitted on its own record with its "
        "hemorrhage known, then simulated open loop with the known infusion and hemorrhage; scored on the "
        "same record (in-sample), all non-artefact readings."
    ),
    "population_ahead": (
        "'population'.<group>.<subject>.'ahead': protocol A as the UVAE-SSM. One shared parameter set "
        "fitted on the 14 training sheep (per-record baseline = median of the first 10 valid readings); "
        "on a held-out subject only the measured MAP and the infusion are known: a Kalman filter on the "
        "linear lumped model (infusion channel, hemorrhage channel driven by an unmeasured net loss rate "
        "d modelled as a random walk, pressure lag, AR(1) slow variation, baseline) estimates the state "
        "from the readings up to k; the model then predicts reading k+20 (2 min) under the measured "
        "infusion with d held at its estimate. Targets k+20 = 40..1800, artefacts excluded from scoring "
        "and given no measurement update. Noise variances: maximum likelihood on the training sheep."
    ),
    "population_free": (
        "'population'.<group>.<subject>.'free': protocol B. The shared parameters open loop over the whole "
        "record from t = 0 under the measured infusion only (no hemorrhage, never corrected), baseline from "
        "the first 10 valid readings; scored on readings 21..1800 (as the UVAE-SSM free rollout)."
    ),
    "noise_floor": (
        "'noise_floor': the noiseless true MAP (map_true_mmhg) scored as a prediction of the measured MAP, "
        "all non-artefact readings ('all') and the protocol-A targets 40..1800 ('ahead_targets')."
    ),
}


def _rounded(scores: dict[str, float]) -> dict[str, float]:
    return {k: round(float(v), 3) for k, v in scores.items()}


def population_scores(model: PopulationModel, record: SubjectRecord) -> dict[str, dict[str, float]]:
    """Protocol A and B scores of the population model and the noise floor for one record."""
    params = model.fit.params
    targets, ahead = predict_ahead(params, model.noise, record)
    index, free = predict_free(params, record)
    return {
        "ahead": _rounded(score_prediction(record, targets, ahead)),
        "free": _rounded(score_prediction(record, index, free)),
        "noise_floor": _rounded(noise_floor_scores(record)),
        "noise_floor_ahead_targets": _rounded(noise_floor_scores(record, targets)),
    }


def lumped_population_report(
    sheep: Cohort, human: Cohort, subject: str | None = None, *, model: PopulationModel | None = None
) -> dict[str, Any]:
    """Population lumped model on the held-out sheep and the human evaluation sessions (report names).

    Returns ``{"animal": {name: {"ahead", "free", "noise_floor", "noise_floor_ahead_targets"}}, "human":
    {...}, "params": shared parameters, "filter_noise": ..., "training_subjects": [...], "protocol": ...}``;
    "ahead" (protocol A) is the figure comparable with the UVAE-SSM tables.
    """
    if model is None:
        model = population_model(sheep)
    out: dict[str, Any] = {}
    for group, cohort in (("animal", sheep), ("human", human)):
        names = report_names(cohort)
        out[group] = {
            name: {"subject_id": subject_id, **population_scores(model, cohort.subject(subject_id))}
            for name, subject_id in names.items()
            if subject is None or subject == name
        }
    shared = {k: round(v, 6) for k, v in asdict(model.fit.params).items() if k != "map0_mmhg"}
    out["params"] = shared
    out["filter_noise"] = {k: round(v, 6) for k, v in asdict(model.noise).items()}
    out["fit"] = {
        "success": model.fit.success,
        "n_records": model.fit.n_records,
        "n_samples_used": model.fit.n_samples_used,
        "training_map0_mmhg": model.fit.map0_mmhg,
        "filter_loglik": round(model.loglik, 2),
    }
    out["training_subjects"] = list(model.training_subjects)
    out["protocol"] = {
        k: POPULATION_PROTOCOL[k] for k in ("population_ahead", "population_free", "noise_floor")
    }
    return out


def lumped_report(
    sheep: Cohort,
    human: Cohort,
    subject: str | None = None,
    *,
    population: bool = True,
    model: PopulationModel | None = None,
) -> dict[str, Any]:
    """The ``lumped evaluate`` payload.

    ``animal`` / ``human``: the in-sample best case (each subject fitted on its own record with its
    hemorrhage known); ``population``: the shared-parameter model scored like the UVAE-SSM
    (``lumped_population_report``); ``noise_floor``: the noiseless MAP scored against the measured one;
    ``protocol``: what each section is; ``cohort``: provenance.
    """
    animal_names = report_names(sheep)
    human_names = report_names(human)
    animal = evaluate_cohort(sheep, subject) if subject is None or subject in animal_names else {}
    humans = evaluate_cohort(human, subject) if subject is None or subject in human_names else {}
    floors = {
        group: {name: _rounded(noise_floor_scores(cohort.subject(names[name]))) for name in scores}
        for group, cohort, names, scores in (
            ("animal", sheep, animal_names, animal),
            ("human", human, human_names, humans),
        )
    }
    report: dict[str, Any] = {
        "animal": {k: _rounded(s) for k, s in animal.items()},
        "human": {k: _rounded(s) for k, s in humans.items()},
        "in_sample": {
            "animal": {k: _rounded(s) for k, s in animal.items()},
            "human": {k: _rounded(s) for k, s in humans.items()},
        },
        "noise_floor": floors,
        "protocol": {"animal": POPULATION_PROTOCOL["in_sample"], "human": POPULATION_PROTOCOL["in_sample"]},
        "cohort": {
            "generator_version": sheep.version,
            "seed": sheep.seed,
            "animal_subjects": ",".join(animal_names[k] for k in animal),
            "human_subjects": ",".join(human_names[k] for k in humans),
        },
    }
    report["protocol"]["in_sample"] = POPULATION_PROTOCOL["in_sample"]
    if population:
        report["population"] = lumped_population_report(sheep, human, subject, model=model)
        report["protocol"].update(report["population"]["protocol"])
    return report
