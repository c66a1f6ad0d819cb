"""Health, tokens, the error shape, OpenAPI examples, the CLI and the documented settings table."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

from fastapi.testclient import TestClient

from app.settings import Settings, settings_table_markdown
from tests.conftest import bearer, new_session

REPO = Path(__file__).resolve().parents[1]


def test_health_and_readiness(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok", "database": None, "model_version": None}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["model_version"].startswith("uvae-ssm-")


def test_bootstrap_admin_token_file_is_private(client: TestClient, settings: Settings) -> None:
    mode = stat.S_IMODE(os.stat(settings.admin_token_file).st_mode)
    assert mode == 0o600


def test_tokens_are_created_listed_revoked_and_stored_hashed(
    client: TestClient, admin: dict[str, str]
) -> None:
    r = client.post("/v1/tokens", json={"role": "clinician", "label": "ward"}, headers=admin)
    assert r.status_code == 201
    created = r.json()
    raw = created.pop("token")
    listed = client.get("/v1/tokens", headers=admin).json()["items"]
    assert created in listed and all("token" not in t for t in listed)
    with client.app.state.ctx.db.read() as db:
        from app.db.tables import TokenRow

        stored = db.get(TokenRow, created["id"])
        assert stored is not None and raw not in stored.token_hash and len(stored.token_hash) == 64
    assert client.get("/v1/sessions", headers=bearer(raw)).status_code == 200
    assert client.get("/v1/tokens", headers=bearer(raw)).status_code == 403
    assert client.delete(f"/v1/tokens/{created['id']}", headers=admin).status_code == 204
    assert client.get("/v1/sessions", headers=bearer(raw)).status_code == 401
    device = client.post("/v1/tokens", json={"role": "device"}, headers=admin)
    assert device.status_code == 422 and device.json()["field"] == "session_id"
    assert client.post("/v1/tokens", json={"role": "root"}, headers=admin).status_code == 422


def test_unknown_routes_and_methods_use_the_error_shape(client: TestClient, admin: dict[str, str]) -> None:
    r = client.get("/v1/nothing", headers=admin)
    assert r.status_code == 404 and set(r.json()) == {"error", "detail", "field"}
    r = client.delete("/v1/sessions", headers=admin)
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed"
    s = new_session(client, admin)
    r = client.get(f"/v1/sessions/{s['id']}/recommendations?since_seq=abc", headers=admin)
    assert r.status_code == 422 and r.json()["field"] == "since_seq"


def test_openapi_documents_examples_and_errors(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    for name in ("SessionCreate", "ReadingBatch", "InfusionIn", "AlarmAck", "ModeChange", "TokenCreate"):
        assert schemas[name].get("examples"), name
        assert schemas[name].get("additionalProperties") is False, name
    from app.schemas.admin import AlarmOut
    from app.schemas.jobs import JobOut
    from app.schemas.readings import IngestOut
    from app.schemas.recommendations import RecommendationOut
    from app.schemas.sessions import SessionOut

    for model in (SessionOut, IngestOut, RecommendationOut, JobOut, AlarmOut):
        assert schemas[model.__name__]["examples"], model.__name__
        model.model_validate(model.model_json_schema()["examples"][0])  # every response example is valid
    post_readings = spec["paths"]["/v1/sessions/{session_id}/readings"]["post"]
    assert {"401", "404", "409", "422"} <= set(post_readings["responses"])


def test_the_settings_table_in_docs_is_current() -> None:
    doc = (REPO / "docs" / "API.md").read_text()
    assert settings_table_markdown() in doc
    for name, field in Settings.model_fields.items():
        assert field.description, name


def test_cli_creates_tokens_and_fails_cleanly(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from app.__main__ import cli

    runner, env = CliRunner(), {"RDSS_DATA_DIR": str(tmp_path / "var")}
    ok = runner.invoke(cli, ["tokens", "create", "--role", "clinician"], env=env)
    assert ok.exit_code == 0 and len(ok.stdout.strip()) >= 40, ok.output
    bad = runner.invoke(cli, ["tokens", "create", "--role", "root"], env=env)
    assert bad.exit_code == 2 and "error: --role must be one of" in bad.output
    unbound = runner.invoke(cli, ["tokens", "create", "--role", "device"], env=env)
    assert unbound.exit_code == 2 and "session" in unbound.output and unbound.exception is not None
    assert isinstance(unbound.exception, SystemExit)  # a clean exit, not a traceback


def test_python_m_app_runs(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "app", "migrate"],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "RDSS_DATA_DIR": str(tmp_path / "var")},
        timeout=120,
    )
    assert out.returncode == 0 and "is at head" in out.stdout, out.stderr
