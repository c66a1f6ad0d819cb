"""Writers of one process queue on Database's lock, never on SQLite's busy wait ("database is locked")."""

from __future__ import annotations

import multiprocessing
import stat
import threading
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import event, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db.engine import POOL_SIZE, Database, make_engine

THREADS = 12
WRITES_PER_THREAD = 15


def _run_in_threads(writer: Callable[[int], None]) -> list[BaseException]:
    """``writer(k)`` for k < THREADS, started together; what any of them raised."""
    errors: list[BaseException] = []
    start = threading.Barrier(THREADS)

    def run(k: int) -> None:
        start.wait()
        try:
            writer(k)
        except BaseException as exc:  # collected: the caller's assertion names it
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(THREADS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors


def test_concurrent_writers_never_meet_the_busy_timeout(tmp_path: Path) -> None:
    # busy_timeout 0: without the in-process lock the second concurrent BEGIN IMMEDIATE fails at once.
    db = Database(make_engine(f"sqlite:///{tmp_path / 'w.db'}", busy_timeout_ms=0))
    with db.write() as s:
        s.execute(text("CREATE TABLE t (thread INTEGER, n INTEGER)"))

    def writer(k: int) -> None:
        for n in range(WRITES_PER_THREAD):
            with db.write() as s:
                s.execute(text("INSERT INTO t VALUES (:k, :n)"), {"k": k, "n": n})
                time.sleep(0.001)  # hold the transaction open so writers overlap

    assert _run_in_threads(writer) == []
    with db.read() as s:
        assert s.execute(text("SELECT count(*) FROM t")).scalar_one() == THREADS * WRITES_PER_THREAD
    db.dispose()


def test_pool_has_a_connection_for_every_request_thread(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'p.db'}")
    # AnyIO runs sync routes in at most 40 threads; the watchdog, jobs and streams need a few more.
    assert engine.pool.size() == POOL_SIZE >= 40  # type: ignore[attr-defined]
    engine.dispose()


# --- group commit (Database.write_grouped) and the writer file lock between processes ----------------


def _table_db(path: Path, busy_timeout_ms: int = 0) -> Database:
    db = Database(make_engine(f"sqlite:///{path}", busy_timeout_ms=busy_timeout_ms))
    with db.write() as s:
        s.execute(text("CREATE TABLE IF NOT EXISTS t (k INTEGER, n INTEGER)"))
    return db


def _count_commits(db: Database) -> list[int]:
    commits = [0]

    @event.listens_for(db.engine, "commit")
    def _on_commit(_conn: object) -> None:
        commits[0] += 1

    return commits


def test_concurrent_grouped_writers_share_commits_and_all_land(tmp_path: Path) -> None:
    db = _table_db(tmp_path / "g.db")
    commits = _count_commits(db)
    returned: list[tuple[int, int]] = []

    def writer(k: int) -> None:
        for n in range(WRITES_PER_THREAD):

            def work(s: Session, k: int = k, n: int = n) -> tuple[int, int]:
                s.execute(text("INSERT INTO t VALUES (:k, :n)"), {"k": k, "n": n})
                time.sleep(0.001)  # as long as a real batch's statements: writers pile up behind it
                return k, n

            returned.append(db.write_grouped(work))

    assert _run_in_threads(writer) == []
    assert sorted(returned) == [(k, n) for k in range(THREADS) for n in range(WRITES_PER_THREAD)]
    with db.read() as s:
        stored = s.execute(text("SELECT k, n FROM t ORDER BY k, n")).all()
    assert [tuple(r) for r in stored] == sorted(returned)
    # each thread's writes stay in its own order, and writers waiting together shared transactions
    assert commits[0] < THREADS * WRITES_PER_THREAD / 2
    db.dispose()


def _grouped_in_one_transaction(db: Database, works: list[object]) -> list[object]:
    """Run ``works`` so they are all pending while one slow unit commits: they form the next group."""
    gate = threading.Event()

    def slow(s: Session) -> str:
        s.execute(text("INSERT INTO t VALUES (0, 0)"))
        gate.wait(5)
        return "slow"

    outcomes: list[object] = [None] * len(works)
    first = threading.Thread(target=db.write_grouped, args=(slow,))
    first.start()
    while not db._leader_active:  # the slow unit holds the commit
        time.sleep(0.001)

    def run(i: int) -> None:
        try:
            outcomes[i] = db.write_grouped(works[i])  # type: ignore[arg-type]
        except BaseException as exc:
            outcomes[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(works))]
    for t in threads:
        t.start()
    while len(db._pending) < len(works):
        time.sleep(0.001)
    gate.set()
    first.join()
    for t in threads:
        t.join()
    return outcomes


