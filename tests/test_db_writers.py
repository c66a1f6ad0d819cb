"""Writers of one process queue on Database's lock, never on SQLite's busy wait ("database is locked")."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from sqlalchemy import text

from app.db.engine import POOL_SIZE, Database, make_engine

THREADS = 12
WRITES_PER_THREAD = 15


def test_concurrent_writers_never_meet_the_busy_timeout(tmp_path: Path) -> None:
    # busy_timeout 0: without the in-process lock the second concurrent BEGIN IMMEDIATE fails at once.
    db = Database(make_engine(f"sqlite:///{tmp_path / 'w.db'}", busy_timeout_ms=0))
    with db.write() as s:
        s.execute(text("CREATE TABLE t (thread INTEGER, n INTEGER)"))
    errors: list[BaseException] = []
    start = threading.Barrier(THREADS)

    def writer(k: int) -> None:
        start.wait()
        try:
            for n in range(WRITES_PER_THREAD):
                with db.write() as s:
                    s.execute(text("INSERT INTO t VALUES (:k, :n)"), {"k": k, "n": n})
                    time.sleep(0.001)  # hold the transaction open so writers overlap
        except BaseException as exc:  # collected: the assertion below names it
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(THREADS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with db.read() as s:
        assert s.execute(text("SELECT count(*) FROM t")).scalar_one() == THREADS * WRITES_PER_THREAD
    db.dispose()


def test_pool_has_a_connection_for_every_request_thread(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'p.db'}")
    # AnyIO runs sync routes in at most 40 threads; the watchdog, jobs and streams need a few more.
    assert engine.pool.size() == POOL_SIZE >= 40  # type: ignore[attr-defined]
    engine.dispose()
