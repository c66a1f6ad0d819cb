"""Several service instances on one database: a session's readings are stored strictly in order and
exactly once, and a fine-tune job is claimed by exactly one instance, with a lease so a dead instance's
job can be claimed again. Two ``Database`` objects (two engines, two pools) stand for two instances;
the concurrent tests run on PostgreSQL and on SQLite (where writers of different engines meet SQLite's
own lock), the SKIP LOCKED and start-up tests on PostgreSQL only.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.db import repositories as repo
from app.db.engine import Database, make_engine
from app.db.migrate import upgrade
from app.db.tables import JobRow, ModelVersionRow, ReadingRow, SessionRow
from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from tests.conftest import T0

pytestmark = pytest.mark.both_backends

SESSION = "ses_multi"
LEASE_S = 30.0


@pytest.fixture
def url(database_url: str | None, tmp_path: Path) -> str:
    if database_url is not None:
        return database_url  # already migrated (a copy of the template)
    sqlite_url = f"sqlite:///{tmp_path / 'multi.db'}"
    upgrade(sqlite_url)
    return sqlite_url


@pytest.fixture
def instances(url: str) -> Iterator[tuple[Database, Database]]:
    a, b = Database(make_engine(url)), Database(make_engine(url))
    with a.write() as db:
        db.add(
            ModelVersionRow(
                id="mv_base",
                session_id=None,
                version="base",
                parent_id=None,
                source="shipped",
                job_id=None,
                created_at=T0,
                metrics={},
                sha256="0" * 64,
                weights=None,
            )
        )
        db.flush()
        db.add(
            SessionRow(
                id=SESSION,
                patient_label="two instances",
                weight_kg=40.0,
                controller="srbf",
                target_map_mmhg=65.0,
                floor_map_mmhg=60.0,
                confidence=0.95,
                u_max_ml_min=100.0,
                sample_interval_s=6.0,
                mode="advisory",
                status="open",
                fine_tune={},
                safety={},
                model_version_id="mv_base",
                last_seq=None,
                readings_count=0,
                created_at=T0,
                updated_at=T0,
            )
        )
    yield a, b
    a.dispose()
    b.dispose()


def _rows(seqs: range, writer: str) -> list[ReadingRow]:
    return [
        ReadingRow(
            session_id=SESSION,
            seq=s,
            time=T0 + timedelta(seconds=6 * s),
            map_mmhg=70.0,
            delivered_rate_ml_min=0.0 if writer == "a" else 1.0,
            received_at=T0,
            quality_flags=[writer],
            used_by_model=True,
        )
        for s in seqs
    ]


def _stored(db: Database) -> tuple[list[int], SessionRow]:
    with db.read() as s:
        seqs = list(s.scalars(select(ReadingRow.seq).where(ReadingRow.session_id == SESSION)).all())
        row = repo.get_session(s, SESSION)
        assert row is not None
        return seqs, row


def test_two_ingesters_store_every_seq_once_and_in_order(instances: tuple[Database, Database]) -> None:
    """Both instances append batches at what they believe is the end; a stale view writes nothing and
    re-reads. Whatever interleaving happens, the stored seqs are 0..n-1 without a hole or a repeat."""
    target = 240
    stored_by: dict[str, int] = {"a": 0, "b": 0}
    conflicts: dict[str, int] = {"a": 0, "b": 0}
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def ingester(name: str, db: Database, batch: int) -> None:
        view: int | None = None  # this instance's idea of the session's last seq
        start.wait()
        try:
            while True:
                first = 0 if view is None else view + 1
                if first >= target:
                    return
                seqs = range(first, min(target, first + batch))
                with db.write() as s:
                    ok = repo.append_readings(s, SESSION, view, _rows(seqs, name), T0, T0)
                    time.sleep(0.001)  # hold the transaction (and the row lock) so the writers overlap
                if ok:
                    stored_by[name] += len(seqs)
                    view = seqs[-1]
                else:
                    conflicts[name] += 1
                    with db.read() as s:  # what a real instance does: reload, then carry on
                        row = repo.get_session(s, SESSION)
                        assert row is not None
                        view = row.last_seq
        except BaseException as exc:  # collected: the assertion below names it
            errors.append(exc)

    a, b = instances
    threads = [
        threading.Thread(target=ingester, args=("a", a, 3)),
        threading.Thread(target=ingester, args=("b", b, 2)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    seqs, row = _stored(a)
    assert sorted(seqs) == list(range(target)) and len(seqs) == target  # once each, no hole
    assert row.last_seq == target - 1 and row.readings_count == target
    assert stored_by["a"] + stored_by["b"] == target
    # Both began at seq 0 with the same view (the barrier), so at least one append was refused: the
    # writers did meet. (Which one wins how often is up to the scheduler; one may win every round.)
    assert conflicts["a"] + conflicts["b"] >= 1, (stored_by, conflicts)


def test_a_second_writer_waits_for_the_first_then_writes_nothing(
    instances: tuple[Database, Database],
) -> None:
    """Both believe the session is empty and send seq 0-4 at once: the second blocks on the first's
    row lock, then finds the session moved (no unique-key error, no second copy)."""
    a, b = instances
    result: list[bool] = []
    second_done = threading.Event()

    def second() -> None:
        with b.write() as s:
            result.append(repo.append_readings(s, SESSION, None, _rows(range(5), "b"), T0, T0))
        second_done.set()

    with a.write() as s:
        assert repo.append_readings(s, SESSION, None, _rows(range(5), "a"), T0, T0)
        thread = threading.Thread(target=second)
        thread.start()
        assert not second_done.wait(0.5)  # still waiting for our transaction
    thread.join(timeout=30)
    assert result == [False]
    seqs, row = _stored(a)
    assert seqs == [0, 1, 2, 3, 4] and row.readings_count == 5 and row.last_seq == 4
    with a.read() as s:
        assert {r.quality_flags[0] for r in repo.readings_page(s, SESSION, -1, 10)} == {"a"}


def _add_jobs(db: Database, n: int, **fields: object) -> list[str]:
    ids = [f"job_{i:03d}" for i in range(n)]
    with db.write() as s:
        for i, job_id in enumerate(ids):
            s.add(
                JobRow(
                    id=job_id,
                    session_id=SESSION,
                    kind="fine_tune",
                    trigger="on_demand",
                    status=fields.get("status", "PENDING"),
                    created_at=T0 + timedelta(seconds=i),
                    params={},
                    model_version_before="base",
                    claimed_by=fields.get("claimed_by"),
                    lease_until=fields.get("lease_until"),
                )
            )
    return ids


def test_two_claimers_take_every_job_exactly_once(instances: tuple[Database, Database]) -> None:
    a, b = instances
    ids = _add_jobs(a, 40)
    claimed: dict[str, list[str]] = {"a": [], "b": []}
    errors: list[BaseException] = []
    start = threading.Barrier(2)
    now = datetime.now(UTC)

    def claimer(name: str, db: Database) -> None:
        start.wait()
        try:
            while True:
                with db.write() as s:
                    row = repo.claim_next_job(s, name, now, LEASE_S)
                    if row is None:
                        return
                    claimed[name].append(row.id)
                    time.sleep(0.002)  # the claim stays uncommitted a while: the other skips this row
                # Running the job, outside the transaction: on SQLite (one writer at a time) this is
                # when the other claimer gets the lock, so both take part as real workers would.
                time.sleep(0.01)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=claimer, args=(n, d)) for n, d in (("a", a), ("b", b))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    assert not set(claimed["a"]) & set(claimed["b"])
    assert sorted(claimed["a"] + claimed["b"]) == ids
    assert claimed["a"] and claimed["b"], claimed
    with a.read() as s:
        rows = s.scalars(select(JobRow)).all()
        owner = {job_id: name for name, got in claimed.items() for job_id in got}
        assert all(r.status == "RUNNING" and r.claimed_by == owner[r.id] for r in rows)
        assert all(r.lease_until == now + timedelta(seconds=LEASE_S) for r in rows)


def test_a_job_being_claimed_is_skipped_not_waited_for(
    instances: tuple[Database, Database], backend: str
) -> None:
    if backend != "postgresql":
        pytest.skip("SKIP LOCKED is PostgreSQL's; SQLite serialises writers instead")
    a, b = instances
    ids = _add_jobs(a, 2)
    now = datetime.now(UTC)
    with a.write() as sa:
        first = repo.claim_next_job(sa, "a", now, LEASE_S)
        assert first is not None and first.id == ids[0]
        started = time.perf_counter()
        with b.write() as sb:  # while a's claim is uncommitted
            second = repo.claim_next_job(sb, "b", now, LEASE_S)
            assert second is not None and second.id == ids[1]
            assert repo.claim_job(sb, ids[0], "b", now, LEASE_S) is None  # locked: skipped, not awaited
        assert time.perf_counter() - started < 5.0


def test_a_dead_instances_job_is_claimed_again_after_its_lease(
    instances: tuple[Database, Database],
) -> None:
    a, b = instances
    (job_id,) = _add_jobs(a, 1)
    t = datetime(2026, 12, 13, 9, 0, tzinfo=UTC)
    with a.write() as s:
        assert repo.claim_job(s, job_id, "a", t, LEASE_S) is not None
    with b.write() as s:  # a is alive (its lease runs): b cannot have it
        assert repo.claim_job(s, job_id, "b", t + timedelta(seconds=10), LEASE_S) is None
        assert repo.claim_next_job(s, "b", t + timedelta(seconds=10), LEASE_S) is None
    with a.write() as s:  # a renews at t+20: lease until t+50
        assert repo.renew_lease(s, job_id, "a", t + timedelta(seconds=20), LEASE_S)
    with b.write() as s:
        assert repo.claim_job(s, job_id, "b", t + timedelta(seconds=45), LEASE_S) is None
    # a dies; its lease runs out at t+50
    with b.write() as s:
        row = repo.claim_next_job(s, "b", t + timedelta(seconds=51), LEASE_S)
        assert row is not None and row.id == job_id and row.claimed_by == "b"
    with a.write() as s:  # a comes back from a long pause: it no longer holds the job
        assert not repo.renew_lease(s, job_id, "a", t + timedelta(seconds=52), LEASE_S)
        assert repo.renew_leases(s, "a", t + timedelta(seconds=52), LEASE_S) == 0
    with b.write() as s:
        assert repo.renew_leases(s, "b", t + timedelta(seconds=52), LEASE_S) == 1


def test_start_up_fails_only_the_jobs_no_live_instance_holds(
    instances: tuple[Database, Database],
) -> None:
    a, _ = instances
    t = datetime(2026, 12, 13, 9, 0, tzinfo=UTC)
    live = t + timedelta(seconds=LEASE_S)
    _add_jobs(a, 1, status="RUNNING", claimed_by="other", lease_until=live)  # job_000: other is alive
    with a.write() as s:
        s.add_all(
            [
                JobRow(
                    id=job_id,
                    session_id=SESSION,
                    kind="fine_tune",
                    trigger="on_demand",
                    status=status,
                    created_at=T0,
                    params={},
                    model_version_before="base",
                    claimed_by=owner,
                    lease_until=lease,
                )
                for job_id, status, owner, lease in (
                    ("job_mine", "RUNNING", "me", live),  # this instance before its restart
                    ("job_expired", "RUNNING", "other", t - timedelta(seconds=1)),
                    ("job_legacy", "PENDING", None, None),  # from before leases
                    ("job_queued_other", "PENDING", "other", live),
                )
            ]
        )
    with a.write() as s:
        failed = repo.fail_interrupted_jobs(s, T0, "restart", owner="me", lease_now=t)
    assert sorted(failed) == ["job_expired", "job_legacy", "job_mine"]
    with a.write() as s:  # one instance (SQLite): every active job
        assert sorted(repo.fail_interrupted_jobs(s, T0, "restart")) == ["job_000", "job_queued_other"]


def test_an_instance_starting_leaves_another_instances_running_job_alone(
    settings: Settings, backend: str
) -> None:
    """The service's start-up on PostgreSQL: a RUNNING job held by a live instance stays RUNNING; the
    same instance restarting (same RDSS_INSTANCE_ID) fails its own job at once."""
    if backend != "postgresql":
        pytest.skip("one instance per SQLite file: start-up fails every active job (tests/test_restart.py)")
    clock = ManualClock(T0)
    with TestClient(
        create_app(settings.model_copy(update={"instance_id": "a", "shared_database": True}), clock=clock)
    ) as client:
        ctx = client.app.state.ctx
        admin = {"Authorization": f"Bearer {settings.admin_token_file.read_text().strip()}"}
        sid = client.post("/v1/sessions", json={"patient_label": "x", "weight_kg": 40}, headers=admin).json()[
            "id"
        ]
        with ctx.db.write() as s:
            s.add(
                JobRow(
                    id="job_of_a",
                    session_id=sid,
                    kind="fine_tune",
                    trigger="on_demand",
                    status="RUNNING",
                    created_at=T0,
                    params={},
                    model_version_before="base",
                    claimed_by="a",
                    lease_until=repo.lease_deadline(600.0),
                )
            )
        # instance b starts on the same database while a is running
        with TestClient(
            create_app(settings.model_copy(update={"instance_id": "b", "shared_database": True}), clock=clock)
        ) as other:
            assert other.get("/v1/jobs/job_of_a", headers=admin).json()["status"] == "RUNNING"
    with TestClient(
        create_app(settings.model_copy(update={"instance_id": "a", "shared_database": True}), clock=clock)
    ) as client:
        job = client.get("/v1/jobs/job_of_a", headers=admin).json()
        assert job["status"] == "FAILED" and "server stopped" in job["error"]


def test_two_service_instances_on_one_session_never_store_a_reading_twice(
    settings: Settings, backend: str
) -> None:
    """Instance b restored the session at its start, then a took readings: b's cached runtime is stale,
    so b rebuilds it from the database before ingesting. A repeat is a duplicate, a new reading is
    stored once, in order, whichever instance gets it (tests/test_stateless.py has the rest)."""
    if backend != "postgresql":
        pytest.skip("several instances share a PostgreSQL database, not an SQLite file")
    from tests.conftest import bearer, new_session, post, reading

    clock = ManualClock(T0)
    with TestClient(
        create_app(settings.model_copy(update={"instance_id": "a", "shared_database": True}), clock=clock)
    ) as a:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(a, admin, fine_tune={"enabled": False})
        with TestClient(
            create_app(settings.model_copy(update={"instance_id": "b", "shared_database": True}), clock=clock)
        ) as b:
            clock.advance(6 * 5)
            assert post(a, s["id"], admin, [reading(i) for i in range(5)]).status_code == 200
            repeat = post(b, s["id"], admin, [reading(0)])  # stored already: a duplicate, as on a
            assert repeat.status_code == 200 and repeat.json()["duplicates"] == 1, repeat.text
            r = post(b, s["id"], admin, [reading(3), reading(4), reading(5)])
            assert r.status_code == 200 and (r.json()["duplicates"], r.json()["accepted"]) == (2, 1), r.text
            r = post(a, s["id"], admin, [reading(5)])  # now a is behind: b's reading is a duplicate on a
            assert r.status_code == 200 and r.json()["duplicates"] == 1, r.text
            items = a.get(f"/v1/sessions/{s['id']}/readings?limit=50", headers=admin).json()["items"]
    assert [r["seq"] for r in items] == [0, 1, 2, 3, 4, 5]


def test_the_lease_keeper_renews_this_instances_active_jobs(settings: Settings) -> None:
    from app.runtime.leases import renew_once

    clock = ManualClock(T0)
    with TestClient(
        create_app(settings.model_copy(update={"instance_id": "me", "shared_database": True}), clock=clock)
    ) as client:
        ctx = client.app.state.ctx
        admin = {"Authorization": f"Bearer {settings.admin_token_file.read_text().strip()}"}
        sid = client.post("/v1/sessions", json={"patient_label": "x", "weight_kg": 40}, headers=admin).json()[
            "id"
        ]
        soon = repo.lease_deadline(1.0)
        with ctx.db.write() as s:
            for job_id, owner, status in (
                ("job_mine", "me", "RUNNING"),
                ("job_queued", "me", "PENDING"),
                ("job_done", "me", "SUCCEEDED"),
                ("job_theirs", "other", "RUNNING"),
            ):
                s.add(
                    JobRow(
                        id=job_id,
                        session_id=sid,
                        kind="fine_tune",
                        trigger="on_demand",
                        status=status,
                        created_at=T0,
                        params={},
                        model_version_before="base",
                        claimed_by=owner,
                        lease_until=soon,
                    )
                )
        assert renew_once(ctx) == 2
        with ctx.db.read() as s:
            leases = {r.id: r.lease_until for r in s.scalars(select(JobRow)).all()}
        floor = repo.lease_deadline(settings.job_lease_s - 5.0)
        assert leases["job_mine"] > floor and leases["job_queued"] > floor
        assert leases["job_done"] == soon and leases["job_theirs"] == soon