def test_a_failing_unit_is_rolled_back_alone_and_its_caller_gets_the_error(tmp_path: Path) -> None:
    db = _table_db(tmp_path / "f.db")
    commits = _count_commits(db)

    def good(n: int):  # type: ignore[no-untyped-def]
        def work(s: Session) -> int:
            s.execute(text("INSERT INTO t VALUES (1, :n)"), {"n": n})
            return n

        return work

    def bad(s: Session) -> int:
        s.execute(text("INSERT INTO t VALUES (2, 99)"))  # written, then undone with its savepoint
        raise ValueError("refused")

    before = commits[0]
    outcomes = _grouped_in_one_transaction(db, [good(1), bad, good(2)])
    assert outcomes[0] == 1 and outcomes[2] == 2
    assert isinstance(outcomes[1], ValueError) and str(outcomes[1]) == "refused"
    assert commits[0] - before == 2  # the slow unit's commit, then one for the three
    with db.read() as s:
        stored = s.execute(text("SELECT k, n FROM t ORDER BY n")).all()
    assert [tuple(r) for r in stored] == [(0, 0), (1, 1), (1, 2)]
    db.dispose()


def test_a_failed_commit_fails_every_unit_of_its_group_and_stores_none(tmp_path: Path) -> None:
    db = _table_db(tmp_path / "c.db")
    with db.write() as s:
        s.execute(text("CREATE TABLE parent (id INTEGER PRIMARY KEY)"))
        s.execute(
            text("CREATE TABLE child (pid INTEGER REFERENCES parent(id) DEFERRABLE INITIALLY DEFERRED)")
        )

    def good(s: Session) -> str:
        s.execute(text("INSERT INTO t VALUES (1, 1)"))
        return "ok"

    def orphan(s: Session) -> str:
        s.execute(text("INSERT INTO child VALUES (42)"))  # a deferred foreign key: fails at COMMIT
        return "ok"

    outcomes = _grouped_in_one_transaction(db, [good, orphan])
    assert all(isinstance(o, IntegrityError) for o in outcomes), outcomes
    with db.read() as s:
        assert s.execute(text("SELECT count(*) FROM t")).scalar_one() == 1  # the slow unit's, before
        assert s.execute(text("SELECT count(*) FROM child")).scalar_one() == 0
    db.dispose()


def _process_writer(path: str, k: int, n_writes: int, start_at: float) -> None:
    db = Database(make_engine(f"sqlite:///{path}", busy_timeout_ms=0))
    while time.time() < start_at:
        time.sleep(0.001)
    for n in range(n_writes):

        def work(s: Session, n: int = n) -> None:
            s.execute(text("INSERT INTO t VALUES (:k, :n)"), {"k": k, "n": n})
            time.sleep(0.002)  # hold the transaction: the other process's writer arrives meanwhile

        db.write_grouped(work)
    db.dispose()


def test_service_processes_queue_on_the_writer_file_lock_not_the_busy_timeout(tmp_path: Path) -> None:
    # busy_timeout 0: two processes' overlapping BEGIN IMMEDIATE would fail at once ("database is
    # locked") if they did not queue on the flock of <database>-writer.lock.
    path = tmp_path / "p.db"
    _table_db(path).dispose()
    spawn = multiprocessing.get_context("spawn")
    start_at = time.time() + 3.0
    procs = [spawn.Process(target=_process_writer, args=(str(path), k, 40, start_at)) for k in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    db = _table_db(path)
    with db.read() as s:
        assert s.execute(text("SELECT count(*) FROM t")).scalar_one() == 3 * 40
    assert stat.S_IMODE((tmp_path / "p.db-writer.lock").stat().st_mode) == 0o600
    db.dispose()
