"""The bedside client library against the real app, in process (TestClient and httpx.ASGITransport).

Uses the service's shared fixtures (tests/conftest.py): a fresh SQLite database and a manual clock
starting at ``T0``; the clock is moved to each reading's time so readings are fresh, not future.
"""

from __future__ import annotations

import asyncio
import csv
import io
import math
import time
from datetime import timedelta
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from clients.bedside import (
    AsyncBedsideClient,
    AuthenticationFailed,
    BedsideClient,
    Conflict,
    InvalidRequest,
    NotFound,
    PermissionDenied,
    ReadingIn,
)
from tests.conftest import T0

WINDOW = 20


def _reading(seq: int, map_mmhg: float, rate: float = 0.0) -> ReadingIn:
    return ReadingIn(seq, T0 + timedelta(seconds=6 * seq), map_mmhg, rate)


def _falling_map(seq: int) -> float:
    return 75.0 - 0.6 * seq  # drifts below the 60 mmHg floor near the end of the window


def _wobbly_map(seq: int, level: float) -> float:
    # A constant signal is flagged as a flat line (a stuck transducer) and never fed to the model.
    return level + 0.8 * math.sin(1.3 * seq)


@pytest.fixture
def bedside(client: TestClient, settings: Settings) -> BedsideClient:
    return BedsideClient(token=settings.admin_token_file.read_text().strip(), http_client=client)


def test_session_readings_recommendation_infusion_and_history(
    bedside: BedsideClient, clock: ManualClock
) -> None:
    session = bedside.create_session("bed 4", 40.0, controller="srbf", mode="advisory")
    assert session.status == "open" and session.last_seq is None and session.model_version

    clock.set(T0 + timedelta(seconds=6 * (WINDOW - 2)))
    warm = bedside.post_readings(session.id, [_reading(k, _falling_map(k)) for k in range(WINDOW - 1)])
    assert warm.warming_up and warm.recommendation is None
    assert warm.accepted == WINDOW - 1 and warm.readings_needed == 1 and warm.last_seq == WINDOW - 2

    clock.set(T0 + timedelta(seconds=6 * (WINDOW - 1)))
    last = _reading(WINDOW - 1, _falling_map(WINDOW - 1))
    result = bedside.post_readings(session.id, [last])
    rec = result.recommendation
    assert result.status == "ok" and rec is not None
    assert rec.after_seq == WINDOW - 1 and rec.session_id == session.id
    assert 0.0 <= rec.rate_ml_min <= session.u_max_ml_min
    assert rec.model_version == session.model_version and rec.controller == "sRBF-MPC"
    if not rec.fallback:
        assert len(rec.horizon) == 20 and rec.min_margin_mmhg is not None
        assert rec.band_mmhg is not None and rec.band_mmhg[0] < rec.band_mmhg[1]

    again = bedside.post_readings(session.id, [last])  # idempotent by seq: the original answer
    assert again.duplicates == 1 and again.accepted == 0
    assert again.recommendation is not None and again.recommendation.id == rec.id
    assert bedside.latest_recommendation(session.id).id == rec.id
    assert [r.id for r in bedside.list_recommendations(session.id, since_seq=-1).items] == [rec.id]

    infusion = bedside.record_infusion(session.id, rec.rate_ml_min, by="nurse b", recommendation_id=rec.id)
    assert infusion.recommendation_id == rec.id and infusion.by == "nurse b"
    assert infusion.rate_ml_min == pytest.approx(rec.rate_ml_min)

    history = bedside.history(session.id)
    assert history.session.id == session.id and history.session.last_seq == WINDOW - 1
    assert [r.seq for r in history.readings] == list(range(WINDOW))
    assert [r.id for r in history.recommendations] == [rec.id]
    assert [i.id for i in history.infusions] == [infusion.id]

    rows = list(csv.DictReader(io.StringIO(bedside.history_text(session.id, "csv"))))
    kinds = [row["record_type"] for row in rows]
    assert (
        kinds.count("reading") == WINDOW
        and kinds.count("recommendation") == 1
        and kinds.count("infusion") == 1
    )


def test_alarm_is_listed_and_acknowledged(bedside: BedsideClient, clock: ManualClock) -> None:
    session = bedside.create_session("bed 5", 40.0)
    clock.set(T0 + timedelta(seconds=6 * (WINDOW - 1)))
    bedside.post_readings(
        session.id, [_reading(k, _wobbly_map(k, 50.0)) for k in range(WINDOW)]
    )  # below the floor throughout
    alarms = bedside.list_alarms(session.id, active_only=True).items
    assert alarms, "MAP under the floor must raise an alarm"
    target = alarms[0]
    acked = bedside.acknowledge_alarm(target.id, by="dr. a", silence_min=5)
    assert acked.id == target.id and acked.acknowledged_by == "dr. a" and acked.acknowledged_at is not None
    audit_actions = [e.action for e in bedside.audit(session_id=session.id).items]
    assert "alarm.ack" in audit_actions


