"""A restart restores every open session with its fine-tuned model version and recent window, and marks
jobs that were running as failed."""

from __future__ import annotations

import pytest
import torch
from fastapi.testclient import TestClient

import models.ssm.fine_tune
from app.db.tables import JobRow
from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from tests.conftest import bearer, new_session, post, reading
from tests.test_api_jobs import N_READINGS, fill, forced, wait_job

pytestmark = pytest.mark.both_backends  # SQLite and PostgreSQL (tests/conftest.py)


def test_a_fine_tuned_session_comes_back_with_its_version(
    settings: Settings, clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(models.ssm.fine_tune, "fine_tune_transition", forced(True))
    with TestClient(create_app(settings, clock=clock)) as client:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(client, admin, fine_tune={"enabled": False})
        fill(client, clock, s["id"], admin)
        job = wait_job(
            client, client.post(f"/v1/sessions/{s['id']}/fine-tunes", headers=admin).json()["id"], admin
        )
        version = job["model_version_after"]
        assert version and job["status"] == "SUCCEEDED"
        live = {
            k: v.clone() for k, v in client.app.state.ctx.registry.get(s["id"]).model.state_dict().items()
        }
        with client.app.state.ctx.db.write() as db:  # a job that "was running" when the process died
            db.add(
                JobRow(
                    id="job_interrupted",
                    session_id=s["id"],
                    kind="fine_tune",
                    trigger="on_demand",
                    status="RUNNING",
                    created_at=clock.now(),
                    params={},
                    model_version_before=version,
                )
            )

    clock.advance(6)
    with TestClient(create_app(settings, clock=clock)) as client:
        session = client.get(f"/v1/sessions/{s['id']}", headers=admin).json()
        assert session["model_version"] == version and session["last_seq"] == N_READINGS - 1
        restored = client.app.state.ctx.registry.get(s["id"]).model.state_dict()
        assert all(torch.equal(live[k], restored[k]) for k in live)
        # the recent window came back: the next reading is answered at once, by the fine-tuned model
        body = post(client, s["id"], admin, [reading(N_READINGS, 71.0, 0.0)]).json()
        assert body["status"] == "ok" and body["recommendation"]["model_version"] == version
        interrupted = client.get("/v1/jobs/job_interrupted", headers=admin).json()
        assert interrupted["status"] == "FAILED" and "server stopped" in interrupted["error"]
        # a closed session does not come back to life
        client.post(f"/v1/sessions/{s['id']}/close", headers=admin)
    clock.advance(6)
    with TestClient(create_app(settings, clock=clock)) as client:
        assert client.app.state.ctx.registry.get(s["id"]) is None
        assert post(client, s["id"], admin, [reading(N_READINGS + 1)]).status_code == 409
