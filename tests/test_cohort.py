"""Synthetic cohorts: determinism, split, protocol shape and physiological sanity."""

from __future__ import annotations

import numpy as np
import pytest

from models.physiology.cohort import (
    DEFAULT_SEED,
    GENERATOR_VERSION,
    N_SAMPLES,
    make_human_cohort,
    make_sheep_cohort,
    report_names,
)
from models.physiology.params import draw_subject_params
from models.physiology.patient import DT_MIN, PhysiologyPatient, static_map_mmhg


@pytest.fixture(scope="module")
def sheep():
    return make_sheep_cohort()


@pytest.fixture(scope="module")
def human():
    return make_human_cohort()


def test_same_seed_gives_identical_data(sheep) -> None:
    again = make_sheep_cohort(DEFAULT_SEED)
    for a, b in zip(sheep.subjects, again.subjects, strict=True):
        assert a.subject_id == b.subject_id
        np.testing.assert_array_equal(a.map_mmhg, b.map_mmhg)
        np.testing.assert_array_equal(a.infusion_ml_min, b.infusion_ml_min)
        assert a.params == b.params
    assert again.split == sheep.split


def test_different_seed_gives_different_animals(sheep) -> None:
    other = make_sheep_cohort(DEFAULT_SEED + 1)
    weights = [s.weight_kg for s in sheep.subjects]
    assert all(w != o.weight_kg for w, o in zip(weights, other.subjects, strict=True))
    assert not np.allclose(sheep.subjects[0].map_true_mmhg, other.subjects[0].map_true_mmhg)


def test_switching_noise_off_keeps_the_animals(sheep) -> None:
    quiet = make_sheep_cohort(DEFAULT_SEED, noise=False, artefacts=False)
    assert [s.params for s in quiet.subjects] == [s.params for s in sheep.subjects]
    record = quiet.subjects[0]
    np.testing.assert_array_equal(record.map_mmhg, record.map_true_mmhg)
    assert not record.artefact_mask.any()


def test_sheep_split_is_fixed_and_disjoint(sheep) -> None:
    train, held_out = sheep.split["train"], sheep.split["held_out"]
    assert len(train) == 14 and len(held_out) == 2
    assert not set(train) & set(held_out)
    assert set(train) | set(held_out) == {s.subject_id for s in sheep.subjects}
    assert list(report_names(sheep)) == ["Subject1", "Subject2"]
    assert [r.subject_id for r in sheep.in_split("held_out")] == held_out


def test_human_evaluation_covers_all_conditions_and_is_disjoint(human) -> None:
    evaluation, other = human.split["evaluation"], human.split["other"]
    assert len(evaluation) == 6 and len(other) == 24 and not set(evaluation) & set(other)
    assert {human.subject(s).condition for s in evaluation} == {"normovolemic", "hypo450", "hypo900"}
    assert len({s.rsplit("-", 1)[0] for s in evaluation}) == 6  # six different volunteers


def test_unknown_subject_has_a_clear_error(sheep) -> None:
    with pytest.raises(KeyError, match="no subject 'sheep-99'"):
        sheep.subject("sheep-99")


def test_records_follow_the_rafie_protocol(sheep) -> None:
    assert sheep.version == GENERATOR_VERSION
    for record in sheep.subjects:
        assert record.time_min.shape == (N_SAMPLES,) and record.time_min[-1] == pytest.approx(180.0)
        bled_ml_kg = np.sum(record.hemorrhage_ml_min[:-1]) * DT_MIN / record.weight_kg
        assert bled_ml_kg == pytest.approx(35.0, rel=1e-9)
        assert np.all(record.infusion_ml_min[record.time_min < 30.0 - 1e-9] == 0.0)
        assert record.infusion_ml_min.max() <= 100.0 and record.infusion_ml_min.min() >= 0.0
        assert np.ptp(record.infusion_ml_min[300:]) > 0  # the titration actually varies the rate


def test_map_stays_physiological_for_protocol_inputs(sheep, human) -> None:
    quiet = make_sheep_cohort(DEFAULT_SEED, artefacts=False)
    for record in [*sheep.subjects, *human.subjects, *quiet.subjects]:
        assert record.map_true_mmhg.min() >= 20.0 and record.map_true_mmhg.max() <= 200.0
    for record in quiet.subjects:
        assert record.map_mmhg.min() >= 20.0 and record.map_mmhg.max() <= 200.0


def test_hemorrhage_lowers_and_fluid_restores_map(sheep) -> None:
    for record in sheep.subjects:
        baseline = record.map_true_mmhg[0]
        assert record.map_true_mmhg[150:300].min() < baseline - 30.0
        assert record.map_true_mmhg[-1] > record.map_true_mmhg[150:300].min() + 10.0


