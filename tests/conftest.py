"""Shared fixtures for the service tests: an app on a fresh database with a manual clock.

The database is a fresh SQLite file; in modules marked ``both_backends`` every test that uses the
``settings`` (or ``database_url``) fixture runs twice, on SQLite and on PostgreSQL (tests/pg.py: a
database of its own per test, copied from a migrated template, dropped after).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, TypeVar

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from tests import pg

BACKENDS = ("sqlite", "postgresql")

T0 = datetime(2026, 12, 13, 9, 0, 0, tzinfo=UTC)
T = TypeVar("T")
# The watchdog's real-time period in tests: its checks run on the manual clock, so a short period only
# means a test waits milliseconds, not a second, for a pass (app.main.watch_once runs one directly).
TEST_WATCHDOG_PERIOD_S = 0.05


def iso(moment: datetime) -> str:
    return moment.isoformat().replace("+00:00", "Z")


def reading(
    seq: int, map_mmhg: float = 70.0, rate: float | None = 0.0, *, t0: datetime = T0, interval_s: float = 6.0
) -> dict[str, Any]:
    return {
        "seq": seq,
        "time": iso(t0 + timedelta(seconds=seq * interval_s)),
        "map_mmhg": map_mmhg,
        "delivered_rate_ml_min": rate,
    }


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "backend" in metafunc.fixturenames and metafunc.definition.get_closest_marker("both_backends"):
        metafunc.parametrize("backend", BACKENDS, indirect=True)


@pytest.fixture
def backend(request: pytest.FixtureRequest) -> str:
    """The database backend of this test: "sqlite" unless the module is marked both_backends."""
    return str(getattr(request, "param", "sqlite"))


@pytest.fixture(scope="session")
def pg_template() -> Iterator[pg.Template]:
    template = pg.Template.create()  # skips (or fails under RDSS_REQUIRE_POSTGRES=1) if PG does not answer
    yield template
    template.drop()


@pytest.fixture
def database_url(backend: str, request: pytest.FixtureRequest) -> Iterator[str | None]:
    """None for SQLite (the settings' default file in data_dir); a fresh PostgreSQL database's URL."""
    if backend == "sqlite":
        yield None
        return
    template: pg.Template = request.getfixturevalue("pg_template")
    with template.database() as url:
        yield url


@pytest.fixture
def settings(tmp_path: Path, database_url: str | None) -> Settings:
    return Settings(
        data_dir=tmp_path / "var",
        database_url=database_url,
        compute_workers=1,
        job_workers=1,
        fine_tune_epochs_cap=1,
        solve_timeout_s=120.0,
        watchdog_period_s=TEST_WATCHDOG_PERIOD_S,
    )


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock(T0)


@pytest.fixture
def client(settings: Settings, clock: ManualClock, backend: str) -> Iterator[TestClient]:
    with TestClient(create_app(settings, clock=clock)) as test_client:
        assert test_client.app.state.ctx.db.backend == backend
        yield test_client


@pytest.fixture
def admin(client: TestClient, settings: Settings) -> dict[str, str]:
    return bearer(settings.admin_token_file.read_text().strip())


def new_session(client: TestClient, headers: dict[str, str], **overrides: Any) -> dict[str, Any]:
    body = {"patient_label": "test bed", "weight_kg": 40.0, **overrides}
    response = client.post("/v1/sessions", json=body, headers=headers)
    assert response.status_code == 201, response.text
    return response.json()


def new_token(
    client: TestClient, admin: dict[str, str], role: str, session_id: str | None = None
) -> dict[str, str]:
    body: dict[str, Any] = {"role": role, "label": f"test {role}"}
    if session_id is not None:
        body["session_id"] = session_id
    response = client.post("/v1/tokens", json=body, headers=admin)
    assert response.status_code == 201, response.text
    return bearer(response.json()["token"])


def post(client: TestClient, session_id: str, headers: dict[str, str], readings: list[dict[str, Any]]) -> Any:
    return client.post(f"/v1/sessions/{session_id}/readings", json={"readings": readings}, headers=headers)


def wait_until(predicate: Callable[[], T], timeout_s: float = 10.0, interval_s: float = 0.02) -> T:
    """Poll ``predicate`` until it returns something truthy or ``timeout_s`` passes; its last value.

    For what happens on another thread (the watchdog, a fine-tune job, a server starting): the manual
    clock does not move by itself, so nothing here waits for time to pass, only for work to finish."""
    deadline = time.monotonic() + timeout_s
    value = predicate()
    while not value and time.monotonic() < deadline:
        time.sleep(interval_s)
        value = predicate()
    return value
