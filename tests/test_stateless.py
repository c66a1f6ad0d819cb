"""Stateless instances: two service instances (two ``create_app``) on one database, each holding its own
cache of the session's runtime, checked against the stored stamp (last_seq, model version, revision)
by the conditional append at every ingest's commit, and read before answers that do not reach it
(app/services/cache.py). On SQLite the two share one database file; on PostgreSQL
one database (both_backends).
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.db import repositories as repo
from app.db.tables import AlarmRow, AuditRow, JobRow, ModelVersionRow, ReadingRow, RecommendationRow
from app.ids import new_id
from app.main import create_app, watch_once
from app.observability import metrics
from app.runtime import weights
from app.runtime.clock import ManualClock
from app.services import cache, finetune
from app.services.context import ServiceContext
from app.services.ingest import INGEST_ATTEMPTS
from app.settings import Settings
from models.ssm.fine_tune import FineTuneResult
from tests.conftest import T0, bearer, new_session, post, reading, wait_until

pytestmark = pytest.mark.both_backends

WARM_UP = 20  # readings until the encoder window is full (the first recommendation)


@pytest.fixture
def pair(settings: Settings, clock: ManualClock) -> Iterator[tuple[TestClient, TestClient]]:
    # a long lease: the lease keepers' own sweeps (every third of it) stay out of these tests
    a_app = create_app(
        settings.model_copy(update={"instance_id": "a", "shared_database": True, "job_lease_s": 600.0}),
        clock=clock,
    )
    b_app = create_app(
        settings.model_copy(update={"instance_id": "b", "shared_database": True, "job_lease_s": 600.0}),
        clock=clock,
    )
    with TestClient(a_app) as a, TestClient(b_app) as b:
        assert a.app.state.ctx.db.backend == b.app.state.ctx.db.backend
        yield a, b


@pytest.fixture
def admin(pair: tuple[TestClient, TestClient], settings: Settings) -> dict[str, str]:
    return bearer(settings.admin_token_file.read_text().strip())


def ctx_of(client: TestClient) -> ServiceContext:
    ctx: ServiceContext = client.app.state.ctx
    return ctx


def send(client: TestClient, clock: ManualClock, sid: str, admin: dict[str, str], seq: int) -> dict[str, Any]:
    clock.set(T0 + timedelta(seconds=6 * seq))
    r = post(client, sid, admin, [reading(seq, 70.0 + seq % 5)])
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def loads(reason: str) -> float:
    return metrics.RUNTIME_LOADS.labels(reason)._value.get()  # type: ignore[attr-defined, no-any-return]


def job_done(client: TestClient, admin: dict[str, str], job_id: str) -> dict[str, Any]:
    def finished() -> dict[str, Any] | None:
        job: dict[str, Any] = client.get(f"/v1/jobs/{job_id}", headers=admin).json()
        return job if job["status"] in ("SUCCEEDED", "FAILED", "CANCELLED") else None

    job = wait_until(finished, timeout_s=60)
    assert job is not None, f"job {job_id} did not finish"
    return job


def rebuilds_on(ctx: ServiceContext, monkeypatch: Any) -> list[str]:
    """The session ids ``ctx``'s instance rebuilds from now on."""
    seen: list[str] = []
    real = cache.rebuild

    def recording(c: ServiceContext, runtime: Any) -> None:
        if c is ctx:
            seen.append(runtime.session_id)
        real(c, runtime)

    monkeypatch.setattr(cache, "rebuild", recording)
    return seen


def stored_seqs(ctx: ServiceContext, sid: str) -> list[int]:
    with ctx.db.read() as db:
        return list(
            db.scalars(
                select(ReadingRow.seq).where(ReadingRow.session_id == sid).order_by(ReadingRow.id)
            ).all()
        )


