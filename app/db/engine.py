"""SQLAlchemy engine for the two supported backends: SQLite (the embedded default) and PostgreSQL.

SQLite done right: WAL, foreign keys, busy timeout, BEGIN IMMEDIATE for writers. SQLite has one writer
at a time. Writers of this process queue on an in-process lock, and the service's processes (the
workers of ``serve --workers N``) on an exclusive ``flock`` of ``<database>-writer.lock``, instead of on
SQLite's busy wait (which polls with sleeps of 1 to 100 ms and gives up after ``busy_timeout``): a
kernel lock wakes the next writer the moment the last one commits. The busy timeout is left for
processes that do not take the file lock (the CLI, migrations). The pool holds a connection for every
request thread (anyio's default limiter is 40) plus the watchdog, job and stream threads, so none waits
for one.

Group commit (``Database.write_grouped``): the hot path's writers (one per ingested batch) hand their
work to whichever of them holds the write lock; it runs every waiting unit in one transaction, each in
its own SAVEPOINT (a unit that fails is rolled back alone and its caller gets its error), and commits
once: one fsync for many sessions' readings. Every caller returns only after that commit, so nothing
is acknowledged before it is durable.

PostgreSQL (``postgresql+psycopg://...``; a bare ``postgresql://`` is taken to mean psycopg 3): none of
the SQLite pieces apply. Writers run concurrently (READ COMMITTED); what must not race between writers
or between service instances (a session's readings, claiming a job) takes row locks in
``app.db.repositories``. The pool is a bounded QueuePool with a ping of idle connections and recycling; every connection
runs with ``TimeZone=UTC`` (the tables store naive UTC, see ``app.db.tables.UTCDateTime``) and a
``lock_timeout`` (PG_LOCK_TIMEOUT_MS).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Generic, TypeVar

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session

from app import jsonsafe
from app.observability.metrics import DB_COMMIT_SECONDS, DB_GROUP_COMMIT_UNITS, DB_LOCK_WAIT_SECONDS

T = TypeVar("T")

_IMMEDIATE = "rdss_immediate"
POOL_SIZE = 48
POOL_OVERFLOW = 32
# PostgreSQL: connections are a server-wide budget (max_connections, 100 by default) shared by every
# instance, so few are kept open; the overflow still covers every request thread at a peak.
PG_POOL_SIZE = 10
PG_POOL_OVERFLOW = 40
PG_POOL_TIMEOUT_S = 30.0
PG_POOL_RECYCLE_S = 1800
# A pooled connection idle for longer than this is pinged before it is handed out (see
# _ping_idle_connections); one in use a moment ago is not.
PG_PING_AFTER_IDLE_S = 2.0
# A writer waits at most this long for a row (or the migration lock) another transaction holds, then
# fails, instead of hanging a request thread behind a stuck instance; every transaction here is short.
PG_LOCK_TIMEOUT_MS = 15000
# Units of work in one group commit at most: bounds how long the first of them waits for the fsync.
GROUP_COMMIT_MAX_UNITS = 64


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
    engine = create_engine(
        url,
        connect_args={
            "options": f"-c TimeZone=UTC -c lock_timeout={PG_LOCK_TIMEOUT_MS}",
            "application_name": "rdss",
        },
        pool_size=pool_size,
        max_overflow=max_overflow,
        pool_timeout=PG_POOL_TIMEOUT_S,
        pool_recycle=PG_POOL_RECYCLE_S,
        pool_use_lifo=True,  # idle connections beyond the busy few can time out on the server side
        json_serializer=jsonsafe.dumps,
        json_deserializer=jsonsafe.loads,
    )
    _ping_idle_connections(engine, PG_PING_AFTER_IDLE_S)
    return engine


def _ping_idle_connections(engine: Engine, idle_s: float) -> None:
    """Pre-ping, but only connections idle for more than ``idle_s``: a connection the server (or a
    failover) closed is replaced, not handed out, without a round trip on every checkout of the hot
    path (LIFO keeps its few busy connections in use). A connection that breaks while in use raises a
    disconnect, which SQLAlchemy turns into invalidating the pool, as it does with pre-ping."""

    @event.listens_for(engine, "checkin")
    def _on_checkin(_dbapi_conn: Any, record: Any) -> None:
        record.info["rdss_idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _on_checkout(dbapi_conn: Any, record: Any, _proxy: Any) -> None:
        since = record.info.get("rdss_idle_since")
        if since is None or time.monotonic() - since <= idle_s:
            return  # new (it just connected) or in use a moment ago
        try:
            with dbapi_conn.cursor() as cur:
                cur.execute("SELECT 1")
            if not dbapi_conn.autocommit:
                dbapi_conn.rollback()  # the ping opened a transaction: end it before handing it out
        except Exception as exc:
            raise DisconnectionError("the pooled connection did not answer its ping") from exc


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


def writer_lock_path(engine: Engine) -> Path | None:
    """The file the service's processes lock around SQLite writes (None: in-memory or not SQLite)."""
    url = engine.url
    if engine.dialect.name != "sqlite" or not url.database or url.database == ":memory:":
        return None
    if "memory" in str(url.query.get("mode", "")):
        return None
    return Path(url.database).with_name(Path(url.database).name + "-writer.lock")


