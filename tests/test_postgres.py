"""The PostgreSQL backend itself: migrations up and down on an empty database, the migrated schema equal
to the tables, the audit log append-only, column types round-tripping (UTC datetimes, booleans, JSON
without NaN), the engine's pool and settings. Skipped with the reason when PostgreSQL does not answer
(a failure under RDSS_REQUIRE_POSTGRES=1, as in CI)."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from pydantic import ValidationError
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import DatabaseError
from sqlalchemy.pool import QueuePool

from app.db.engine import Database, backend, make_engine, normalize_url
from app.db.migrate import downgrade, upgrade
from app.db.tables import AuditRow, Base, ModelVersionRow
from app.settings import Settings
from tests import pg


def test_migrations_upgrade_match_the_tables_and_downgrade_empties() -> None:
    with pg.empty_database() as url:
        upgrade(url)
        engine = make_engine(url)
        with engine.connect() as conn:
            diff = compare_metadata(
                MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata
            )
            assert diff == [], diff
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0006"
            assert conn.execute(text("SHOW TimeZone")).scalar() == "UTC"
        tables = set(inspect(engine).get_table_names())
        assert tables == set(Base.metadata.tables) | {"alembic_version"}
        columns = {c["name"]: c for c in inspect(engine).get_columns("readings")}
        assert str(columns["used_by_model"]["type"]) == "BOOLEAN"
        assert columns["id"]["autoincrement"] and "nextval" in str(columns["id"]["default"])
        sessions = {c["name"]: c for c in inspect(engine).get_columns("sessions")}
        assert "tracking" in str(sessions["cost_mode"]["default"])  # 0003's server default
        assert str(sessions["revision"]["default"]) == "0" and not sessions["revision"]["nullable"]  # 0005
        for revision in ("0005", "0004", "0003", "0002", "0001"):  # one step at a time, each one clean
            downgrade(url, revision)
        downgrade(url)
        assert set(inspect(engine).get_table_names()) == {"alembic_version"}
        with engine.connect() as conn:
            assert (
                conn.execute(text("SELECT count(*) FROM pg_proc WHERE proname LIKE 'audit_log%'")).scalar()
                == 0
            )
        upgrade(url)  # and back up again
        assert set(inspect(engine).get_table_names()) >= set(Base.metadata.tables)
        engine.dispose()


def test_the_audit_log_is_append_only() -> None:
    with pg.empty_database() as url:
        upgrade(url)
        engine = make_engine(url)
        with engine.begin() as conn:
            conn.execute(
                text("INSERT INTO audit_log (at, actor, action, details) VALUES (now(), 'x', 'y', '{}')")
            )
        for statement in ("UPDATE audit_log SET actor = 'z'", "DELETE FROM audit_log", "TRUNCATE audit_log"):
            with pytest.raises(DatabaseError, match="append-only"), engine.begin() as conn:
                conn.execute(text(statement))
        with engine.connect() as conn:
            assert conn.execute(text("SELECT actor FROM audit_log")).scalars().all() == ["x"]
        engine.dispose()


def test_types_round_trip() -> None:
    with pg.empty_database() as url:
        upgrade(url)
        db = Database(make_engine(url))
        moment = datetime(2026, 12, 13, 9, 0, 0, 123456, tzinfo=UTC)
        with db.write() as s:
            s.add(
                ModelVersionRow(
                    id="mv",
                    session_id=None,
                    version="v",
                    parent_id=None,
                    source="shipped",
                    job_id=None,
                    created_at=moment,
                    metrics={"rmse": math.nan, "ok": True, "nested": [1.5, math.inf]},
                    sha256="0" * 64,
                    weights=b"\x00\x01binary\xff",
                )
            )
            s.add(
                AuditRow(
                    at=moment,
                    actor="a",
                    token_id=None,
                    action="x",
                    session_id=None,
                    model_version=None,
                    details={},
                )
            )
        with db.read() as s:
            row = s.get(ModelVersionRow, "mv")
            assert row is not None
            assert row.created_at == moment and row.created_at.tzinfo is not None
            assert row.metrics == {"rmse": None, "ok": True, "nested": [1.5, None]}  # never NaN/inf
            assert row.weights == b"\x00\x01binary\xff"
            audit_id = s.scalar(select(AuditRow.id))
            assert isinstance(audit_id, int) and audit_id >= 1  # a sequence, as on SQLite
        db.dispose()


def test_the_engine_uses_a_bounded_pool_and_no_sqlite_pieces() -> None:
    pg.require_server()
    engine = make_engine(pg.server_url(), pool_size=3, max_overflow=2)
    assert isinstance(engine.pool, QueuePool)
    assert engine.pool.size() == 3 and engine.pool._max_overflow == 2  # type: ignore[attr-defined]
    assert Database(engine).backend == "postgresql"
    with engine.connect() as conn:
        assert conn.execute(text("SELECT current_setting('application_name')")).scalar() == "rdss"
        assert conn.execute(text("SHOW lock_timeout")).scalar() == "15s"
    engine.dispose()


def test_an_idle_connection_the_server_closed_is_replaced_and_a_busy_one_is_not_pinged(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Connections idle past PG_PING_AFTER_IDLE_S are pinged at checkout: one the server terminated is
    replaced, not handed out. One in use a moment ago goes out without a ping (the hot path's saving):
    if the server closed it meanwhile, that statement fails as a disconnect and the pool starts afresh."""
    import time

    from sqlalchemy.exc import DBAPIError

    import app.db.engine as engine_module

    pg.require_server()
    killer = make_engine(pg.server_url())

    def terminate(pid: int) -> None:
        with killer.connect() as other:
            other.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
            other.commit()

    def backend_pid(engine: Any) -> int:
        with engine.connect() as conn:
            return int(conn.execute(text("SELECT pg_backend_pid()")).scalar_one())

    busy = make_engine(pg.server_url(), pool_size=1, max_overflow=0)  # the default idle limit (2 s)
    terminate(backend_pid(busy))
    with pytest.raises(DBAPIError) as failed, busy.connect() as conn:
        conn.execute(text("SELECT 1"))
    assert failed.value.connection_invalidated
    assert backend_pid(busy) > 0  # the next checkout connects afresh
    busy.dispose()

    monkeypatch.setattr(engine_module, "PG_PING_AFTER_IDLE_S", 0.05)
    idle = make_engine(pg.server_url(), pool_size=1, max_overflow=0)
    victim = backend_pid(idle)
    assert backend_pid(idle) == victim  # reused
    terminate(victim)
    time.sleep(0.2)
    assert backend_pid(idle) != victim  # pinged, replaced: no error reached the caller
    idle.dispose()
    killer.dispose()