def test_two_instances_ingesting_alternately_store_each_reading_once_in_order(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    stale_before = loads("stale")
    answers = [send((a, b)[seq % 2], clock, s["id"], admin, seq) for seq in range(WARM_UP + 10)]
    assert all(x["accepted"] == 1 and x["duplicates"] == 0 for x in answers)
    assert [x["last_seq"] for x in answers] == list(range(WARM_UP + 10))
    first_ok = next(i for i, x in enumerate(answers) if x["status"] == "ok")
    assert first_ok == WARM_UP - 1
    assert all(
        x["status"] == "ok" and x["recommendation"]["after_seq"] == i
        for i, x in enumerate(answers)
        if i >= first_ok
    )
    assert stored_seqs(ctx_of(a), s["id"]) == list(range(WARM_UP + 10))
    with ctx_of(a).db.read() as db:
        recs = db.scalars(
            select(RecommendationRow.after_seq).where(RecommendationRow.session_id == s["id"])
        ).all()
    assert sorted(recs) == list(range(first_ok, WARM_UP + 10))
    # after the first two readings, every reading met a runtime the other instance had moved on
    assert loads("stale") - stale_before >= WARM_UP + 10 - 2


def test_a_session_opened_or_closed_on_one_instance_is_seen_on_the_other(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    assert ctx_of(b).registry.get(s["id"]) is None
    misses = loads("miss")
    assert send(b, clock, s["id"], admin, 0)["accepted"] == 1  # a registry miss loads it from the database
    assert loads("miss") == misses + 1 and ctx_of(b).registry.get(s["id"]) is not None
    assert b.get(f"/v1/sessions/{s['id']}", headers=admin).json()["last_seq"] == 0
    assert a.post(f"/v1/sessions/{s['id']}/close", headers=admin).status_code == 200
    r = post(b, s["id"], admin, [reading(1)])  # b's cached copy is checked, not trusted
    assert r.status_code == 409 and r.json()["error"] == "session_closed", r.text
    assert ctx_of(b).registry.get(s["id"]) is None
    r = post(b, "ses_nope", admin, [reading(1)])
    assert r.status_code == 404, r.text
    other = new_session(a, admin)
    assert a.post(f"/v1/sessions/{other['id']}/close", headers=admin).status_code == 200
    r = post(b, other["id"], admin, [reading(0)])  # never cached on b, closed: 409 as before
    assert r.status_code == 409 and r.json()["error"] == "session_closed", r.text
    assert stored_seqs(ctx_of(a), s["id"]) == [0]


def test_settings_mode_and_infusions_changed_on_one_instance_are_seen_by_the_other(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(b, clock, s["id"], admin, seq)
    runtime = ctx_of(b).registry.get(s["id"])
    assert runtime is not None and runtime.settings.target_map_mmhg == 80.0
    r = a.patch(f"/v1/sessions/{s['id']}", json={"target_map_mmhg": 85.0}, headers=admin)
    assert r.status_code == 200, r.text
    r = a.put(f"/v1/sessions/{s['id']}/mode", json={"mode": "closed_loop", "by": "dr a"}, headers=admin)
    assert r.status_code == 200, r.text
    clock.set(T0 + timedelta(seconds=6 * WARM_UP - 1))
    r = a.post(f"/v1/sessions/{s['id']}/infusions", json={"rate_ml_min": 12.5, "by": "nurse"}, headers=admin)
    assert r.status_code == 201, r.text
    out = send(b, clock, s["id"], admin, WARM_UP)
    assert out["recommendation"]["mode"] == "closed_loop"
    runtime = ctx_of(b).registry.get(s["id"])
    assert runtime is not None
    assert runtime.settings.target_map_mmhg == 85.0 and runtime.mode.value == "closed_loop"
    assert runtime.controller.config.target_mmhg == 85.0
    with ctx_of(b).db.read() as db:
        stamp = repo.session_stamp(db, s["id"])
    assert stamp is not None and stamp.revision == 3 and cache.stamp_of(runtime) == stamp
    # and the other way round: a change made on b reaches a's (stale) copy
    assert b.patch(f"/v1/sessions/{s['id']}", json={"floor_map_mmhg": 62.0}, headers=admin).status_code == 200
    send(a, clock, s["id"], admin, WARM_UP + 1)
    on_a = ctx_of(a).registry.get(s["id"])
    assert on_a is not None and on_a.settings.floor_map_mmhg == 62.0 and on_a.settings.target_map_mmhg == 85.0


def test_the_infusion_enacted_on_one_instance_is_the_others_last_enacted_rate(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(3):
        send(b, clock, s["id"], admin, seq)
    clock.set(T0 + timedelta(seconds=6 * 3 - 1))
    r = a.post(f"/v1/sessions/{s['id']}/infusions", json={"rate_ml_min": 12.5, "by": "nurse"}, headers=admin)
    assert r.status_code == 201, r.text
    clock.set(T0 + timedelta(seconds=6 * 3))
    r = post(b, s["id"], admin, [reading(3, rate=None)])  # the pump reports no rate: the enacted one holds
    assert r.status_code == 200 and r.json()["accepted"] == 1, r.text
    runtime = ctx_of(b).registry.get(s["id"])
    assert runtime is not None and runtime.safety.last_enacted_rate_ml_min == 12.5
    with ctx_of(b).db.read() as db:
        assert repo.readings_by_seq(db, s["id"], [3])[3].delivered_rate_ml_min is None


def _store_version(
    ctx: ServiceContext, sid: str, parent_id: str, *, corrupt: bool = False
) -> ModelVersionRow:
    """What another instance's fine-tune swap commits: a new version and the session's pointer to it."""
    model = weights.private_copy(ctx.registry.base_model)
    with torch.no_grad():
        next(model.parameters()).add_(0.01)
    blob = weights.to_bytes(model)
    with ctx.db.write() as db:
        mv = ModelVersionRow(
            id=new_id("mv"),
            session_id=sid,
            version=f"{ctx.registry.base_version}/{sid}/ft{9 if corrupt else 1}",
            parent_id=parent_id,
            source="fine_tune",
            job_id=None,
            created_at=T0,
            metrics={},
            sha256="0" * 64 if corrupt else weights.sha256(blob),
            weights=blob,
        )
        db.add(mv)
        db.flush()
        row = repo.get_session(db, sid, for_update=True)
        assert row is not None
        row.model_version_id = mv.id
    return mv


def test_a_model_swapped_by_another_instance_is_used_from_the_next_reading(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        out = send(b, clock, s["id"], admin, seq)
    assert out["recommendation"]["model_version"] == s["model_version"]
    runtime = ctx_of(b).registry.get(s["id"])
    assert runtime is not None
    mv = _store_version(ctx_of(a), s["id"], runtime.model_version_id)
    out = send(b, clock, s["id"], admin, WARM_UP)
    assert out["recommendation"]["model_version"] == mv.version
    assert runtime.model_version_id == mv.id  # rebuilt in place: the same object, the current state
    assert weights.sha256(weights.to_bytes(runtime.model)) == mv.sha256
    assert b.get(f"/v1/sessions/{s['id']}", headers=admin).json()["model_version"] == mv.version
    # weights that fail their sha256 check are never run: 503 on every use, the session refused
    _store_version(ctx_of(a), s["id"], mv.id, corrupt=True)
    r = post(b, s["id"], admin, [reading(WARM_UP + 1)])
    assert r.status_code == 503 and r.json()["error"] == "model_integrity", r.text
    r = post(b, s["id"], admin, [reading(WARM_UP + 1)])
    assert r.status_code == 503 and r.json()["error"] == "model_integrity", r.text
    assert stored_seqs(ctx_of(a), s["id"]) == list(range(WARM_UP + 1))


def test_a_commit_lost_to_another_instance_is_rebuilt_and_retried(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock, monkeypatch: Any
) -> None:
    """a commits while b works on a batch with its cached copy (b reads no stamp first): b's append writes
    nothing, b rebuilds and tries again, so b's reading is stored once after a's (or answered as a's
    duplicate)."""
    from app.services import ingest

    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(b, clock, s["id"], admin, seq)
    real = ingest._classify
    interleave: list[int] = []

    def classify_then_let_a_commit(ctx: ServiceContext, runtime: Any, batch: Any) -> Any:
        out = real(ctx, runtime, batch)
        if ctx is ctx_of(b) and interleave:
            seq = interleave.pop()
            clock.set(T0 + timedelta(seconds=6 * seq))
            assert post(a, s["id"], admin, [reading(seq, 70.0 + seq % 5)]).status_code == 200
        return out

    monkeypatch.setattr(ingest, "_classify", classify_then_let_a_commit)
    rebuilt = rebuilds_on(ctx_of(b), monkeypatch)
    interleave.append(WARM_UP)
    out = send(b, clock, s["id"], admin, WARM_UP + 1)  # b's view: last seq WARM_UP - 1
    assert out["accepted"] == 1 and out["recommendation"]["after_seq"] == WARM_UP + 1
    assert rebuilt == [s["id"]]  # the append lost, one rebuild, the retry won
    interleave.append(WARM_UP + 2)
    out = send(b, clock, s["id"], admin, WARM_UP + 2)  # the same reading a stored meanwhile
    assert (
        out["accepted"] == 0 and out["duplicates"] == 1 and out["recommendation"]["after_seq"] == WARM_UP + 2
    )
    assert stored_seqs(ctx_of(a), s["id"]) == list(range(WARM_UP + 3))
    assert len(rebuilt) == 2

    # Another writer winning every time: after INGEST_ATTEMPTS tries the existing 409, nothing stored.
    monkeypatch.setattr(repo, "append_readings", lambda *args, **kwargs: False)
    clock.set(T0 + timedelta(seconds=6 * (WARM_UP + 3)))
    r = post(b, s["id"], admin, [reading(WARM_UP + 3)])
    assert r.status_code == 409 and r.json()["error"] == "seq_out_of_order", r.text
    assert len(rebuilt) == 2 + INGEST_ATTEMPTS - 1
    monkeypatch.undo()
    assert stored_seqs(ctx_of(a), s["id"]) == list(range(WARM_UP + 3))
    out = send(b, clock, s["id"], admin, WARM_UP + 3)
    assert out["accepted"] == 1 and out["status"] == "ok"


def accepted_result(model: Any) -> FineTuneResult:
    """An accepted ``fine_tune_transition`` result carrying ``model``."""
    return FineTuneResult(
        accepted=True,
        model=model,
        rmse_before_mmhg=2.0,
        rmse_after_mmhg=1.5,
        n_windows=4,
        epochs_run=1,
        reason="accepted",
        cancelled=False,
        gain_before_mmhg=1.0,
        gain_after_mmhg=1.0,
        gain_reference_mmhg=1.0,
    )


def test_a_job_left_by_a_dead_instance_is_adopted_and_its_swap_seen_everywhere(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock, monkeypatch: Any
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(a, clock, s["id"], admin, seq)
    ctx_b = ctx_of(b)
    with ctx_b.db.write() as db:  # what instance "dead" left behind: RUNNING, its lease run out
        db.add(
            JobRow(
                id="job_orphan",
                session_id=s["id"],
                kind="fine_tune",
                trigger="scheduled",
                slot_min=1.0,
                status="RUNNING",
                created_at=T0,
                params={"epochs": 1, "window_min": 2.0, "trigger_seq": WARM_UP - 1, "seed": 7},
                model_version_before=s["model_version"],
                claimed_by="dead",
                lease_until=repo.lease_now() - timedelta(seconds=1),
            )
        )
    import models.ssm.fine_tune as science

    def accepted(model: Any, *args: Any, **kwargs: Any) -> Any:  # a deterministic accepted fine-tune
        tuned = weights.private_copy(model)
        with torch.no_grad():
            next(tuned.parameters()).add_(0.01)
        return accepted_result(tuned)

    monkeypatch.setattr(science, "fine_tune_transition", accepted)
    assert ctx_b.registry.get(s["id"]) is None  # b never served this session
    assert finetune.adopt_orphans(ctx_b) == ["job_orphan"]
    job = job_done(b, admin, "job_orphan")
    assert job["status"] == "SUCCEEDED", job
    with ctx_b.db.read() as db:
        row = db.get(JobRow, "job_orphan")
        assert row is not None and row.claimed_by == "b"
        adopt = db.scalars(select(AuditRow).where(AuditRow.action == "fine_tune.adopt")).all()
        assert [(x.details["from_instance"], x.details["to_instance"]) for x in adopt] == [("dead", "b")]
    assert job["model_version_after"].endswith("/ft1")
    assert finetune.adopt_orphans(ctx_b) == []  # finished: nothing left to adopt
    # a's cached runtime sees the swap on its next reading (the stamp's model version moved)
    out = send(a, clock, s["id"], admin, WARM_UP)
    assert out["recommendation"]["model_version"] == job["model_version_after"]
    out = send(b, clock, s["id"], admin, WARM_UP + 1)
    assert out["recommendation"]["model_version"] == job["model_version_after"]


def test_a_job_is_not_swapped_over_a_version_another_instance_swapped_in(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock, monkeypatch: Any
) -> None:
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(a, clock, s["id"], admin, seq)
    import models.ssm.fine_tune as science

    parent = ctx_of(a).registry.get(s["id"])
    assert parent is not None
    parent_id = parent.model_version_id
    swapped: list[ModelVersionRow] = []

    def meanwhile(model: Any, *args: Any, **kwargs: Any) -> Any:  # b swaps while a trains
        swapped.append(_store_version(ctx_of(b), s["id"], parent_id))
        return accepted_result(weights.private_copy(model))

    monkeypatch.setattr(science, "fine_tune_transition", meanwhile)
    r = a.post(f"/v1/sessions/{s['id']}/fine-tunes", json={"epochs": 1}, headers=admin)
    assert r.status_code == 202, r.text
    job = job_done(a, admin, r.json()["id"])
    assert job["status"] == "FAILED" and "model version changed" in job["error"], job
    assert a.get(f"/v1/sessions/{s['id']}", headers=admin).json()["model_version"] == swapped[0].version


def test_the_watchdog_of_an_instance_whose_copy_is_behind_judges_the_stored_stream(
    settings: Settings, clock: ManualClock
) -> None:
    """b served the session once, then a took the readings: b's copy looks silent, but the stream is
    alive, so b's watchdog raises no stale-data alarm; once the stream really stops, it does (even with
    a gone). The watchdogs run only when called here, so the manual clock cannot move under a pass."""
    quiet = {"job_lease_s": 600.0, "watchdog_period_s": 3600.0}
    a_app = create_app(
        settings.model_copy(update={"instance_id": "a", "shared_database": True, **quiet}), clock=clock
    )
    b_app = create_app(
        settings.model_copy(update={"instance_id": "b", "shared_database": True, **quiet}), clock=clock
    )
    with TestClient(a_app) as a, TestClient(b_app) as b:
        admin = bearer(settings.admin_token_file.read_text().strip())
        s = new_session(a, admin, fine_tune={"enabled": False})
        for seq in range(WARM_UP):
            send(b, clock, s["id"], admin, seq)
        for seq in range(WARM_UP, WARM_UP + 6):  # 36 s on a: b's copy is 3 sample intervals behind
            send(a, clock, s["id"], admin, seq)
            watch_once(ctx_of(a))
        on_b = ctx_of(b).registry.get(s["id"])
        assert on_b is not None and on_b.last_seq == WARM_UP - 1
        assert on_b.safety.monitor.is_stale(clock.now().timestamp())  # b's copy alone would alarm
        watch_once(ctx_of(b))

        def stale_alarms() -> int:
            with ctx_of(a).db.read() as db:
                query = select(AlarmRow).where(AlarmRow.session_id == s["id"], AlarmRow.type == "stale_data")
                return len(db.scalars(query).all())

        assert stale_alarms() == 0
        # judged on the stored stream: its newest reading is fresh, so the copy is not even rebuilt
        assert on_b.last_seq == WARM_UP - 1
        clock.advance(60)  # nobody sends anything any more; a's watchdog does not run (a is "gone")
        watch_once(ctx_of(b))
        assert stale_alarms() == 1
        assert on_b.last_seq == WARM_UP + 5  # rebuilt to judge the stored stream exactly


def test_a_result_of_a_job_another_instance_took_over_is_dropped(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock, monkeypatch: Any
) -> None:
    """a trained past its lease (a long pause) and b adopted the job meanwhile: a's result is not
    stored and does not overwrite the job b now holds."""
    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(a, clock, s["id"], admin, seq)
    import models.ssm.fine_tune as science

    def taken_over_meanwhile(model: Any, *args: Any, **kwargs: Any) -> Any:
        with ctx_of(b).db.write() as db:  # b adopts the job while a trains
            row = repo.get_job(db, "job_paused", for_update=True)
            assert row is not None
            row.claimed_by, row.lease_until = "b", repo.lease_deadline(600.0)
        return accepted_result(weights.private_copy(model))

    monkeypatch.setattr(science, "fine_tune_transition", taken_over_meanwhile)
    with ctx_of(a).db.write() as db:
        db.add(
            JobRow(
                id="job_paused",
                session_id=s["id"],
                kind="fine_tune",
                trigger="on_demand",
                status="PENDING",
                created_at=T0,
                params={"epochs": 1, "window_min": 2.0, "trigger_seq": WARM_UP - 1, "seed": 7},
                model_version_before=s["model_version"],
                claimed_by="a",
                lease_until=repo.lease_deadline(600.0),
            )
        )
    finetune._run(ctx_of(a), "job_paused", lambda: False)
    with ctx_of(a).db.read() as db:
        row = db.get(JobRow, "job_paused")
        assert row is not None and (row.status, row.claimed_by, row.model_version_after) == (
            "RUNNING",
            "b",
            None,
        )
        session_row = repo.get_session(db, s["id"])
        assert (
            session_row is not None
            and session_row.model_version_id == ctx_of(a).registry.get(s["id"]).model_version_id
        )  # type: ignore[union-attr]
        assert repo.count_fine_tuned_versions(db, s["id"]) == 0


def test_an_ingest_reads_no_stamp_while_its_copy_is_current(
    settings: Settings, clock: ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Accepted batches read no stamp on either backend, shared or not (the conditional append checks
    it at the commit); on a shared database a batch of repeats, whose answer does not reach the append,
    reads it once."""
    reads: list[str] = []
    real = cache.read_stamp
    monkeypatch.setattr(cache, "read_stamp", lambda ctx, sid: (reads.append(sid), real(ctx, sid))[1])
    with TestClient(create_app(settings, clock=clock)) as client:
        admin = bearer(settings.admin_token_file.read_text().strip())
        sid = new_session(client, admin)["id"]
        for seq in range(3):
            send(client, clock, sid, admin, seq)
        assert reads == []
        again = post(client, sid, admin, [reading(2, 70.0 + 2 % 5)])
        assert again.status_code == 200 and again.json()["duplicates"] == 1
        shared = cache.database_shared(ctx_of(client))
    assert shared == (ctx_of(client).db.backend != "sqlite")
    assert len(reads) == (1 if shared else 0)


def test_a_batch_refused_by_a_stale_copy_is_judged_again_on_the_stored_session(
    pair: tuple[TestClient, TestClient], admin: dict[str, str], clock: ManualClock
) -> None:
    """b's copy is behind (a took readings since): a reading b's copy would refuse as a jump of more than
    a day past its last one is judged against the stored session after one rebuild, and accepted."""
    from app.services.timecheck import MAX_FORWARD_JUMP_S

    a, b = pair
    s = new_session(a, admin, fine_tune={"enabled": False})
    for seq in range(WARM_UP):
        send(b, clock, s["id"], admin, seq)
    step = timedelta(seconds=0.9 * MAX_FORWARD_JUMP_S)
    last_time = T0 + timedelta(seconds=6 * (WARM_UP - 1))
    for seq in (WARM_UP, WARM_UP + 1):  # a's two readings, each less than a day after the one before
        last_time += step
        clock.set(last_time)
        r = a.post(
            f"/v1/sessions/{s['id']}/readings",
            json={"readings": [{**reading(seq, 71.0), "time": last_time.isoformat()}]},
            headers=admin,
        )
        assert r.status_code == 200, r.text
    clock.set(last_time + timedelta(seconds=6))
    r = b.post(
        f"/v1/sessions/{s['id']}/readings",
        json={
            "readings": [
                {**reading(WARM_UP + 2, 72.0), "time": (last_time + timedelta(seconds=6)).isoformat()}
            ]
        },
        headers=admin,
    )  # 1.8 days after the newest reading b's copy holds
    assert r.status_code == 200 and r.json()["accepted"] == 1, r.text
    assert stored_seqs(ctx_of(a), s["id"])[-3:] == [WARM_UP, WARM_UP + 1, WARM_UP + 2]
