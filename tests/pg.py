"""PostgreSQL for the test matrix: is it there, a migrated template database, a fresh copy per test.

``RDSS_TEST_POSTGRES_URL`` (default postgresql+psycopg://postgres@127.0.0.1:5432/test) names a server and
a database to connect to for CREATE/DROP DATABASE. When the server does not answer, the PostgreSQL
variants are skipped with the reason, unless ``RDSS_REQUIRE_POSTGRES=1`` (CI), where they fail.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

DEFAULT_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PREFIX = "rdss_pytest"


def server_url() -> str:
    return os.environ.get("RDSS_TEST_POSTGRES_URL") or DEFAULT_URL


def required() -> bool:
    return os.environ.get("RDSS_REQUIRE_POSTGRES", "") not in ("", "0")


def _admin_engine() -> Engine:
    return create_engine(server_url(), poolclass=NullPool, isolation_level="AUTOCOMMIT")


@cache
def unavailable_reason() -> str | None:
    """None when the server answers, else why not."""
    try:
        engine = _admin_engine()
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as exc:
        return f"PostgreSQL at {make_url(server_url()).render_as_string()} does not answer: {exc}"[:400]
    return None


def require_server() -> None:
    """Skip (or fail, under RDSS_REQUIRE_POSTGRES=1) when PostgreSQL does not answer."""
    reason = unavailable_reason()
    if reason is None:
        return
    if required():
        pytest.fail(f"RDSS_REQUIRE_POSTGRES=1 but {reason}", pytrace=False)
    pytest.skip(f"{reason} (set RDSS_TEST_POSTGRES_URL; RDSS_REQUIRE_POSTGRES=1 makes this a failure)")


def url_for(database: str) -> str:
    return make_url(server_url()).set(database=database).render_as_string(hide_password=False)


def _worker() -> str:
    return os.environ.get("PYTEST_XDIST_WORKER", "main")


@dataclass
class Template:
    """A database migrated to head once per test session; each test gets a copy (CREATE ... TEMPLATE)."""

    name: str

    @classmethod
    def create(cls) -> Template:
        require_server()
        from app.db.migrate import upgrade

        name = f"{PREFIX}_tmpl_{os.getpid()}_{_worker()}"
        engine = _admin_engine()
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        engine.dispose()
        upgrade(url_for(name))  # the migrations under test, not metadata.create_all
        return cls(name)

    @contextlib.contextmanager
    def database(self) -> Iterator[str]:
        """A fresh database copied from the template; dropped (connections and all) afterwards."""
        name = f"{PREFIX}_{uuid.uuid4().hex[:12]}"
        engine = _admin_engine()
        try:
            with engine.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{self.name}"'))
            yield url_for(name)
        finally:
            with engine.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            engine.dispose()

    def drop(self) -> None:
        engine = _admin_engine()
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)'))
        engine.dispose()


@contextlib.contextmanager
def empty_database() -> Iterator[str]:
    """A fresh, empty database (for the migration tests); dropped afterwards."""
    require_server()
    name = f"{PREFIX}_empty_{uuid.uuid4().hex[:12]}"
    engine = _admin_engine()
    try:
        with engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        yield url_for(name)
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()