def test_service_errors_arrive_as_typed_exceptions(
    bedside: BedsideClient, client: TestClient, clock: ManualClock
) -> None:
    with pytest.raises(NotFound) as missing:
        bedside.get_session("ses_does_not_exist")
    assert missing.value.error == "not_found"

    with pytest.raises(InvalidRequest) as invalid:
        bedside.create_session("bed", 0.0)
    assert invalid.value.status_code == 422 and invalid.value.field is not None
    assert "weight_kg" in invalid.value.field

    session = bedside.create_session("bed 6", 40.0)
    bedside.post_readings(session.id, [_reading(0, 70.0)])
    with pytest.raises(Conflict) as conflict:
        bedside.post_readings(session.id, [_reading(0, 71.0)])  # same seq, other payload
    assert conflict.value.error == "seq_conflict"

    bedside.close_session(session.id)
    with pytest.raises(Conflict) as closed:
        bedside.post_readings(session.id, [_reading(1, 70.0)])
    assert closed.value.error == "session_closed"

    intruder = BedsideClient(token="not-a-token", http_client=TestClient(client.app))
    with pytest.raises(AuthenticationFailed):
        intruder.list_sessions()


def test_async_client_against_the_app_over_asgi_transport(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "var", compute_workers=1, job_workers=1, fine_tune_epochs_cap=1)
    clock = ManualClock(T0 + timedelta(seconds=6 * (WINDOW - 1)))
    app = create_app(settings, clock=clock)

    async def body() -> None:
        async with app.router.lifespan_context(app):
            token = settings.admin_token_file.read_text().strip()
            transport = httpx.ASGITransport(app=app)
            async with AsyncBedsideClient("http://app", token, transport=transport) as client:
                session = await client.create_session("bed 7", 38.0, controller="q")
                result = await client.post_readings(
                    session.id, [_reading(k, _wobbly_map(k, 68.0)) for k in range(WINDOW)]
                )
                assert result.status == "ok" and result.recommendation is not None
                assert result.recommendation.controller == "Q-MPC"
                page = await client.list_sessions(status="open")
                assert session.id in [s.id for s in page.items]
                history = await client.history(session.id)
                assert len(history.readings) == WINDOW and len(history.recommendations) == 1

    asyncio.run(body())


def test_jobs_tokens_mode_and_paging_routes(
    bedside: BedsideClient, client: TestClient, clock: ManualClock
) -> None:
    session = bedside.create_session("bed 8", 40.0, controller="q")
    n = 40
    clock.set(T0 + timedelta(seconds=6 * (n - 1)))
    bedside.post_readings(session.id, [_reading(k, _wobbly_map(k, 66.0), 10.0) for k in range(n)])

    job = bedside.request_fine_tune(session.id, epochs=1, window_min=3.0)
    assert job.session_id == session.id and job.status in ("PENDING", "RUNNING", "SUCCEEDED")
    for _ in range(600):  # the job runs in the service's worker thread
        job = bedside.get_job(job.id)
        if job.finished:
            break
        time.sleep(0.05)
    assert job.status == "SUCCEEDED", job.error
    assert "accepted" in job.result and job.id in [j.id for j in bedside.list_jobs(session.id)]
    versions = bedside.model_versions(session.id)
    assert versions and versions[0].version == session.model_version
    with pytest.raises(Conflict) as finished:
        bedside.cancel_job(job.id)
    assert finished.value.error == "job_not_cancellable"

    page = bedside.list_readings(session.id, since_seq=n - 6, limit=3)
    assert [r.seq for r in page.items] == [n - 5, n - 4, n - 3] and page.next_since_seq == n - 3

    changed = bedside.update_session(session.id, target_map_mmhg=75.0)
    assert changed.target_map_mmhg == 75.0
    switched = bedside.set_mode(session.id, "closed_loop", by="dr. a", reason="pump attached")
    assert switched.mode == "closed_loop"

    device = bedside.create_token("device", label="pump 3", session_id=session.id)
    assert device.role == "device" and device.token
    pump = BedsideClient(token=device.token, http_client=TestClient(client.app))
    assert pump.get_session(session.id).id == session.id
    with pytest.raises(PermissionDenied):
        pump.create_session("not allowed", 40.0)
    assert {"session.update", "session.mode", "fine_tune.request"} <= {
        e.action for e in bedside.audit(session_id=session.id).items
    }