def test_human_sessions_start_hypovolemic_and_infuse_25_ml_kg(human) -> None:
    for record in human.subjects:
        infused_ml_kg = np.sum(record.infusion_ml_min[:-1]) * DT_MIN / record.weight_kg
        assert infused_ml_kg == pytest.approx(25.0, rel=1e-9)
        deficit = 1.0 - record.blood_volume_ml[0] / record.params["blood_volume_ml"]
        withdrawn = record.params["withdrawn_ml"] / record.params["blood_volume_ml"]
        assert (deficit == 0.0) if withdrawn == 0 else (0.0 < deficit < withdrawn)


def test_artefacts_are_rare_and_flagged(sheep) -> None:
    masks = np.concatenate([s.artefact_mask for s in sheep.subjects])
    assert 0.0 < masks.mean() < 0.01
    record = next(s for s in sheep.subjects if s.artefact_mask.any())
    gap = np.abs(record.map_mmhg - record.map_true_mmhg)
    assert gap[record.artefact_mask].min() > gap[~record.artefact_mask].max() * 0.5


def test_patient_steps_match_zero_order_hold_kinetics() -> None:
    """With urine and MAP coupling off, a bleed's volume follows the exact two-state solution."""
    params = draw_subject_params(np.random.default_rng(3), "sheep")
    params.update(clearance_ml_min=0.0, map_distribution_coupling=0.0)
    patient = PhysiologyPatient(params, seed=1, noise=False)
    for _ in range(100):  # 10 min at 50 ml/min
        patient.step(0.0, 50.0)
    for _ in range(200):
        patient.step(0.0, 0.0)
    k, alpha, lost = params["k_h_per_min"], params["alpha_h"], 500.0
    # Analytic: r = -lost/(1+alpha) after the bleed; V relaxes to r with rate k.
    t = np.arange(0, 10.0, 1e-3)
    v_end_bleed = np.trapezoid(-50.0 * (np.exp(-k * (10.0 - t)) * alpha / (1 + alpha) + 1 / (1 + alpha)), t)
    r = -lost / (1 + alpha)
    expected = r + (v_end_bleed - r) * np.exp(-k * 20.0)
    assert patient.blood_volume_ml - params["blood_volume_ml"] == pytest.approx(expected, rel=1e-4)


def test_patient_rejects_bad_inputs() -> None:
    params = draw_subject_params(np.random.default_rng(0), "human")
    with pytest.raises(ValueError):
        PhysiologyPatient(params, seed=-1)
    patient = PhysiologyPatient(params, seed=0)
    with pytest.raises(ValueError):
        patient.step(-1.0)
    with pytest.raises(ValueError):
        draw_subject_params(np.random.default_rng(0), "dog")


def test_static_curve_is_monotone_in_volume() -> None:
    params = draw_subject_params(np.random.default_rng(5), "sheep")
    volumes = np.linspace(0.5, 1.2, 50)
    pressures = [static_map_mmhg(b, params) for b in volumes]
    assert np.all(np.diff(pressures) > 0)
    assert static_map_mmhg(1.0, params) == pytest.approx(params["map_baseline_mmhg"])


def test_revised_observation_model_white_noise_and_slow_variation_in_true_state() -> None:
    """cohort-2: the 6-s reading's error is small white noise; the slow AR(1) variation is in map_true."""
    sheep = make_sheep_cohort(noise=True, artefacts=False)
    human = make_human_cohort(noise=True, artefacts=False)
    for cohort, (low, high) in ((sheep, (0.3, 0.8)), (human, (0.2, 0.5))):
        for record in cohort.subjects[:6]:
            error = record.map_mmhg - record.map_true_mmhg
            assert low * 0.85 <= float(np.std(error)) <= high * 1.15, record.subject_id
            # white: successive errors uncorrelated
            assert abs(float(np.corrcoef(error[:-1], error[1:])[0, 1])) < 0.1, record.subject_id
    quiet = make_sheep_cohort(noise=False, artefacts=False)
    # the true state carries the slow variation: noisy and noiseless animals differ in map_true
    deviation = sheep.subjects[0].map_true_mmhg - quiet.subjects[0].map_true_mmhg
    assert 0.3 <= float(np.std(deviation)) <= 2.5


def test_data_card_describes_the_revised_observation_model_and_the_noise_floor() -> None:
    from models.cli.cohort_cmd import data_card, data_card_markdown
    from models.physiology.noise_floor import noise_floor_scores

    sheep, human = make_sheep_cohort(), make_human_cohort()
    card = data_card([sheep, human], noise=True, artefacts=True)
    assert card["generator_version"] == GENERATOR_VERSION == "cohort-2.0.0"
    assert "0.3-0.8" in card["observation_model"]["measurement"]
    assert "true state" in card["observation_model"]["true_state"]
    entry = card["cohorts"]["sheep-rafie"]["subjects"]["sheep-02"]
    assert entry["noise_floor_pct"] == pytest.approx(noise_floor_scores(sheep.subject("sheep-02")), abs=1e-3)
    assert 0.2 < entry["noise_floor_pct"]["rmse"] < 1.5
    markdown = data_card_markdown(card)
    assert "## Observation model" in markdown and "noise floor" in markdown
    quiet = data_card([sheep, human], noise=False, artefacts=False)
    assert "noise off" in quiet["observation_model"]["measurement"]
