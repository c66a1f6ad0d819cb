"""Issue 12, item 17: database files 0600, no admin re-bootstrap after revoking every admin token, reads
of patient data audited, stored weights verified by sha256 when loaded, optional token expiry (HTTP + WS)."""

from __future__ import annotations

import os
import stat
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from tests.conftest import T0, bearer, iso, new_session, post, reading


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_database_and_wal_files_are_private(
    client: TestClient, admin: dict[str, str], settings: Settings
) -> None:
    old = os.umask(0o022)
    try:
        s = new_session(client, admin)
        assert post(client, s["id"], admin, [reading(0)]).status_code == 200
        db = settings.data_dir / "rdss.db"
        files = [db, db.with_name("rdss.db-wal"), db.with_name("rdss.db-shm")]
        assert all(f.exists() for f in files)
        assert {f.name: mode_of(f) for f in files} == {f.name: 0o600 for f in files}
    finally:
        os.umask(old)


def test_an_existing_world_readable_database_is_made_private(tmp_path: Path) -> None:
    from app.db.migrate import secure_sqlite_files

    db = tmp_path / "rdss.db"
    db.write_bytes(b"")
    os.chmod(db, 0o644)
    wal = tmp_path / "rdss.db-wal"
    wal.write_bytes(b"")
    os.chmod(wal, 0o644)
    secure_sqlite_files(f"sqlite:///{db}")
    assert mode_of(db) == 0o600 and mode_of(wal) == 0o600


def test_revoking_every_admin_token_survives_a_restart(settings: Settings, clock: ManualClock) -> None:
    with TestClient(create_app(settings, clock=clock)) as client:
        admin = bearer(settings.admin_token_file.read_text().strip())
        tokens = client.get("/v1/tokens", headers=admin).json()["items"]
        (admin_id,) = [t["id"] for t in tokens if t["role"] == "admin"]
        assert client.delete(f"/v1/tokens/{admin_id}", headers=admin).status_code == 204
    settings.admin_token_file.unlink()
    with TestClient(create_app(settings, clock=clock)) as client:
        assert not settings.admin_token_file.exists()  # no new admin token was created
        assert client.get("/v1/tokens", headers=admin).status_code == 401


def test_reads_of_patient_data_are_audited(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 19))
    assert post(client, s["id"], admin, [reading(i, 70.0 + i % 3) for i in range(20)]).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}/readings", headers=admin).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}/recommendations", headers=admin).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}/history", headers=admin).status_code == 200
    assert client.get(f"/v1/sessions/{s['id']}/history?format=csv", headers=admin).status_code == 200
    entries = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
    actions = [e["action"] for e in entries]
    assert actions.count("history.read") == 2
    assert "readings.read" in actions and "recommendations.read" in actions
    read = next(e for e in entries if e["action"] == "readings.read")
    assert read["actor"].startswith("token:") and read["details"]["count"] == 20


def test_weights_failing_their_sha256_are_refused_at_restore(settings: Settings, clock: ManualClock) -> None:
    with TestClient(create_app(settings, clock=clock)) as client:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(client, admin)
        assert post(client, s["id"], admin, [reading(0)]).status_code == 200
        with client.app.state.ctx.db.write() as db:
            db.connection().exec_driver_sql("UPDATE model_versions SET sha256 = ?", ("0" * 64,))
    with TestClient(create_app(settings, clock=clock)) as client:
        r = post(client, s["id"], admin, [reading(1)])
        assert r.status_code == 503 and r.json()["error"] == "model_integrity", r.text
        entries = client.get(f"/v1/audit?session_id={s['id']}", headers=admin).json()["items"]
        assert "model.integrity_failed" in [e["action"] for e in entries]
        other = new_session(client, admin)  # new sessions run on the verified shipped checkpoint
        assert post(client, other["id"], admin, [reading(0)]).status_code == 200


def test_token_expiry_is_enforced_on_http_and_websocket(
    client: TestClient, admin: dict[str, str], clock: ManualClock
) -> None:
    s = new_session(client, admin)
    past = client.post(
        "/v1/tokens", json={"role": "clinician", "expires_at": iso(T0 - timedelta(minutes=1))}, headers=admin
    )
    assert past.status_code == 422 and past.json()["field"] == "expires_at"
    created = client.post(
        "/v1/tokens",
        json={"role": "device", "session_id": s["id"], "expires_at": iso(T0 + timedelta(hours=1))},
        headers=admin,
    )
    assert created.status_code == 201 and created.json()["expires_at"] == iso(T0 + timedelta(hours=1))
    device = bearer(created.json()["token"])
    assert client.get(f"/v1/sessions/{s['id']}", headers=device).status_code == 200
    with client.websocket_connect(f"/v1/sessions/{s['id']}/stream") as ws:
        ws.send_json({"type": "auth", "token": created.json()["token"]})
        assert ws.receive_json()["type"] == "ready"
        clock.set(T0 + timedelta(hours=1, seconds=1))
        ws.send_json({"type": "reading", **reading(0)})
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 1008
    r = client.get(f"/v1/sessions/{s['id']}", headers=device)
    assert r.status_code == 401 and r.json()["detail"] == "token expired"
