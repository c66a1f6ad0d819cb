"""SQLAlchemy engine with SQLite done right: WAL, foreign keys, busy timeout, BEGIN IMMEDIATE for writers.

SQLite has one writer at a time. Writers of this process queue on an in-process lock instead of on
SQLite's busy wait (which gives up after ``busy_timeout`` and polls with sleeps); the busy timeout is
left for other processes (the CLI, migrations). The pool holds a connection for every request thread
(anyio's default limiter is 40) plus the watchdog, job and stream threads, so none waits for one.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session

from app import jsonsafe
from app.observability.metrics import DB_COMMIT_SECONDS, DB_LOCK_WAIT_SECONDS

_IMMEDIATE = "rdss_immediate"
POOL_SIZE = 48
POOL_OVERFLOW = 32


def make_engine(url: str, *, busy_timeout_ms: int = 5000) -> Engine:
    is_sqlite = url.startswith("sqlite")
    connect_args: dict[str, Any] = {"check_same_thread": False} if is_sqlite else {}
    pool_args: dict[str, Any] = {}
    if not (is_sqlite and (url in ("sqlite://", "sqlite:///:memory:") or "mode=memory" in url)):
        pool_args = {"pool_size": POOL_SIZE, "max_overflow": POOL_OVERFLOW}
    engine = create_engine(
        url,
        connect_args=connect_args,
        pool_pre_ping=not is_sqlite,
        # JSON columns never store NaN/inf (they become null) and never hand them back.
        json_serializer=jsonsafe.dumps,
        json_deserializer=jsonsafe.loads,
        **pool_args,
    )
    if is_sqlite:
        _install_sqlite_pragmas(engine, busy_timeout_ms)
    return engine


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
        # Re-entrant so a (mistaken) nested writer fails as before (busy timeout) instead of deadlocking.
        self._write_lock = threading.RLock()

    @contextmanager
    def read(self) -> Iterator[Session]:
        with Session(self.engine, expire_on_commit=False) as session, session.begin():
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A writer transaction (BEGIN IMMEDIATE on SQLite: takes the write lock up front, no upgrade deadlock).

        Writers of this process run one at a time; the commit happens before the lock is released.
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
