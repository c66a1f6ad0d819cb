"""SQLAlchemy engine for the two supported backends: SQLite (the embedded default) and PostgreSQL.

SQLite done right: WAL, foreign keys, busy timeout, BEGIN IMMEDIATE for writers. SQLite has one writer
at a time. Writers of this process queue on an in-process lock instead of on SQLite's busy wait (which
gives up after ``busy_timeout`` and polls with sleeps); the busy timeout is left for other processes
(the CLI, migrations). The pool holds a connection for every request thread (anyio's default limiter is
40) plus the watchdog, job and stream threads, so none waits for one.

PostgreSQL (``postgresql+psycopg://...``; a bare ``postgresql://`` is taken to mean psycopg 3): none of
the SQLite pieces apply. Writers run concurrently (READ COMMITTED); what must not race between writers
or between service instances (a session's readings, claiming a job) takes row locks in
``app.db.repositories``. The pool is a bounded QueuePool with pre-ping and recycling; every connection
runs with ``TimeZone=UTC`` (the tables store naive UTC, see ``app.db.tables.UTCDateTime``) and a
``lock_timeout`` (PG_LOCK_TIMEOUT_MS).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from app import jsonsafe
from app.observability.metrics import DB_COMMIT_SECONDS, DB_LOCK_WAIT_SECONDS

_IMMEDIATE = "rdss_immediate"
POOL_SIZE = 48
POOL_OVERFLOW = 32
# PostgreSQL: connections are a server-wide budget (max_connections, 100 by default) shared by every
# instance, so few are kept open; the overflow still covers every request thread at a peak.
PG_POOL_SIZE = 10
PG_POOL_OVERFLOW = 40
PG_POOL_TIMEOUT_S = 30.0
PG_POOL_RECYCLE_S = 1800
# A writer waits at most this long for a row (or the migration lock) another transaction holds, then
# fails, instead of hanging a request thread behind a stuck instance; every transaction here is short.
PG_LOCK_TIMEOUT_MS = 15000


def backend(url: str) -> str:
    """``"sqlite"`` or ``"postgresql"``; any other database is refused (the service is tested on these two)."""
    name = make_url(url).get_backend_name()
    if name not in ("sqlite", "postgresql"):
        raise ValueError(f"unsupported database {name!r}: use sqlite:///... or postgresql+psycopg://...")
    return name


def normalize_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 (the driver this project installs)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def make_engine(
    url: str,
    *,
    busy_timeout_ms: int = 5000,
    pool_size: int = PG_POOL_SIZE,
    max_overflow: int = PG_POOL_OVERFLOW,
) -> Engine:
    """An engine for ``url``; ``busy_timeout_ms`` applies to SQLite only, ``pool_size``/``max_overflow``
    to PostgreSQL only (SQLite keeps POOL_SIZE/POOL_OVERFLOW, see the module docstring)."""
    url = normalize_url(url)
    if backend(url) == "postgresql":
        return _make_postgres_engine(url, pool_size=pool_size, max_overflow=max_overflow)
    connect_args: dict[str, Any] = {"check_same_thread": False}
    pool_args: dict[str, Any] = {}
    if not (url in ("sqlite://", "sqlite:///:memory:") or "mode=memory" in url):
        pool_args = {"pool_size": POOL_SIZE, "max_overflow": POOL_OVERFLOW}
    engine = create_engine(
        url,
        connect_args=connect_args,
        pool_pre_ping=False,
        # JSON columns never store NaN/inf (they become null) and never hand them back.
        json_serializer=jsonsafe.dumps,
        json_deserializer=jsonsafe.loads,
        **pool_args,
    )
    _install_sqlite_pragmas(engine, busy_timeout_ms)
    return engine


def _make_postgres_engine(url: str, *, pool_size: int, max_overflow: int) -> Engine:
    return create_engine(
        url,
        connect_args={
            "options": f"-c TimeZone=UTC -c lock_timeout={PG_LOCK_TIMEOUT_MS}",
            "application_name": "rdss",
        },
        pool_size=pool_size,
        max_overflow=max_overflow,
        pool_timeout=PG_POOL_TIMEOUT_S,
        pool_recycle=PG_POOL_RECYCLE_S,
        pool_pre_ping=True,  # a connection the server (or a failover) closed is replaced, not handed out
        pool_use_lifo=True,  # idle connections beyond the busy few can time out on the server side
        json_serializer=jsonsafe.dumps,
        json_deserializer=jsonsafe.loads,
    )


def _install_sqlite_pragmas(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # Let SQLAlchemy emit BEGIN itself so writers can ask for BEGIN IMMEDIATE (pysqlite would defer).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        # FULL: a committed transaction survives a kill -9 and a power cut.
        cur.execute("PRAGMA synchronous=FULL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get(_IMMEDIATE, False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


class Database:
    """Owns the engine; hands out short ORM sessions, one transaction each."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.backend = engine.dialect.name
        # SQLite only (one writer at a time): re-entrant so a (mistaken) nested writer fails as before
        # (busy timeout) instead of deadlocking. PostgreSQL writers do not queue in the process.
        self._write_lock: contextlib.AbstractContextManager[Any] = (
            threading.RLock() if self.backend == "sqlite" else contextlib.nullcontext()
        )

    @contextmanager
    def read(self) -> Iterator[Session]:
        with Session(self.engine, expire_on_commit=False) as session, session.begin():
            yield session

    @contextmanager
    def connection(self) -> Iterator[Connection]:
        """A plain connection for one small Core read (no ORM session: the hot path's freshness check)."""
        with self.engine.connect() as conn:
            yield conn

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A writer transaction (BEGIN IMMEDIATE on SQLite: takes the write lock up front, no upgrade deadlock).

        SQLite: writers of this process run one at a time; the commit happens before the lock is released.
        PostgreSQL: a plain READ COMMITTED transaction; writers run concurrently.
        """
        waiting = time.perf_counter()
        with self._write_lock, self.engine.connect() as conn:
            DB_LOCK_WAIT_SECONDS.observe(time.perf_counter() - waiting)
            conn.execution_options(**{_IMMEDIATE: True})
            with Session(bind=conn, expire_on_commit=False) as session:
                session.begin()
                try:
                    yield session
                except BaseException:
                    session.rollback()
                    raise
                committing = time.perf_counter()
                session.commit()
                DB_COMMIT_SECONDS.observe(time.perf_counter() - committing)

    def dispose(self) -> None:
        self.engine.dispose()
