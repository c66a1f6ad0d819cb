"""schemathesis against the app's own OpenAPI: no server errors, responses match the documented schemas.

Bounded for CI: a few generated examples per operation, one app for the whole module."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.main import create_app
from app.settings import Settings

_DATA = Path(tempfile.mkdtemp(prefix="rdss-schemathesis-"))
APP = create_app(
    Settings(data_dir=_DATA / "var", compute_workers=1, fine_tune_epochs_cap=1, solve_timeout_s=60)
)
schema = schemathesis.openapi.from_dict(APP.openapi())
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[TestClient, dict[str, str]]]:
    with TestClient(APP) as client:
        token = (_DATA / "var" / "admin-token").read_text().strip()
        session = client.post(
            "/v1/sessions",
            json={"patient_label": "schemathesis", "weight_kg": 40},
            headers={"Authorization": f"Bearer {token}"},
        )
        assert session.status_code == 201
        yield client, {"Authorization": f"Bearer {token}"}


@schema.parametrize()
@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_api_conforms_to_its_schema(case: Any, served: tuple[TestClient, dict[str, str]]) -> None:
    client, admin = served
    kwargs = case.as_transport_kwargs(base_url="http://testserver", headers=admin)
    method, url = kwargs.pop("method"), kwargs.pop("url")
    body: dict[str, Any] = {}
    if "json" in kwargs:
        body["json"] = kwargs["json"]
    if kwargs.get("data") is not None:
        body["content"] = kwargs["data"]
    response = client.request(
        method,
        url,
        headers=kwargs.get("headers"),
        params=kwargs.get("params"),
        cookies=kwargs.get("cookies"),
        **body,
    )
    case.validate_response(response, checks=CHECKS)
