"""Failover between two real service instances on one PostgreSQL database (stateless workers).

Two ``python -m app serve`` processes (instances "a" and "b", a 5 s job lease) share one fresh database.
The bedside client (``BedsideClient`` with ``fallback_urls``) streams a readings-clock session through
a; the session's scheduled fine-tune starts on a; a is killed with SIGKILL while that job is active and
the stream goes on; the client fails over to b, which has never served the session. Then: no
acknowledged reading lost, none stored twice, seqs stored in order, every acknowledged reading's
recommendation stored, the model version kept or advanced only by the completed job, the job adopted
and finished by b after a's lease ran out, and b answering with recommendations.

PostgreSQL only (several instances share a PostgreSQL database): skipped without a server, a failure
under RDSS_REQUIRE_POSTGRES=1 (tests/pg.py).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session
from sqlalchemy.pool import NullPool

from app.db.tables import AuditRow, JobRow, ReadingRow, RecommendationRow
from clients.bedside import BedsideClient, IngestResult, ReadingIn, RetryPolicy
from tests import pg
from tests.test_durability import REPO, free_port, stop_server

LEASE_S = 5.0  # the shortest RDSS_JOB_LEASE_S allowed
SLOT_MIN = 5.0  # the scheduled fine-tune: 5 min of session time = reading 50 at 6 s
INTERVAL_S = 6.0
AFTER_JOB = 5  # readings streamed through b once the adopted job has finished
STREAM_TIMEOUT_S = 60.0  # the stream's guard after both servers are up (it takes 25-30 s on 2 loaded cores)


def instance(holder: str | None) -> str | None:
    """The instance of a lease holder: each worker of `serve --workers N` holds as ``<instance>/<pid>``."""
    return None if holder is None else holder.split("/")[0]


@pytest.fixture
def database(pg_template: pg.Template) -> Iterator[str]:
    """A fresh PostgreSQL database (conftest's template skips, or fails under RDSS_REQUIRE_POSTGRES=1,
    without a server)."""
    with pg_template.database() as url:
        yield url


def spawn(name: str, url: str, tmp: Path, port: int, *, bootstrap: bool) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "RDSS_DATABASE_URL": url,
        "RDSS_DATA_DIR": str(tmp / name),
        "RDSS_PORT": str(port),
        "RDSS_INSTANCE_ID": name,
        "RDSS_JOB_LEASE_S": str(LEASE_S),
        "RDSS_BOOTSTRAP_ADMIN_TOKEN": "true" if bootstrap else "false",
        "RDSS_COMPUTE_WORKERS": "1",
        "RDSS_LOG_LEVEL": "warning",
        "RDSS_SOLVE_TIMEOUT_S": "60",
    }
    with (tmp / f"{name}.log").open("ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "app", "serve"], cwd=REPO, env=env, stdout=out, stderr=out
        )


def wait_ready(proc: subprocess.Popen[bytes], base: str, log: Path) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"server exited early:\n{log.read_text()}")
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"server did not become ready:\n{log.read_text()}")


def test_a_killed_instances_session_and_fine_tune_go_on_on_the_other(database: str, tmp_path: Path) -> None:
    ports = {"a": free_port(), "b": free_port()}
    base = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
    a = spawn("a", database, tmp_path, ports["a"], bootstrap=True)
    b = spawn("b", database, tmp_path, ports["b"], bootstrap=False)
    engine = create_engine(database, poolclass=NullPool)
    try:
        wait_ready(a, base["a"], tmp_path / "a.log")
        wait_ready(b, base["b"], tmp_path / "b.log")
        ready_at = time.monotonic()
        token = (tmp_path / "a" / "admin-token").read_text().strip()
        retry = RetryPolicy(attempts=6, initial_s=0.1, max_wait_s=1.0, max_total_s=30.0)
        client = BedsideClient(base["a"], token, fallback_urls=[base["b"]], retry=retry, timeout_s=30.0)
        session = client.create_session(
            "failover bed",
            40.0,
            safety={"clock": "readings"},
            fine_tune={
                "enabled": True,
                "start_min": SLOT_MIN,
                "every_min": 30.0,
                "stop_min": SLOT_MIN,
                "window_min": SLOT_MIN,
                "epochs": 20,
            },
        )
        sid, base_version = session.id, session.model_version

        def job() -> tuple[str, str | None] | None:
            with engine.connect() as conn:
                row = conn.execute(
                    select(JobRow.status, JobRow.claimed_by).where(JobRow.session_id == sid)
                ).first()
            return None if row is None else (str(row[0]), row[1])

        # The killer: SIGKILL a the moment its scheduled fine-tune exists (pending or running on a),
        # while the client keeps streaming (a request may be in flight).
        killed_at: list[float] = []
        state_at_kill: list[tuple[str, str | None]] = []

        def killer() -> None:
            while time.monotonic() - ready_at < STREAM_TIMEOUT_S:
                found = job()
                if found is not None:
                    os.kill(a.pid, signal.SIGKILL)
                    killed_at.append(time.monotonic())
                    state_at_kill.append(found)
                    return
                time.sleep(0.01)

        watcher = threading.Thread(target=killer, daemon=True)
        watcher.start()
        t0 = datetime.now(UTC) - timedelta(hours=2)
        acknowledged: dict[int, IngestResult] = {}
        served_by: dict[int, str] = {}
        rate, seq, done_at = 0.0, 0, None
        while time.monotonic() - ready_at < STREAM_TIMEOUT_S:
            reading = ReadingIn(
                seq,
                t0 + timedelta(seconds=INTERVAL_S * seq),
                70.0 + 6.0 * math.sin(seq / 12.0) + (seq * 7919 % 13) / 13.0,
                rate,
            )
            result = client.post_readings(sid, [reading])
            acknowledged[seq] = result
            assert client.failover is not None
            served_by[seq] = client.failover.current
            if result.recommendation is not None:
                rate = result.recommendation.rate_ml_min
            seq += 1
            if done_at is None and killed_at:
                found = job()
                if found is not None and found[0] in ("SUCCEEDED", "FAILED", "CANCELLED"):
                    done_at = seq
            if done_at is not None and seq >= done_at + AFTER_JOB:
                break
        watcher.join(timeout=5)
        assert killed_at, "the scheduled fine-tune never appeared"
        assert a.wait(timeout=30) == -signal.SIGKILL
        assert state_at_kill[0][0] in ("PENDING", "RUNNING") and instance(state_at_kill[0][1]) == "a", (
            state_at_kill
        )
        assert done_at is not None, (
            f"the fine-tune did not finish on b in time; b log:\n{(tmp_path / 'b.log').read_text()}"
        )

        with engine.connect() as conn:
            stored = (
                conn.execute(
                    select(ReadingRow.seq).where(ReadingRow.session_id == sid).order_by(ReadingRow.id)
                )
                .scalars()
                .all()
            )
            recs = conn.execute(
                select(RecommendationRow.after_seq, RecommendationRow.model_version)
                .where(RecommendationRow.session_id == sid)
                .order_by(RecommendationRow.after_seq)
            ).all()
            jobs = Session(bind=conn).scalars(select(JobRow).where(JobRow.session_id == sid)).all()
            adopted = (
                conn.execute(
                    select(AuditRow.details).where(
                        AuditRow.session_id == sid, AuditRow.action == "fine_tune.adopt"
                    )
                )
                .scalars()
                .all()
            )

        # Readings: every acknowledged one stored, once, in order, no hole.
        assert set(acknowledged) <= set(stored)
        assert list(stored) == list(range(len(stored))) and len(stored) == seq
        # Every acknowledged reading past the warm-up has its recommendation stored, the one it was told.
        by_seq = dict(recs)
        first = min(s for s, r in acknowledged.items() if r.recommendation is not None)
        for s, result in acknowledged.items():
            if s >= first:
                assert result.recommendation is not None and result.recommendation.after_seq == s, s
                assert by_seq[s] == result.recommendation.model_version
        # The fine-tune: scheduled on a, adopted by b after a's lease ran out, run to completion there.
        assert len(jobs) == 1
        (job_row,) = jobs
        assert job_row.status == "SUCCEEDED" and instance(job_row.claimed_by) == "b", (
            job_row.status,
            job_row.error,
        )
        assert [(instance(d["from_instance"]), instance(d["to_instance"])) for d in adopted] == [("a", "b")]
        assert job_row.model_version_before == base_version
        # The model version: the base one, then only the completed job's, never back.
        versions = [v for _, v in recs]
        allowed = [base_version] + ([job_row.model_version_after] if job_row.model_version_after else [])
        assert set(versions) <= set(allowed)
        assert versions == sorted(versions, key=allowed.index)
        final = client.get_session(sid)
        assert final.model_version == allowed[-1] and final.status == "open" and final.last_seq == seq - 1
        if job_row.model_version_after:  # accepted: b's later recommendations run the new version
            assert versions[-1] == job_row.model_version_after
        # a served the stream until it died, b the rest, with recommendations.
        switch = min(s for s, by in served_by.items() if by == base["b"])
        assert switch >= 10 * SLOT_MIN - 1 and all(served_by[s] == base["a"] for s in range(switch))
        assert all(served_by[s] == base["b"] for s in range(switch, seq))
        assert seq - switch >= AFTER_JOB
        assert all(acknowledged[s].recommendation is not None for s in range(switch, seq))
        assert b.poll() is None
        client.close()
    finally:
        engine.dispose()
        if a.poll() is None:
            a.kill()
        stop_server(b)
