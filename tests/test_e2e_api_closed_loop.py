"""End to end: a BNSSM virtual patient driven through the HTTP API on an accelerated clock gives the same
recommendations as the in-process closed loop (models.simulation.run_closed_loop) for the same seed.

Alignment (docs/service.md): the client opens the session 19 readings before control starts, so the
service's first solve is the engine's first solve and both controllers see the same sequence of windows
and warm starts. The service fine-tunes in a background job after the solve of the reading before each
fine-tune time, on the readings before it (one fewer than the engine's window); the client waits for
the job, so the next solve uses the new model exactly like the engine's "fine-tune, then solve". The
engine is given a fine-tuner that trains on the same slice with the service's seed."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.runtime.clock import ManualClock
from app.services.finetune import job_seed
from app.settings import Settings
from models.control import make_controller
from models.simulation import (
    FineTuneSettings,
    HemorrhageEvent,
    Scenario,
    make_scenario_patient,
    paper_scenarios,
)
from models.simulation.engine import run_closed_loop
from models.simulation.scenarios import DT_MIN, step_index
from models.ssm.checkpoints import load_uvae_ssm
from models.ssm.fine_tune import fine_tune_transition
from tests.conftest import T0, bearer, iso

PATIENT_SEED = 7
FAST = Scenario(
    "fast",
    (HemorrhageEvent(0.0, 1.9, 15.0),),  # MAP falls ~28 mmHg: below target when control starts
    duration_min=10.0,
    control_start_min=2.0,
    fine_tune_times_min=(7.0,),
    fine_tune_window_min=5.0,
)


@pytest.fixture
def e2e_client(tmp_path: Path) -> Iterator[tuple[TestClient, ManualClock]]:
    settings = Settings(data_dir=tmp_path / "var", compute_workers=1, solve_timeout_s=300.0)
    clock = ManualClock(T0)
    with TestClient(create_app(settings, clock=clock)) as client:
        yield client, clock


def drive_through_api(
    client: TestClient, clock: ManualClock, scenario: Scenario, epochs: int
) -> dict[str, Any]:
    admin = bearer(client.app.state.ctx.settings.admin_token_file.read_text().strip())
    n, k_on = step_index(scenario.duration_min), step_index(scenario.control_start_min)
    first = k_on - 19
    ft_steps = [step_index(t) for t in scenario.fine_tune_times_min]
    slots = [round((k - 1 - first) * DT_MIN, 6) for k in ft_steps]
    window_readings = step_index(scenario.fine_tune_window_min) - 1
    session = client.post(
        "/v1/sessions",
        headers=admin,
        json={
            "patient_label": f"vpg seed {PATIENT_SEED}",
            "weight_kg": 40.0,
            "controller": "srbf",
            "safety": {
                "max_step_increase_ml_min": None,
                "volume_cap_ml_kg": None,
            },  # the paper's controller alone
            "fine_tune": {
                "enabled": True,
                "start_min": slots[0],
                "every_min": 30.0,
                "stop_min": slots[-1],
                "window_min": round(window_readings * DT_MIN, 6),
                "epochs": epochs,
            },
        },
    ).json()
    patient = make_scenario_patient(scenario, "vpg", seed=PATIENT_SEED)
    y = np.zeros(n + 1)
    u = np.zeros(n + 1)
    y[0] = patient.reset()
    recs: list[dict[str, Any]] = []
    for k in range(n):
        if k >= first:
            moment = T0 + timedelta(seconds=6 * k)
            clock.set(moment)
            body = {
                "readings": [
                    {
                        "seq": k,
                        "time": iso(moment),
                        "map_mmhg": float(y[k]),
                        "delivered_rate_ml_min": float(u[k - 1]) if k else 0.0,
                    }
                ]
            }
            response = client.post(f"/v1/sessions/{session['id']}/readings", json=body, headers=admin)
            assert response.status_code == 200, response.text
            result = response.json()
            client.app.state.ctx.jobs.wait_idle(600)  # accelerated clock: the job finishes "within" the step
            if k >= k_on:
                rec = result["recommendation"]
                assert rec is not None and rec["fallback"] is False and rec["caps_bound"] == [], rec
                recs.append(rec)
                u[k] = rec["rate_ml_min"]
        y[k + 1] = patient.step(float(u[k]))
    jobs = client.get(f"/v1/sessions/{session['id']}/jobs", headers=admin).json()["items"]
    return {"session": session, "u": u, "y": y, "recs": recs, "jobs": jobs, "ft_steps": ft_steps}


def run_in_process(scenario: Scenario, session_id: str, epochs: int) -> Any:
    model, _ = load_uvae_ssm()
    controller = make_controller("srbf", model)
    patient = make_scenario_patient(scenario, "vpg", seed=PATIENT_SEED)
    ft_steps = iter(step_index(t) for t in scenario.fine_tune_times_min)

    def service_equivalent_tuner(model: Any, y: np.ndarray, u: np.ndarray, **kwargs: Any) -> Any:
        trigger_seq = next(ft_steps) - 1
        disturbance = kwargs["disturbance_ml_min"]
        return fine_tune_transition(
            model,
            y[:-1],
            u[:-1],
            epochs=kwargs["epochs"],
            lr=kwargs["lr"],
            holdback_fraction=kwargs["holdback_fraction"],
            seed=job_seed(session_id, trigger_seq),
            reference=kwargs["reference"],
            disturbance_ml_min=None if disturbance is None else disturbance[:-1],
        )

    return run_closed_loop(
        patient,
        controller,
        model,
        seed=0,
        fine_tune=FineTuneSettings(epochs=epochs),
        fine_tuner=service_equivalent_tuner,
    )


def check_match(api: dict[str, Any], run: Any, scenario: Scenario) -> None:
    k_on = step_index(scenario.control_start_min)
    engine_rates = np.array([r.rate_ml_min for r in run.control_results])
    api_rates = np.array([r["rate_ml_min"] for r in api["recs"]])
    assert len(api_rates) == len(engine_rates) == step_index(scenario.duration_min) - k_on
    np.testing.assert_allclose(api_rates, engine_rates, rtol=0, atol=1e-9)
    np.testing.assert_allclose(api["y"], run.map_measured_mmhg, rtol=0, atol=1e-9)
    api_margins = np.array([r["min_margin_mmhg"] for r in api["recs"]])
    np.testing.assert_allclose(api_margins, [r.min_margin_mmhg for r in run.control_results], atol=1e-9)
    assert [j["result"]["accepted"] for j in api["jobs"]] == [e.accepted for e in run.fine_tunes]
    assert all(j["status"] == "SUCCEEDED" for j in api["jobs"])
    versions = {r["model_version"] for r in api["recs"]}
    assert len(versions) == 1 + sum(e.accepted for e in run.fine_tunes)


def test_short_protocol_matches_the_in_process_loop(e2e_client: tuple[TestClient, ManualClock]) -> None:
    client, clock = e2e_client
    api = drive_through_api(client, clock, FAST, epochs=2)
    check_match(api, run_in_process(FAST, api["session"]["id"], epochs=2), FAST)
    assert max(api["u"]) > 10.0 and len(api["jobs"]) == 1  # the controller really infused


@pytest.mark.slow
def test_paper_protocol_scenario_1_matches_the_in_process_loop(
    e2e_client: tuple[TestClient, ManualClock],
) -> None:
    client, clock = e2e_client
    scenario = paper_scenarios()["1"]
    api = drive_through_api(client, clock, scenario, epochs=12)
    check_match(api, run_in_process(scenario, api["session"]["id"], epochs=12), scenario)
    assert len(api["jobs"]) == 4