def test_urls_and_settings() -> None:
    assert normalize_url("postgresql://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalize_url("postgres://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalize_url("sqlite:///x.db") == "sqlite:///x.db"
    assert backend("postgresql+psycopg://u@h/db") == "postgresql"
    with pytest.raises(ValueError, match="unsupported database"):
        backend("mysql+pymysql://u@h/db")
    assert (
        Settings(database_url="postgresql+psycopg://u@h/db").resolved_database_url().startswith("postgresql")
    )
    with pytest.raises(ValidationError, match="sqlite"):
        Settings(database_url="mysql://u@h/db")


def test_instances_starting_together_migrate_once_and_store_the_shipped_version_once() -> None:
    import threading

    from app.db import repositories as repo

    with pg.empty_database() as url:
        errors: list[BaseException] = []
        start = threading.Barrier(3)

        def instance() -> None:
            start.wait()
            try:
                upgrade(url)
                db = Database(make_engine(url))
                with db.write() as s:
                    row = ModelVersionRow(
                        id=f"mv_{threading.get_ident()}",
                        session_id=None,
                        version="shipped",
                        parent_id=None,
                        source="shipped",
                        job_id=None,
                        created_at=datetime.now(UTC),
                        metrics={},
                        sha256="0" * 64,
                        weights=None,
                    )
                    repo.add_model_version_once(s, row)
                db.dispose()
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=instance) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert errors == []
        engine = make_engine(url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == ["0006"]
            assert conn.execute(text("SELECT count(*) FROM model_versions")).scalar() == 1
        engine.dispose()
