"""Apply the Alembic migrations programmatically (`python -m app migrate`, start-up of `serve`, tests)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy.engine import make_url

_REPO_ROOT = Path(__file__).resolve().parents[2]


def alembic_config(database_url: str) -> Config:
    config = Config(str(_REPO_ROOT / "alembic.ini"))
    config.set_main_option("script_location", str(_REPO_ROOT / "migrations"))
    config.attributes["database_url"] = database_url
    return config


# pg_advisory_xact_lock key: instances starting together on one PostgreSQL database migrate one at a
# time (the second finds the schema at head and does nothing); any 64-bit constant unique to the app.
MIGRATION_LOCK_KEY = 0x5244_5353_0001  # "RDSS" 1


def upgrade(database_url: str, revision: str = "head") -> None:
    secure_sqlite_files(database_url)
    config = alembic_config(database_url)
    if not make_url(database_url).get_backend_name().startswith("postgres"):
        command.upgrade(config, revision)
        return
    from sqlalchemy import text

    from app.db.engine import make_engine

    engine = make_engine(database_url, pool_size=1, max_overflow=0)
    try:
        # One transaction: the lock, then every migration (PostgreSQL DDL is transactional), one commit.
        with engine.begin() as conn:
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
            config.attributes["connection"] = conn
            command.upgrade(config, revision)
    finally:
        engine.dispose()


def sqlite_path(database_url: str) -> Path | None:
    """The file of a file-backed SQLite URL, else None (in-memory, other databases)."""
    url = make_url(database_url)
    if not url.drivername.startswith("sqlite") or not url.database or url.database == ":memory:":
        return None
    if "mode=memory" in str(url.query.get("mode", "")):
        return None
    return Path(url.database)


def secure_sqlite_files(database_url: str) -> None:
    """Patient data is readable by the service's user only: the database file is created 0600 (SQLite
    gives its -wal and -shm files the main file's mode), and files left 0644 by older versions are fixed."""
    path = sqlite_path(database_url)
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))
    for file in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        if file.exists() and stat.S_IMODE(file.stat().st_mode) & 0o077:
            os.chmod(file, 0o600)


def downgrade(database_url: str, revision: str = "base") -> None:
    command.downgrade(alembic_config(database_url), revision)