def _end_open_sqlite_transaction(conn: Connection) -> None:
    raw = conn.connection.dbapi_connection
    if raw is not None and getattr(raw, "in_transaction", False):
        with contextlib.suppress(Exception):
            raw.execute("ROLLBACK")


class _Unit(Generic[T]):
    """One caller's work in a group commit, and what came of it."""

    __slots__ = ("error", "finished", "value", "work")

    def __init__(self, work: Callable[[Session], T]) -> None:
        self.work = work
        self.finished = False
        self.value: T | None = None
        self.error: BaseException | None = None

    def outcome(self) -> T:
        if self.error is not None:
            raise self.error
        return self.value  # type: ignore[return-value]


class _FileLock:
    """An exclusive ``flock`` between processes; one open file per process (a forked worker must not
    share its parent's open file description, or the lock would not exclude it)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None
        self._pid = 0

    def acquire(self) -> None:
        if self._fd is None or self._pid != os.getpid():
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
            self._pid = os.getpid()
        fcntl.flock(self._fd, fcntl.LOCK_EX)  # releases the GIL while it waits

    def release(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            fcntl.flock(self._fd, fcntl.LOCK_UN)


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
        lock_path = writer_lock_path(engine)
        self._file_lock = _FileLock(lock_path) if lock_path is not None else None
        self._depth = threading.local()  # write-lock nesting of this thread: the file lock is taken once
        self._group = threading.Condition()
        self._pending: list[_Unit[Any]] = []
        self._leader_active = False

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
    def _exclusive(self) -> Iterator[None]:
        """The write lock of this process and, on a SQLite file, of every service process on it."""
        waiting = time.perf_counter()
        with self._write_lock:
            depth = getattr(self._depth, "n", 0)
            if depth == 0 and self._file_lock is not None:
                self._file_lock.acquire()
            self._depth.n = depth + 1
            DB_LOCK_WAIT_SECONDS.observe(time.perf_counter() - waiting)
            try:
                yield
            finally:
                self._depth.n = depth
                if depth == 0 and self._file_lock is not None:
                    self._file_lock.release()

    @contextmanager
    def _transaction(self) -> Iterator[Session]:
        with self.engine.connect() as conn:
            conn.execution_options(**{_IMMEDIATE: True})
            with Session(bind=conn, expire_on_commit=False) as session:
                session.begin()
                try:
                    yield session
                except BaseException:
                    session.rollback()
                    raise
                committing = time.perf_counter()
                try:
                    session.commit()
                except BaseException:
                    # SQLite keeps the transaction open after a failed COMMIT (a deferred constraint, a
                    # full disk): end it, or the pooled connection's next BEGIN fails
                    _end_open_sqlite_transaction(conn)
                    raise
                DB_COMMIT_SECONDS.observe(time.perf_counter() - committing)

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A writer transaction (BEGIN IMMEDIATE on SQLite: takes the write lock up front, no upgrade deadlock).

        SQLite: writers of the service run one at a time; the commit happens before the lock is released.
        PostgreSQL: a plain READ COMMITTED transaction; writers run concurrently.
        """
        with self._exclusive(), self._transaction() as session:
            yield session

    def write_grouped(self, work: Callable[[Session], T]) -> T:
        """``work(session)`` in a writer transaction it may share with other threads' (group commit).

        Returns (or raises) what ``work`` did, once the transaction holding it is committed; if the
        commit fails, every unit in it raises that error and none of them was written. ``work`` must
        only touch the database through ``session`` and must not commit. PostgreSQL, whose writers run
        concurrently, runs it in a transaction of its own.
        """
        if self.backend != "sqlite":
            with self.write() as session:
                return work(session)
        unit: _Unit[T] = _Unit(work)
        with self._group:
            self._pending.append(unit)
        while True:
            with self._group:
                while self._leader_active and not unit.finished:
                    self._group.wait()
                if unit.finished:
                    return unit.outcome()
                # no commit under way: this caller commits everything waiting (its own unit included,
                # unless more than a batch waits ahead of it: then it loops for the next batch)
                self._leader_active = True
                batch = self._pending[:GROUP_COMMIT_MAX_UNITS]
                del self._pending[:GROUP_COMMIT_MAX_UNITS]
            try:
                self._commit_group(batch)
            finally:
                with self._group:
                    self._leader_active = False
                    self._group.notify_all()

    def _commit_group(self, batch: list[_Unit[Any]]) -> None:
        DB_GROUP_COMMIT_UNITS.observe(len(batch))
        try:
            with self._exclusive(), self._transaction() as session:
                if len(batch) == 1:
                    batch[0].value = batch[0].work(session)
                else:
                    for unit in batch:
                        try:
                            with session.begin_nested():  # SAVEPOINT: a failing unit is undone alone
                                unit.value = unit.work(session)
                        except BaseException as exc:
                            unit.error = exc
        except BaseException as exc:  # nothing of the batch was committed
            for unit in batch:
                if unit.error is None:
                    unit.error = exc
        finally:
            for unit in batch:
                unit.finished = True

    def dispose(self) -> None:
        self.engine.dispose()
