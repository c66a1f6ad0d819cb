"""Issue 11 items 5-7: PI titration, the baroreflex patient family and the multi-seed paired report."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from models.control import ControllerConfig, PIController, PIGains, make_controller
from models.control.pi import DEFAULT_KI_ML_MIN2_PER_MMHG, DEFAULT_KP_ML_MIN_PER_MMHG
from models.simulation import ScenarioPatient, get_scenario, make_scenario_patient
from models.simulation.circulation import (
    CIRCULATION_RANGES,
    BaroreflexCirculation,
    BaroreflexScenarioPatient,
    draw_circulation_params,
)
from models.simulation.multiseed import (
    JobOutcome,
    JobSpec,
    paired_difference,
    plan_jobs,
    render_markdown,
    run_jobs,
    summarise,
)
from models.simulation.scenarios import DT_MIN

WINDOW = 20


def _window(last_map: float, earlier: float = 70.0) -> np.ndarray:
    y = np.full(WINDOW, earlier)
    y[-1] = last_map
    return y


# --- PI titration ----------------------------------------------------------------------------------


def test_pi_result_has_the_mpc_shape_and_reads_only_the_last_map() -> None:
    pi = make_controller("pi", None)
    assert isinstance(pi, PIController) and (pi.kind, pi.name) == ("pi", "PI")
    a = pi.solve(_window(70.0, earlier=40.0), np.zeros(WINDOW), 0.0)
    pi.reset()
    b = pi.solve(_window(70.0, earlier=95.0), np.zeros(WINDOW), 0.0)
    assert a.rate_ml_min == b.rate_ml_min
    expected = DEFAULT_KP_ML_MIN_PER_MMHG * 10.0  # first step: integral still 0
    assert a.rate_ml_min == pytest.approx(expected)
    assert a.controller == "PI" and a.solver_status == "optimal" and a.constraint_enforced is False
    np.testing.assert_array_equal(a.planned_ml_min, np.full(20, a.rate_ml_min))
    as_dict = a.to_dict()
    # no prediction: empty arrays (NaN would read as a broken model to the safety supervisor)
    assert as_dict["mean_mmhg"] == [] and as_dict["lower_mmhg"] == [] and as_dict["min_margin_mmhg"] is None
    assert a.constraint_satisfied is False
    json.dumps(as_dict, allow_nan=False)
    pi.update_model(object())  # a fine-tune swap is a no-op


def test_pi_caps_and_bounds() -> None:
    pi = PIController(PIGains(kp=10.0, ki=0.5), ControllerConfig(u_max_ml_min=50.0))
    high = pi.solve(_window(30.0), np.zeros(WINDOW), 0.0)
    assert high.rate_ml_min == 50.0 and high.bound == ["u_max"]
    pi.reset()
    low = pi.solve(_window(100.0), np.zeros(WINDOW), 0.0)
    assert low.rate_ml_min == 0.0 and low.bound == ["u_min"]
    with pytest.raises(ValueError, match="no finite"):
        pi.solve(np.full(WINDOW, np.nan), np.zeros(WINDOW), 0.0)


def test_pi_integrates_at_the_window_cadence() -> None:
    pi = PIController(PIGains(kp=1.0, ki=2.0))
    rates = []
    prev = 0.0
    for _ in range(3):
        prev = pi.solve(_window(75.0), np.zeros(WINDOW), prev).rate_ml_min
        rates.append(prev)
    # u_k = kp e + ki e dt k  with e = 5 mmHg, dt = 0.1 min
    np.testing.assert_allclose(rates, [5.0, 6.0, 7.0])


def test_pi_anti_windup_releases_at_once_when_map_crosses_the_target() -> None:
    pi = PIController(PIGains(kp=2.0, ki=1.0))
    prev = 0.0
    for _ in range(300):  # 30 min saturated at u_max with a 60-mmHg error
        prev = pi.solve(_window(20.0), np.zeros(WINDOW), prev).rate_ml_min
        assert prev == 100.0
    after = pi.solve(_window(85.0), np.zeros(WINDOW), prev).rate_ml_min
    # A wound-up integrator would hold ~100 ml/min here (integral 1 * 60 * 0.1 * 300 = 1800, capped).
    assert after == 0.0


def test_pi_continues_bumplessly_from_an_overridden_rate() -> None:
    pi = PIController(PIGains(kp=2.0, ki=0.5))
    own = pi.solve(_window(60.0), np.zeros(WINDOW), 0.0).rate_ml_min
    assert own == pytest.approx(40.0)
    # A safety cap let only 10 ml/min run: the next output starts from 10, not from 40.
    nxt = pi.solve(_window(60.0), np.zeros(WINDOW), 10.0).rate_ml_min
    assert nxt == pytest.approx(10.0)
    then = pi.solve(_window(60.0), np.zeros(WINDOW), nxt).rate_ml_min
    assert then == pytest.approx(10.0 + 0.5 * 20.0 * DT_MIN)  # and integrates on from there


def test_pi_rate_change_limit() -> None:
    pi = PIController(PIGains(kp=1.0, ki=0.0, max_step_ml_min=5.0))
    first = pi.solve(_window(70.0), np.zeros(WINDOW), 8.0).rate_ml_min
    assert first == pytest.approx(10.0)  # within 5 of the running 8 ml/min
    second = pi.solve(_window(50.0), np.zeros(WINDOW), first).rate_ml_min
    assert second == pytest.approx(15.0)  # wants 30, limited to +5
    with pytest.raises(ValueError):
        PIGains(kp=-1.0)


def test_pi_tuning_scores_and_searches_the_training_sheep() -> None:
    from models.simulation.pi_tuning import score_gains, training_patients, tune_pi

    patients = training_patients(2004, ["2"], duration_min=45.0)
    assert len(patients) == 14 and all(p.kind == "cohort" for p in patients)
    shipped = score_gains(patients, PIGains())
    timid = score_gains(patients, PIGains(kp=0.5, ki=0.02))
    assert shipped[0] < timid[0]  # a barely-acting titration leaves MAP far below target
    result = tune_pi(scenarios=["2"], grid=2, max_evals=0, duration_min=45.0)
    assert (result.kp, result.ki) in {(kp, ki) for kp in (0.5, 20.0) for ki in (0.02, 5.0)}
    assert result.n_runs == 14 and result.evaluations == 4
    assert result.cohort["split"] == "train" and result.cohort["seed"] == 2004


@pytest.mark.slow
def test_the_tuning_command_reproduces_the_shipped_gains() -> None:
    # ~10 min on a loaded 2-core machine: the full `tune-pi` search behind the constants in pi.py
    from models.simulation.pi_tuning import tune_pi

    result = tune_pi()
    assert round(result.kp, 4) == DEFAULT_KP_ML_MIN_PER_MMHG
    assert round(result.ki, 4) == DEFAULT_KI_ML_MIN2_PER_MMHG


def test_tune_pi_cli_rejects_bad_input() -> None:
    from typer.testing import CliRunner

    from models.cli import app

    result = CliRunner().invoke(app, ["tune-pi", "--grid", "1"])
    assert result.exit_code == 2 and "--grid" in result.output


# --- baroreflex family ---------------------------------------------------------------------------


def test_baroreflex_parameters_are_in_range_and_deterministic_by_seed() -> None:
    for seed in range(5):
        params = draw_circulation_params(seed)
        assert params == draw_circulation_params(seed)
        for name, (low, high) in CIRCULATION_RANGES.items():
            assert low <= params[name] <= high, name
    assert draw_circulation_params(0) != draw_circulation_params(1)
    body = BaroreflexCirculation(draw_circulation_params(0))
    assert 56.0 <= body.blood_volume_ml / body.params["weight_kg"] <= 68.0


@pytest.mark.parametrize("seed", range(8))
def test_a_25_ml_kg_bleed_over_15_min_lowers_map_plausibly(seed: int) -> None:
    body = BaroreflexCirculation(draw_circulation_params(seed))
    start = body.map_mmhg
    rate = 25.0 * body.params["weight_kg"] / 15.0
    for _ in range(150):
        body.step(0.0, rate)
    assert 25.0 <= start - body.map_mmhg <= 55.0
    assert body.hr > body.hr0 and body.resistance > body.r0  # the reflex compensates


@pytest.mark.parametrize("seed", range(4))
def test_at_rest_map_stays_put_for_an_hour(seed: int) -> None:
    body = BaroreflexCirculation(draw_circulation_params(seed))
    start = body.map_mmhg
    trace = [body.step(0.0, 0.0) for _ in range(600)]
    assert max(abs(v - start) for v in trace) < 2.0


def test_lr_raises_map_and_partly_leaks_to_the_interstitium() -> None:
    body = BaroreflexCirculation(draw_circulation_params(3))
    rate = 25.0 * body.params["weight_kg"] / 15.0
    for _ in range(150):
        body.step(0.0, rate)
    for _ in range(150):
        body.step(0.0, 0.0)
    before, plasma_before, volume_before = body.map_mmhg, body.v_p, body.blood_volume_ml
    for _ in range(300):  # 30 min of LR at 50 ml/min = 1500 ml
        body.step(50.0, 0.0)
    assert body.map_mmhg > before + 10.0
    retained = body.v_p - plasma_before
    assert 0.0 < retained < 1500.0 * 0.9  # some of it left the plasma
    assert body.blood_volume_ml > volume_before
    # no sustained oscillation: over the last minute MAP moves smoothly
    last = [body.step(50.0, 0.0) for _ in range(10)]
    assert np.ptp(np.diff(last)) < 1.0


def test_baroreflex_scenario_patient_calibrates_its_bleed_and_repeats_on_reset() -> None:
    patient = make_scenario_patient("2", "baroreflex", seed=3)
    assert isinstance(patient, BaroreflexScenarioPatient) and isinstance(patient, ScenarioPatient)
    (bleed,) = patient.describe()["hemorrhage"]
    assert bleed["requested_fall_mmhg"] == 30.0 and abs(bleed["achieved_fall_mmhg"] - 30.0) < 0.1
    assert patient.hemorrhage_ml_min_at_step(0) == pytest.approx(bleed["rate_ml_min"], abs=1e-3)
    assert patient.hemorrhage_ml_min_at_step(150) == 0.0
    first = [patient.reset()] + [patient.step(0.0) for _ in range(200)]
    again = [patient.reset()] + [patient.step(0.0) for _ in range(200)]
    assert first == again
    patient.reset()
    noise = [patient.step(0.0) - patient.map_true_mmhg for _ in range(300)]
    assert 0.3 < float(np.std(noise)) < 0.7  # the white sensor, sd 0.4-0.6 mmHg


def test_pi_titration_brings_a_baroreflex_sheep_to_80() -> None:
    from models.simulation import FineTuneSettings, run_closed_loop

    scenario = get_scenario("3").shortened(120.0)
    patient = make_scenario_patient(scenario, "baroreflex", seed=5)
    controller = make_controller("pi", None)
    off = FineTuneSettings(enabled=False)
    run = run_closed_loop(patient, controller, _WindowOnly(), seed=0, fine_tune=off)  # type: ignore[arg-type]
    assert run.map_true_mmhg[300] < 75.0  # below target when the loop starts
    last_30 = run.map_true_mmhg[-300:]
    assert abs(float(np.mean(last_30)) - 80.0) < 5.0
    assert np.all(run.infusion_ml_min <= 100.0) and np.all(run.infusion_ml_min[:300] == 0.0)


class _WindowOnly:
    """The engine reads only ``window`` from the model when no fine-tune runs and the controller is PI."""

    window = WINDOW


# --- multi-seed statistics ------------------------------------------------------------------------


def test_paired_difference_is_the_t_interval_of_the_differences() -> None:
    values, reference = [3.0, 5.0, 4.0, 8.0], [1.0, 2.0, 2.0, 3.0]
    d = np.subtract(values, reference)
    got = paired_difference(values, reference)
    half = stats.t.ppf(0.975, 3) * d.std(ddof=1) / math.sqrt(4)
    assert got["diff"] == pytest.approx(d.mean()) and got["n"] == 4
    assert got["ci95"] == pytest.approx([d.mean() - half, d.mean() + half])
    nan_pair = paired_difference([1.0, float("nan"), 3.0], [0.0, 0.0, 1.0])
    assert nan_pair["n"] == 2 and nan_pair["diff"] == pytest.approx(1.5)
    assert paired_difference([1.0], [0.0])["ci95"] is None


def _outcome(family: str, seed: int, kind: str, name: str, rmse: float) -> JobOutcome:
    metrics = dict.fromkeys(
        (
            "rmse",
            "mdpe",
            "mdape",
            "wobble",
            "time_to_target_min",
            "overshoot_pct",
            "max_map_mmhg",
            "infusion_ml",
            "b60",
            "solve_ms",
        ),
        1.0,
    )
    metrics["rmse"] = rmse
    metrics["time_to_target_min"] = float("nan") if seed == 0 else 2.0
    return JobOutcome(JobSpec(family, seed, "4", kind), name, 0, metrics, {})


def test_summary_pairs_each_controller_with_pi_and_renders_markdown() -> None:
    outcomes = [
        _outcome("cohort", s, k, n, r)
        for s, (a, b) in enumerate([(10.0, 8.0), (12.0, 9.0), (20.0, 18.0)])
        for k, n, r in (("pi", "PI", a), ("srbf", "sRBF-MPC", b))
    ]
    summary = summarise(outcomes)
    entry = summary["cohort"]["4"]["sRBF-MPC"]
    assert entry["n"] == 3 and entry["mean"]["rmse"] == pytest.approx(35.0 / 3, abs=1e-3)
    assert entry["paired_vs_pi"]["rmse"]["diff"] == pytest.approx(-7.0 / 3, abs=1e-3)
    assert entry["n_finite"]["time_to_target_min"] == 2
    assert entry["paper"]["rmse"] == 11.73  # Table IV beside ours
    assert "paired_vs_pi" not in summary["cohort"]["4"]["PI"]
    text = render_markdown(summary, {"n_seeds": 3, "cost_mode": "paper", "fine_tune": True})
    assert "| 4 | PI |" in text and "reference" in text and "(2/3 seeds)" in text
    assert "-2.33 [" in text


def test_the_summary_counts_fine_tunes_and_the_checks_that_refused_them() -> None:
    from types import SimpleNamespace

    from models.simulation.multiseed import fine_tune_tally

    def event(accepted: bool, *failed: str) -> SimpleNamespace:
        return SimpleNamespace(accepted=accepted, failed_checks=failed)

    first = fine_tune_tally(
        [event(False, "excitation", "disturbance"), event(True), event(False, "disturbance")]
    )
    assert first == {"attempted": 3, "accepted": 1, "refused_by": {"disturbance": 2, "excitation": 1}}
    outcomes = [_outcome("cohort", s, "srbf", "sRBF-MPC", 8.0) for s in range(2)]
    outcomes = [
        dataclasses.replace(outcomes[0], fine_tunes=first),
        dataclasses.replace(outcomes[1], fine_tunes=first),
    ]
    summary = summarise(outcomes)
    assert summary["cohort"]["4"]["sRBF-MPC"]["fine_tunes"] == {
        "attempted": 6, "accepted": 2, "refused_by": {"disturbance": 4, "excitation": 2},
    }  # fmt: skip
    text = render_markdown(summary, {"n_seeds": 2, "cost_mode": "tracking", "fine_tune": True})
    assert "Fine-tunes: 2 of 6 accepted" in text and "disturbance 4, excitation 2" in text


def test_plan_always_runs_pi_first_on_the_same_patients() -> None:
    specs = plan_jobs(["baroreflex"], ["2"], ["q"], 2)
    assert [(s.seed, s.controller) for s in specs] == [(0, "pi"), (0, "q"), (1, "pi"), (1, "q")]


_TINY = {"duration_min": 31.0, "fine_tune": False}


def test_pool_gives_the_same_numbers_as_one_process() -> None:
    from models.ssm.checkpoints import load_uvae_ssm

    uvae, _ = load_uvae_ssm()
    specs = plan_jobs(["baroreflex"], ["2"], ["q"], 2, **_TINY)  # type: ignore[arg-type]
    one = run_jobs(specs, uvae=uvae, bnssm=None, workers=1)
    two = run_jobs(specs, uvae=None, bnssm=None, workers=2)

    def strip(o: JobOutcome) -> tuple:
        # solve time is wall clock; NaN (target never reached) compares as None
        kept = {k: (None if math.isnan(v) else v) for k, v in o.metrics.items() if k != "solve_ms"}
        return (o.spec, o.controller_name, o.patient_seed, kept)

    assert [strip(o) for o in one] == [strip(o) for o in two]
    # paired design: PI and Q-MPC of a seed faced the same patient
    assert one[0].patient == one[1].patient and one[0].patient != one[2].patient


def _cli(args: list[str]):
    from typer.testing import CliRunner

    from models.cli import app

    return CliRunner().invoke(app, ["closed-loop", *args])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seeds", "1"], "--seeds"),
        (["--cost", "cheap"], "--cost"),
        (["--seeds", "2", "--patient", "dog"], "--patient"),
        (["--seeds", "2", "--workers", "0"], "--workers"),
        (["--markdown", "x.md"], "--markdown"),
    ],
)
def test_multi_seed_cli_rejects_bad_input(args: list[str], message: str) -> None:
    result = _cli(args)
    assert result.exit_code == 2 and message in result.output


def test_multi_seed_cli_json_and_markdown(tmp_path: Path) -> None:
    md = tmp_path / "table.md"
    result = _cli(
        [
            "--scenario",
            "2",
            "--seeds",
            "2",
            "--patient",
            "baroreflex",
            "--controllers",
            "q",
            "--cost",
            "tracking",
            "--duration-min",
            "31",
            "--no-fine-tune",
            "--json",
            "--markdown",
            str(md),
        ]
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    rows = payload["families"]["baroreflex"]["2"]
    assert list(rows) == ["PI", "Q-MPC"]
    assert set(rows["Q-MPC"]["paired_vs_pi"]["rmse"]) == {"diff", "ci95", "n"}
    meta = payload["meta"]
    assert meta["cost_mode"] == "tracking" and meta["n_seeds"] == 2 and meta["reference"] == "PI"
    assert meta["patient_generators"]["baroreflex"].startswith("baroreflex circulation baroreflex-1.0.0")
    assert "| 2 | Q-MPC |" in md.read_text()


def test_single_seed_cli_accepts_pi_and_the_baroreflex_family() -> None:
    result = _cli(
        [
            "--scenario",
            "2",
            "--controllers",
            "pi",
            "--patient",
            "baroreflex",
            "--duration-min",
            "31",
            "--json",
        ]
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert list(payload["2"]) == ["PI"] and payload["meta"]["cost_mode"] == "tracking"  # the default
    assert payload["meta"]["scenarios"]["2"]["fine_tunes"]["PI"] == []


# --- the service -----------------------------------------------------------------------------------


def test_a_session_can_run_the_pi_titration(client, admin, clock) -> None:
    from datetime import timedelta

    from tests.conftest import T0, new_session, post, reading

    s = new_session(client, admin, controller="pi")
    assert s["controller"] == "pi"
    body: dict = {}
    for seq in range(WINDOW):
        clock.set(T0 + timedelta(seconds=6 * seq))
        r = post(client, s["id"], admin, [reading(seq, 70.0 + 0.5 * (seq % 3), 0.0)])
        assert r.status_code == 200, r.text
        body = r.json()
    rec = body["recommendation"]
    assert rec is not None, body
    assert rec["controller"] == "PI" and rec["constraint_enforced"] is False
    assert rec["fallback"] is False and rec["horizon"] == [], rec  # the safety layer accepts it
    last_map = 70.0 + 0.5 * ((WINDOW - 1) % 3)
    expected = DEFAULT_KP_ML_MIN_PER_MMHG * (80.0 - last_map)  # first solve: the integral is still 0
    assert rec["controller_rate_ml_min"] == pytest.approx(expected, rel=1e-6)
    assert rec["rate_ml_min"] <= rec["controller_rate_ml_min"]  # the caps still apply on top
    latest = client.get(f"/v1/sessions/{s['id']}/recommendations/latest", headers=admin)
    assert latest.status_code == 200 and latest.json()["id"] == rec["id"]
