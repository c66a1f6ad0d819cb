"""Issue 12, item 15: admission limits (per token, global, failed authentications, session creation, open
sessions per token) answer 429 with Retry-After; the defaults are generous (the other tests never hit them)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from tests.conftest import bearer, new_token


@contextmanager
def app_with(tmp_path: Path, **limits: Any) -> Iterator[tuple[TestClient, dict[str, str]]]:
    settings = Settings(data_dir=tmp_path / "var", compute_workers=1, **limits)
    with TestClient(create_app(settings)) as client:
        yield client, bearer(settings.admin_token_file.read_text().strip())


def assert_429(response: Any, code: str = "rate_limited") -> None:
    assert response.status_code == 429, response.text
    assert response.json()["error"] == code and response.json()["field"] is None
    assert int(response.headers["Retry-After"]) >= 1


def test_per_token_rate_limit(tmp_path: Path) -> None:
    with app_with(tmp_path, rate_limit_token_per_s=0.01, rate_limit_token_burst=5) as (client, admin):
        other = new_token(client, admin, "clinician")  # admin: 1 request
        statuses = [client.get("/v1/sessions", headers=admin).status_code for _ in range(4)]
        assert statuses == [200, 200, 200, 200]
        assert_429(client.get("/v1/sessions", headers=admin))
        assert client.get("/v1/sessions", headers=other).status_code == 200  # another token is not held up


def test_global_rate_limit(tmp_path: Path) -> None:
    with app_with(tmp_path, rate_limit_global_per_s=0.01, rate_limit_global_burst=3) as (client, admin):
        for _ in range(3):
            assert client.get("/v1/sessions", headers=admin).status_code == 200
        assert_429(client.get("/v1/sessions", headers=admin))
        assert client.get("/healthz").status_code == 200  # health is not admission-limited


def test_failed_authentications_are_limited_per_address(tmp_path: Path) -> None:
    with app_with(tmp_path, failed_auth_per_min=3) as (client, _admin):
        for _ in range(3):
            assert client.get("/v1/sessions", headers=bearer("guess")).status_code == 401
        assert_429(client.get("/v1/sessions", headers=bearer("guess")))
        assert_429(client.get("/v1/sessions"))  # no token at all counts as a failure too


def test_session_creation_rate_and_open_session_cap(tmp_path: Path) -> None:
    body = {"patient_label": "bed", "weight_kg": 40}
    with app_with(tmp_path, sessions_per_token_per_min=3) as (client, admin):
        for _ in range(3):
            assert client.post("/v1/sessions", json=body, headers=admin).status_code == 201
        assert_429(client.post("/v1/sessions", json=body, headers=admin))
    with app_with(tmp_path / "b", max_open_sessions_per_token=2) as (client, admin):
        first = client.post("/v1/sessions", json=body, headers=admin).json()
        assert client.post("/v1/sessions", json=body, headers=admin).status_code == 201
        assert_429(client.post("/v1/sessions", json=body, headers=admin), "too_many_open_sessions")
        assert client.post(f"/v1/sessions/{first['id']}/close", headers=admin).status_code == 200
        assert client.post("/v1/sessions", json=body, headers=admin).status_code == 201
