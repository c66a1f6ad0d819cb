"""Closed-loop engine, scenario patients and the closed-loop report plumbing (issue 4 item 6)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from models.simulation import (
    CohortScenarioPatient,
    VPGScenarioPatient,
    get_scenario,
    make_scenario_patient,
    paper_scenarios,
)
from models.simulation.scenarios import DT_MIN, HemorrhageEvent, Scenario
from models.ssm.checkpoints import load_bnssm

SHARED_TABLES = Path("/work/shared/paper/tables.json")


@pytest.fixture(scope="module")
def bnssm():
    model, _ = load_bnssm()
    return model


# --- scenarios -------------------------------------------------------------------------------------


def test_scenarios_are_the_papers() -> None:
    scenarios = paper_scenarios()
    assert sorted(scenarios) == ["1", "2", "3", "4"]
    assert [e.rate_mmhg_per_min for e in scenarios["1"].hemorrhage] == [4.0]
    assert [(e.start_min, e.end_min, e.rate_mmhg_per_min) for e in scenarios["4"].hemorrhage] == [
        (0.0, 15.0, 4.5),
        (80.0, 87.0, 4.0),
    ]
    for s in scenarios.values():
        assert s.control_start_min == 30.0
        assert s.fine_tune_times_min == (60.0, 90.0, 120.0, 150.0)
        assert s.fine_tune_window_min == 30.0


@pytest.mark.skipif(not SHARED_TABLES.is_file(), reason="paper folder not present")
def test_shipped_scenarios_match_the_shared_tables() -> None:
    from models.simulation.scenarios import scenarios_from_tables

    assert scenarios_from_tables(json.loads(SHARED_TABLES.read_text())) == paper_scenarios()


def test_bleed_windows_sit_on_the_sample_grid() -> None:
    event = HemorrhageEvent(80.0, 87.0, 4.0)
    active = [k for k in range(2000) if event.active_at_step(k)]
    assert active[0] == 800 and active[-1] == 869 and len(active) == 70
    with pytest.raises(KeyError, match="unknown scenario"):
        get_scenario("9")


# --- VPG patient -----------------------------------------------------------------------------------


def test_vpg_injection_lowers_map_by_the_requested_rate_each_step(bnssm) -> None:
    patient = make_scenario_patient("3", "vpg", seed=11, bnssm=bnssm, vpg_bleed="latent")
    assert isinstance(patient, VPGScenarioPatient)
    patient.reset()
    rate = get_scenario("3").hemorrhage[0].rate_mmhg_per_min
    drops = []
    for _ in range(150):  # the whole 0-15 min bleed
        # Counterfactual: the same virtual patient from the same state, not bleeding.
        free = copy.deepcopy(patient.vp)
        map_free = free.step(0.0)
        patient.step(0.0)
        drops.append(map_free - patient.map_true_mmhg)
    np.testing.assert_allclose(drops, rate * DT_MIN, atol=1e-5)
    # After the bleed the patient evolves under its own dynamics only.
    free = copy.deepcopy(patient.vp)
    patient.step(0.0)
    assert patient.map_true_mmhg == pytest.approx(free.step(0.0), abs=1e-12)


def test_vpg_patient_repeats_itself_after_reset_and_differs_by_seed(bnssm) -> None:
    def trace(seed: int) -> np.ndarray:
        p = make_scenario_patient("1", "vpg", seed=seed, bnssm=bnssm)
        first = [p.reset()] + [p.step(20.0) for _ in range(60)]
        again = [p.reset()] + [p.step(20.0) for _ in range(60)]
        assert first == again
        return np.array(first)

    assert not np.allclose(trace(1), trace(2))


def test_vpg_patient_rejects_bad_input(bnssm) -> None:
    p = make_scenario_patient("2", "vpg", seed=0, bnssm=bnssm)
    p.reset()
    with pytest.raises(ValueError, match="infusion"):
        p.step(float("nan"))
    with pytest.raises(ValueError, match="dt"):
        p.step(10.0, dt_min=0.2)
    with pytest.raises(ValueError, match="kind"):
        make_scenario_patient("2", "dog", seed=0, bnssm=bnssm)


# --- cohort patient ---------------------------------------------------------------------------------


def test_cohort_bleed_is_calibrated_to_the_scenario_fall() -> None:
    patient = make_scenario_patient("2", "cohort", seed=5)
    assert isinstance(patient, CohortScenarioPatient)
    (bleed,) = patient.bleeds
    assert bleed.rate_ml_min > 0.0
    start = patient.reset()
    assert np.isfinite(start)
    baseline = patient.map_hemodynamic_mmhg
    for _ in range(150):
        patient.step(0.0)
    # 2 mmHg/min for 15 min, on the hemodynamic MAP of the actual run (cohort-2's true MAP also
    # carries the slow physiological variation, which the calibration leaves out)
    assert baseline - patient.map_hemodynamic_mmhg == pytest.approx(30.0, abs=0.05)
    assert patient.hemorrhage_ml_min_at_step(0) == pytest.approx(bleed.rate_ml_min)
    assert patient.hemorrhage_ml_min_at_step(150) == 0.0


def test_cohort_bleed_reports_a_shortfall_instead_of_bleeding_out() -> None:
    # 10 mmHg/min for 15 min asks for a 150 mmHg fall: more than the pressure curve allows.
    scenario = Scenario("x", (HemorrhageEvent(0.0, 15.0, 10.0),))
    patient = make_scenario_patient(scenario, "cohort", seed=5)
    (bleed,) = patient.bleeds
    assert bleed.achieved_fall_mmhg < bleed.requested_fall_mmhg
    assert bleed.rate_ml_min * 15.0 <= 0.5 * patient._template.blood_volume_ml + 1e-6


# --- engine: phases and the fine-tune schedule (recording doubles isolate the engine's bookkeeping) ---


class RecordingController:
    """A proportional rule standing in for an MPC: records what the engine hands it."""

    name = "recording"

    def __init__(self, model) -> None:
        self.model = model
        self.calls: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.swaps: list[tuple[int, object]] = []
        self.resets = 0

    def solve(self, map_window, infusion_window, previous_rate_ml_min):
        self.calls.append((map_window.copy(), infusion_window.copy(), previous_rate_ml_min))
        rate = float(np.clip(3.0 * (80.0 - map_window[-1]), 0.0, 100.0))
        return _Result(rate)

    def update_model(self, model) -> None:
        self.swaps.append((len(self.calls), model))
        self.model = model

    def reset(self) -> None:
        self.resets += 1


class _Result:
    def __init__(self, rate: float) -> None:
        self.rate_ml_min = rate
        self.solve_ms = 1.0
        self.constraint_enforced = False
        self.constraint_satisfied = True


class RecordingFineTuner:
    def __init__(self, accept: list[bool]) -> None:
        self.accept = list(accept)
        self.calls: list[dict] = []

    def __call__(self, model, map_mmhg, infusion_ml_min, **kwargs):
        from models.ssm.fine_tune import FineTuneResult

        accepted = self.accept[len(self.calls)]
        self.calls.append({"model": model, "y": map_mmhg, "u": infusion_ml_min, **kwargs})
        new_model = copy.deepcopy(model)
        return FineTuneResult(accepted, new_model, 2.0, 1.5 if accepted else 2.5, 280, 12, "test", False)


@pytest.fixture(scope="module")
def uvae():
    from models.ssm.checkpoints import load_uvae_ssm

    model, _ = load_uvae_ssm()
    return model


def _short(name: str, minutes: float) -> Scenario:
    return get_scenario(name).shortened(minutes)


def test_no_infusion_before_activation_then_control_at_every_reading(bnssm, uvae) -> None:
    from models.simulation import run_closed_loop

    patient = make_scenario_patient(_short("1", 40.0), "vpg", seed=3, bnssm=bnssm)
    controller = RecordingController(uvae)
    run = run_closed_loop(patient, controller, uvae, seed=0)
    assert controller.resets == 1
    assert np.all(run.infusion_ml_min[:300] == 0.0)
    assert run.infusion_ml_min[300:400].max() > 0.0  # the rule does act once allowed to
    assert run.control_steps.tolist() == list(range(300, 400))
    # The encoder window convention: y[k-19..k] and u[k-20..k-1] at reading k.
    for j in (0, 37, 99):
        k = 300 + j
        y_win, u_win, prev = controller.calls[j]
        np.testing.assert_array_equal(y_win, run.map_measured_mmhg[k - 19 : k + 1])
        np.testing.assert_array_equal(u_win, run.infusion_ml_min[k - 20 : k])
        assert prev == run.infusion_ml_min[k - 1]
    # The bleed is recorded where the scenario puts it.
    assert np.all(run.hemorrhage_mmhg_per_min[:150] == 4.0) and np.all(
        run.hemorrhage_mmhg_per_min[150:] == 0.0
    )
    # the VPG bleeds through its hemorrhage input, in ml/min (calibrated to the scenario's fall)
    assert np.all(run.hemorrhage_ml_min[:150] > 0.0) and np.all(run.hemorrhage_ml_min[150:] == 0.0)
    assert run.fine_tunes == [] and run.fine_tune_times_min == ()


def test_fine_tunes_happen_on_schedule_on_the_latest_30_min_and_swap_only_when_accepted(bnssm, uvae) -> None:
    from models.simulation import run_closed_loop

    patient = make_scenario_patient(_short("2", 95.0), "vpg", seed=4, bnssm=bnssm)
    controller = RecordingController(uvae)
    tuner = RecordingFineTuner(accept=[True, False])
    run = run_closed_loop(patient, controller, uvae, seed=7, fine_tuner=tuner)
    assert [e.time_min for e in run.fine_tunes] == [60.0, 90.0]
    assert [e.accepted for e in run.fine_tunes] == [True, False]
    assert [e.epochs_run for e in run.fine_tunes] == [12, 12]
    first, second = tuner.calls
    assert first["model"] is uvae
    np.testing.assert_array_equal(first["y"], run.map_measured_mmhg[300:600])
    np.testing.assert_array_equal(first["u"], run.infusion_ml_min[300:600])
    np.testing.assert_array_equal(second["y"], run.map_measured_mmhg[600:900])
    assert first["epochs"] == 12 and first["lr"] == pytest.approx(2e-4)
    assert first["seed"] != second["seed"]
    # Accepted at 60 min: swapped in before the 60-min solve (solve index 300); the 90-min
    # fine-tune starts from that model; rejected at 90 min: no swap.
    assert len(controller.swaps) == 1
    solve_index, swapped = controller.swaps[0]
    assert solve_index == 300
    assert second["model"] is swapped


def test_no_fine_tune_setting_keeps_the_nominal_model(bnssm, uvae) -> None:
    from models.simulation import FineTuneSettings, run_closed_loop

    patient = make_scenario_patient(_short("2", 65.0), "vpg", seed=4, bnssm=bnssm)
    tuner = RecordingFineTuner(accept=[True])
    controller = RecordingController(uvae)
    run = run_closed_loop(
        patient, controller, uvae, seed=7, fine_tune=FineTuneSettings(enabled=False), fine_tuner=tuner
    )
    assert tuner.calls == [] and run.fine_tunes == [] and controller.swaps == []


def test_cohort_patient_run_records_the_bleed_in_ml_per_min(uvae) -> None:
    from models.simulation import run_closed_loop

    patient = make_scenario_patient(_short("4", 90.0), "cohort", seed=2)
    run = run_closed_loop(
        patient, RecordingController(uvae), uvae, seed=0, fine_tuner=RecordingFineTuner([False])
    )
    first, second = patient.bleeds
    assert np.all(run.hemorrhage_ml_min[:150] == first.rate_ml_min)
    assert np.all(run.hemorrhage_ml_min[800:870] == second.rate_ml_min)
    assert np.all(run.hemorrhage_ml_min[150:800] == 0.0) and np.all(run.hemorrhage_ml_min[870:] == 0.0)
    assert np.all(run.infusion_ml_min[:300] == 0.0)


def test_run_metrics_follow_the_definitions() -> None:
    from models.simulation import ClosedLoopRun
    from models.simulation.report import run_metrics

    n = 1800
    t = np.arange(n + 1) * DT_MIN
    map_true = np.full(n + 1, 40.0)  # before activation: ignored by every metric
    active = t >= 30.0
    n_on = int(active.sum())
    # After activation: a quarter of the samples at 50 mmHg, the rest exactly on target.
    on = np.full(n_on, 80.0)
    on[: n_on // 4] = 50.0
    map_true[active] = on
    u = np.zeros(n + 1)
    u[300:1800] = 10.0  # 150 min at 10 ml/min
    run = ClosedLoopRun(
        scenario="1",
        controller="test",
        seed=0,
        patient={},
        control_start_min=30.0,
        fine_tune_times_min=(),
        time_min=t,
        map_measured_mmhg=map_true,
        map_true_mmhg=map_true,
        infusion_ml_min=u,
        hemorrhage_mmhg_per_min=np.zeros(n + 1),
        hemorrhage_ml_min=np.full(n + 1, np.nan),
        control_steps=np.arange(300, 1800),
        control_results=[_Result(1.0), _Result(1.0)],
    )
    m = run_metrics(run)
    frac = (n_on // 4) / n_on
    assert m["b60"] == pytest.approx(100.0 * frac)
    assert m["mae"] == pytest.approx(frac * 100.0 * 30.0 / 80.0)
    assert m["rmse"] == pytest.approx(np.sqrt(frac) * 100.0 * 30.0 / 80.0)
    assert m["mdape"] == pytest.approx(0.0)
    assert m["infusion_ml"] == pytest.approx(1500.0)
    assert m["solve_ms"] == [1.0, 0.0]
    assert m["time_to_target_min"] == pytest.approx((n_on // 4) * DT_MIN)
    assert m["overshoot_pct"] == 0.0


# --- the real controller and the real fine-tune, on a miniature protocol ------------------------------

# Same phases as the paper, compressed: bleed 0-2 min, control from 3 min, one fine-tune at 9 min on
# the latest 6 min (so the test takes seconds, not the 25 minutes of simulated time before 30 min).
MINI = Scenario(
    "mini",
    (HemorrhageEvent(0.0, 2.0, 3.0),),
    duration_min=12.0,
    control_start_min=3.0,
    fine_tune_times_min=(9.0,),
    fine_tune_window_min=6.0,
)


def _mini_run(bnssm, uvae, *, patient_seed: int, seed: int):
    from models.control import make_controller
    from models.simulation import run_closed_loop

    patient = make_scenario_patient(MINI, "vpg", seed=patient_seed, bnssm=bnssm)
    return run_closed_loop(patient, make_controller("srbf", uvae), uvae, seed=seed)


def test_short_closed_loop_run_is_deterministic_by_seed(bnssm, uvae) -> None:
    a = _mini_run(bnssm, uvae, patient_seed=1, seed=5)
    b = _mini_run(bnssm, uvae, patient_seed=1, seed=5)
    for name in ("map_measured_mmhg", "map_true_mmhg", "infusion_ml_min"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert [e.as_dict() | {"duration_s": 0} for e in a.fine_tunes] == [
        e.as_dict() | {"duration_s": 0} for e in b.fine_tunes
    ]
    # Rates are the controller's, within bounds, zero before activation.
    assert np.all(a.infusion_ml_min[:30] == 0.0)
    assert np.all((a.infusion_ml_min >= 0.0) & (a.infusion_ml_min <= 100.0))
    assert [r.controller for r in a.control_results[:1]] == ["sRBF-MPC"]
    assert len(a.control_results) == 90
    # The real fine-tune ran once at 9 min and was recorded either way: trained for the paper's 12
    # epochs, or refused by the gate before training with the check that failed and the gains it saw.
    (event,) = a.fine_tunes
    assert event.time_min == 9.0 and event.n_windows > 0 and np.isfinite(event.rmse_before_mmhg)
    assert np.isfinite(event.gain_reference_mmhg)
    if event.epochs_run == 12:
        assert np.isfinite(event.rmse_after_mmhg)
    else:
        assert event.epochs_run == 0 and event.reason.startswith("rejected: ") and "check failed" in event.reason


# --- command line ---------------------------------------------------------------------------------


def _cli(args: list[str]):
    from typer.testing import CliRunner

    from models.cli import app

    return CliRunner().invoke(app, ["closed-loop", *args])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "5"], "--scenario"),
        (["--controllers", "pid"], "--controllers"),
        (["--patient", "dog"], "--patient"),
        (["--seed", "-1"], "--seed"),
        (["--duration-min", "10"], "--duration-min"),
    ],
)
def test_cli_rejects_bad_input_with_a_message(args: list[str], message: str) -> None:
    result = _cli(args)
    assert result.exit_code == 2
    assert message in result.output and "Traceback" not in result.output


def test_cli_json_report_and_figure(tmp_path: Path) -> None:
    result = _cli(
        [
            "--scenario",
            "2",
            "--controllers",
            "q,srbf",
            "--duration-min",
            "31",
            "--json",
            "--figures",
            str(tmp_path),
        ]
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert sorted(payload) == ["2", "meta"]
    assert sorted(payload["2"]) == ["Q-MPC", "sRBF-MPC"]
    keys = {"rmse", "mae", "mdape", "b60", "infusion_ml", "solve_ms", "mdpe", "wobble"}
    assert keys | {"time_to_target_min", "overshoot_pct"} == set(payload["2"]["Q-MPC"])
    assert len(payload["2"]["Q-MPC"]["solve_ms"]) == 2
    meta = payload["meta"]
    assert meta["patient"] == "vpg" and meta["seed"] == 0 and meta["uvae_ssm"].startswith("uvae-ssm-")
    assert Path(meta["figure"]).is_file() and Path(meta["figure"]).stat().st_size > 10_000


def test_floor_recovery_splits_b60_into_the_initial_lift_and_the_rest() -> None:
    from models.simulation import ClosedLoopRun
    from models.simulation.report import floor_recovery, run_metrics

    n = 600
    t = np.arange(n + 1) * DT_MIN
    y = np.full(n + 1, 80.0)
    y[300:320] = 50.0  # 2 min below the floor right after activation
    y[400:410] = 55.0  # 1 min later, e.g. a second bleed
    run = ClosedLoopRun(
        "4",
        "test",
        0,
        {},
        30.0,
        (),
        t,
        y,
        y,
        np.zeros(n + 1),
        np.zeros(n + 1),
        np.full(n + 1, np.nan),
        np.arange(300, 600),
        [_Result(1.0)],
    )
    parts = floor_recovery(run)
    assert parts["recovery_min"] == pytest.approx(2.0)
    assert parts["b60_after_recovery_pct"] == pytest.approx(100.0 * 10 / 301, abs=1e-3)
    assert run_metrics(run)["b60"] == pytest.approx(100.0 * 30 / 301)
