"""Fine-tune jobs over HTTP: on demand (202), status, cancel, the schedule, swap and rejection."""

from __future__ import annotations

import dataclasses
from datetime import timedelta
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

import models.ssm.fine_tune
from app.runtime.clock import ManualClock
from tests.conftest import T0, new_session, new_token, post, reading, wait_until

pytestmark = pytest.mark.both_backends  # SQLite and PostgreSQL (tests/conftest.py)

N_READINGS = 81
REAL_FINE_TUNE = models.ssm.fine_tune.fine_tune_transition


def fill(
    client: TestClient, clock: ManualClock, session_id: str, headers: dict[str, str], n: int = N_READINGS
) -> None:
    clock.set(T0 + timedelta(seconds=6 * (n - 1)))
    body = [reading(i, 70.0 + 4.0 * ((i // 7) % 3), float(10 * (i // 20))) for i in range(n)]
    assert post(client, session_id, headers, body).status_code == 200


def wait_job(client: TestClient, job_id: str, headers: dict[str, str]) -> dict[str, Any]:
    client.app.state.ctx.jobs.wait_idle(120)
    return client.get(f"/v1/jobs/{job_id}", headers=headers).json()


def forced(accepted: bool) -> Any:
    def fake(*args: Any, **kwargs: Any) -> Any:
        return dataclasses.replace(
            REAL_FINE_TUNE(*args, **kwargs), accepted=accepted, reason="forced by test"
        )

    return fake


def test_on_demand_fine_tune_swaps_in_a_new_version(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", forced(True))
    s = new_session(client, admin, fine_tune={"enabled": False})
    early = client.post(f"/v1/sessions/{s['id']}/fine-tunes", json={}, headers=admin)
    assert early.status_code == 409 and early.json()["error"] == "no_data"
    fill(client, clock, s["id"], admin)
    r = client.post(f"/v1/sessions/{s['id']}/fine-tunes", json={"window_min": 8, "epochs": 3}, headers=admin)
    assert r.status_code == 202 and r.json()["status"] in ("PENDING", "RUNNING")
    assert r.json()["params"]["epochs"] == 1  # RDSS_FINE_TUNE_EPOCHS_CAP=1 in the test settings
    job = wait_job(client, r.json()["id"], admin)
    assert job["status"] == "SUCCEEDED" and job["result"]["accepted"] is True
    assert job["result"]["n_readings"] == 80 and job["model_version_after"].endswith("/ft1")
    session = client.get(f"/v1/sessions/{s['id']}", headers=admin).json()
    assert session["model_version"] == job["model_version_after"]
    versions = client.get(f"/v1/sessions/{s['id']}/model-versions", headers=admin).json()["items"]
    assert [v["source"] for v in versions] == ["shipped", "fine_tune"] and versions[1][
        "parent_id"
    ] == versions[0]["id"]
    audit = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
    swap = next(e for e in audit if e["action"] == "model.swap")
    assert (
        swap["model_version"] == job["model_version_after"] and swap["details"]["from"] == s["model_version"]
    )
    # the next recommendation is made by the new version
    clock.advance(6)
    rec = post(client, s["id"], admin, [reading(N_READINGS, 71.0, 0.0)]).json()["recommendation"]
    assert rec["model_version"] == job["model_version_after"]
    # only the transition network changed
    runtime = client.app.state.ctx.registry.get(s["id"])
    base = client.app.state.ctx.registry.base_model
    assert torch.equal(runtime.model.encoder.layers[0].weight, base.encoder.layers[0].weight)


def test_a_rejected_fine_tune_keeps_the_model_and_raises_an_alarm(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", forced(False))
    s = new_session(client, admin, fine_tune={"enabled": False})
    fill(client, clock, s["id"], admin)
    job = wait_job(
        client, client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin).json()["id"], admin
    )
    assert (
        job["status"] == "SUCCEEDED"
        and job["result"]["accepted"] is False
        and job["model_version_after"] is None
    )
    assert client.get(f"/v1/sessions/{s['id']}", headers=admin).json()["model_version"] == s["model_version"]
    alarms = client.get(f"/v1/sessions/{s['id']}/alarms", headers=admin).json()["items"]
    assert [a["type"] for a in alarms if a["type"] == "fine_tune_rejected"] == ["fine_tune_rejected"]


def test_cancel_a_running_job_and_refuse_to_cancel_a_finished_one(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    def slow(model: Any, y: Any, u: Any, **kwargs: Any) -> Any:
        stop = kwargs["should_stop"]
        wait_until(stop, timeout_s=30)
        return dataclasses.replace(REAL_FINE_TUNE(model, y, u, epochs=0, seed=0), cancelled=stop())

    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", slow)
    s = new_session(client, admin, fine_tune={"enabled": False})
    fill(client, clock, s["id"], admin)
    job = client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin).json()
    second = client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin)
    assert second.status_code == 409 and second.json()["error"] == "job_already_active"
    device = new_token(client, admin, "device", s["id"])
    assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=device).status_code == 403
    assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=admin).status_code == 200
    done = wait_job(client, job["id"], admin)
    assert done["status"] == "CANCELLED"
    again = client.post(f"/v1/jobs/{job['id']}/cancel", headers=admin)
    assert again.status_code == 409 and again.json()["error"] == "job_not_cancellable"
    assert client.get("/v1/jobs/job_missing", headers=admin).status_code == 404
    other = new_session(client, admin)
    assert (
        client.get(
            f"/v1/jobs/{job['id']}", headers=new_token(client, admin, "device", other["id"])
        ).status_code
        == 404
    )


def test_the_schedule_starts_one_job_per_slot(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(
        client, admin, fine_tune={"start_min": 0.5, "every_min": 0.5, "stop_min": 1.0, "window_min": 2}
    )
    for seq in range(16):  # 0 .. 1.5 min of session time
        clock.set(T0 + timedelta(seconds=6 * seq))
        post(client, s["id"], admin, [reading(seq, 70.0 + seq % 3)])
        client.app.state.ctx.jobs.wait_idle(60)
    jobs = client.get(f"/v1/sessions/{s['id']}/jobs", headers=admin).json()["items"]
    assert [(j["trigger"], j["slot_min"]) for j in jobs] == [("scheduled", 0.5), ("scheduled", 1.0)]
    assert [j["params"]["trigger_seq"] for j in jobs] == [5, 10]
    assert all(j["status"] == "SUCCEEDED" for j in jobs)  # too little data: rejected, not crashed


def test_ingest_continues_on_the_old_model_while_a_fine_tune_trains(
    client: TestClient, admin: dict[str, str], clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    release = threading.Event()
    training = threading.Event()

    def gated(*args: Any, **kwargs: Any) -> Any:
        training.set()
        release.wait(30)
        return dataclasses.replace(REAL_FINE_TUNE(*args, **kwargs), accepted=True)

    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", gated)
    s = new_session(client, admin, fine_tune={"enabled": False})
    fill(client, clock, s["id"], admin)
    job = client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin).json()
    assert training.wait(30)
    for seq in range(N_READINGS, N_READINGS + 3):  # the job holds no lock while it trains
        clock.set(T0 + timedelta(seconds=6 * seq))
        rec = post(client, s["id"], admin, [reading(seq, 72.0, 0.0)]).json()["recommendation"]
        assert rec["model_version"] == s["model_version"]
    assert client.get(f"/v1/jobs/{job['id']}", headers=admin).json()["status"] == "RUNNING"
    release.set()
    done = wait_job(client, job["id"], admin)
    clock.advance(6)
    rec = post(client, s["id"], admin, [reading(N_READINGS + 3, 72.0, 0.0)]).json()["recommendation"]
    assert rec["model_version"] == done["model_version_after"] != s["model_version"]
