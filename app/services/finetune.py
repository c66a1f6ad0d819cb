"""Fine-tune jobs: scheduled per session and on demand; train a copy in the job worker, validate, swap
under the session lock, bump the model version and store the weights."""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
from collections.abc import Callable
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.engine import Database
from app.db.tables import JobRow, ModelVersionRow, SessionRow
from app.errors import Conflict, NotReady, TooManyJobs
from app.ids import new_id
from app.jsonsafe import finite_or_none
from app.runtime import weights
from app.runtime.patient import PatientRuntime
from app.schemas.enums import TERMINAL_JOB_STATES, JobStatus, JobTrigger
from app.schemas.jobs import FineTuneRequest, JobList, JobOut
from app.schemas.sessions import FineTuneSchedule
from app.services import alarms, audit, cache, frames
from app.services.auth import Principal, require_role, require_session_access, visible
from app.services.context import ServiceContext
from app.services.sessions import open_runtime_checked

log = logging.getLogger(__name__)
# The held-back slice of fine_tune_transition (its default holdback_fraction) and the fewest valid
# (unflagged) readings in it that make its RMSE gate mean anything.
HOLDBACK_FRACTION = 0.2
MIN_VALID_HELD_BACK = 30
RESTART_REASON = "the server stopped while this job was pending or running; start a new fine-tune"


def session_seed(session_id: str) -> int:
    """A stable non-negative seed per session (the fine-tune seed derives from it and the trigger seq)."""
    return int(hashlib.sha256(session_id.encode()).hexdigest()[:7], 16)


def job_seed(session_id: str, trigger_seq: int, seed: int | None = None) -> int:
    """The job's seed: from the session's ``fine_tune.seed`` if set (reproducible runs), else its id."""
    from models.simulation.engine import derive_seed

    return derive_seed(session_seed(session_id) if seed is None else int(seed), trigger_seq)


def schedule_slots(fine_tune: FineTuneSchedule) -> list[float]:
    if not fine_tune.enabled:
        return []
    start, every, stop = fine_tune.start_min, fine_tune.every_min, fine_tune.stop_min
    slots = []
    t = start
    while t <= stop + 1e-9:
        slots.append(round(t, 6))
        t += every
    return slots


def maybe_schedule(ctx: ServiceContext, runtime: PatientRuntime, reading_time: datetime) -> None:
    """Called after each ingest: start the latest due slot's fine-tune unless done or one is active."""
    if runtime.first_reading_time is None or runtime.last_seq is None:
        return
    session_min = (reading_time - runtime.first_reading_time).total_seconds() / 60.0
    due = [s for s in schedule_slots(runtime.settings.fine_tune) if s <= session_min + 1e-9]
    if not due:
        return
    slot = max(due)
    with ctx.db.read() as db:
        if slot in repo.scheduled_slots(db, runtime.session_id) or repo.active_job(db, runtime.session_id):
            return
    if not ctx.jobs.has_room():
        log.warning(
            "job queue full: scheduled fine-tune of %s at %.1f min deferred", runtime.session_id, slot
        )
        return
    _create_and_submit(
        ctx,
        None,
        runtime,
        trigger="scheduled",
        slot=slot,
        epochs=runtime.settings.fine_tune.epochs,
        window_min=runtime.settings.fine_tune.window_min,
    )


def request(ctx: ServiceContext, principal: Principal, session_id: str, body: FineTuneRequest) -> JobOut:
    runtime = open_runtime_checked(ctx, principal, session_id, "admin", "clinician")
    with runtime.lock:
        cache.refresh(ctx, runtime)  # the trigger seq and version another instance may have moved on
    if runtime.last_seq is None:
        raise Conflict("no readings yet: nothing to fine-tune on", code="no_data")
    with ctx.db.read() as db:
        if repo.active_job(db, session_id) is not None:
            raise Conflict("the session already has a pending or running job", code="job_already_active")
    if not ctx.jobs.has_room():
        raise TooManyJobs("the fine-tune queue is full; try again later")
    ft = runtime.settings.fine_tune
    return _create_and_submit(
        ctx,
        principal,
        runtime,
        trigger="on_demand",
        slot=None,
        epochs=int(body.epochs or ft.epochs),
        window_min=float(body.window_min or ft.window_min),
    )


def _create_and_submit(
    ctx: ServiceContext,
    principal: Principal | None,
    runtime: PatientRuntime,
    *,
    trigger: JobTrigger,
    slot: float | None,
    epochs: int,
    window_min: float,
) -> JobOut:
    if ctx.settings.fine_tune_epochs_cap is not None:
        epochs = min(epochs, ctx.settings.fine_tune_epochs_cap)
    now = ctx.clock.now()
    trigger_seq = int(runtime.last_seq or 0)
    params = {
        "epochs": epochs,
        "window_min": window_min,
        "trigger_seq": trigger_seq,
        "seed": job_seed(runtime.session_id, trigger_seq, runtime.settings.fine_tune.seed),
    }
    row = JobRow(
        id=new_id("job"),
        session_id=runtime.session_id,
        kind="fine_tune",
        trigger=trigger,
        slot_min=slot,
        status="PENDING",
        created_at=now,
        params=params,
        model_version_before=runtime.model_version,
        claimed_by=ctx.settings.instance_id,  # reserved for this instance's runner until it claims it
        lease_until=repo.lease_deadline(ctx.settings.job_lease_s),
    )
    with ctx.db.write() as db:
        db.add(row)
        audit.record(
            db,
            principal,
            "fine_tune.request",
            at=now,
            session_id=runtime.session_id,
            model_version=runtime.model_version,
            details={"job_id": row.id, "trigger": trigger, **params},
        )
    _publish(ctx, row)
    if not ctx.jobs.submit(row.id, lambda should_stop: _run(ctx, row.id, should_stop)):
        _finish(ctx, row.id, "FAILED", error="the job queue was full")
    return JobOut.model_validate(row)


def _publish(ctx: ServiceContext, row: JobRow) -> None:
    ctx.broker.publish(row.session_id, frames.job(row))


def _finish(
    ctx: ServiceContext,
    job_id: str,
    status: JobStatus,
    *,
    error: str | None = None,
    result: dict[str, Any] | None = None,
) -> None:
    with ctx.db.write() as db:
        row = repo.get_job(db, job_id, for_update=True)
        assert row is not None
        if row.status in TERMINAL_JOB_STATES:
            log.warning("job %s is already %s; not marking it %s", job_id, row.status, status)
            return  # a terminal state is never overwritten (another instance may have finished it)
        row.status = status
        row.finished_at = ctx.clock.now()
        row.error = error
        if result is not None:
            row.result = result
    _publish(ctx, row)


def training_data(
    ctx: ServiceContext, session_id: str, trigger_seq: int, n_readings: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The latest ``n_readings`` before the trigger as (y[j], u[j]) with u[j] running over [t_j, t_j+1):
    u[j] is the rate the next reading reports as delivered (the trigger reading supplies the last one)."""
    y, u, mask, _ = _training_rows(ctx, session_id, trigger_seq, n_readings)
    return y, u, mask


def _training_rows(
    ctx: ServiceContext, session_id: str, trigger_seq: int, n_readings: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[int]]:
    """``training_data`` and the seqs of its readings."""
    with ctx.db.read() as db:
        rows = [r for r in repo.recent_readings_upto(db, session_id, trigger_seq, n_readings + 1)]
    if len(rows) < 2:
        return np.zeros(0), np.zeros(0), None, []
    ys, us, bad = [], [], []
    last_good = next((r.map_mmhg for r in rows if r.used_by_model), rows[0].map_mmhg)
    last_rate = 0.0
    for current, following in itertools.pairwise(rows):
        if current.used_by_model:
            last_good = current.map_mmhg
        ys.append(last_good)
        bad.append(not current.used_by_model)
        rate = following.delivered_rate_ml_min
        last_rate = last_rate if rate is None else rate
        us.append(last_rate)
    mask = np.asarray(bad, dtype=bool)
    seqs = [int(r.seq) for r in rows[:-1]]
    return (
        np.asarray(ys, dtype=np.float64),
        np.asarray(us, dtype=np.float64),
        (mask if mask.any() else None),
        seqs,
    )


def _run(ctx: ServiceContext, job_id: str, should_stop: Any) -> None:
    try:
        with ctx.db.write() as db:
            row = repo.claim_job(
                db,
                job_id,
                ctx.settings.instance_id,
                repo.lease_now(),
                ctx.settings.job_lease_s,
                started_at=ctx.clock.now(),
            )
            if row is None:
                return  # cancelled while queued (or another instance holds it)
        _execute(ctx, row, should_stop)
    except Exception as exc:
        log.exception("fine-tune job %s failed", job_id)
        _finish(ctx, job_id, "FAILED", error=f"{type(exc).__name__}: {exc}")


def _execute(ctx: ServiceContext, row: JobRow, should_stop: Any) -> None:
    """Run a job this instance has claimed (its own, or one adopted after its holder's lease ran out)."""
    try:
        _train(ctx, row, should_stop)
    except Exception as exc:
        log.exception("fine-tune job %s failed", row.id)
        _finish(ctx, row.id, "FAILED", error=f"{type(exc).__name__}: {exc}")


def _train(ctx: ServiceContext, row: JobRow, should_stop: Any) -> None:
    from models.safety import fine_tune_rejected_alarm
    from models.ssm.fine_tune import fine_tune_transition

    job_id = row.id
    _publish(ctx, row)
    # The session need not be cached here (a job adopted from a dead instance): load it like a request.
    runtime = cache.get_or_load(ctx, row.session_id)
    if runtime is None:
        _finish(ctx, job_id, "FAILED", error="the session was closed")
        return
    with runtime.lock:
        try:
            cache.refresh(ctx, runtime)  # train on the session's current stored model version
        except (Conflict, NotReady) as exc:
            _finish(ctx, job_id, "FAILED", error=f"the session cannot be served: {exc}")
            return
        base = weights.private_copy(runtime.model)
        version_before, parent_id = runtime.model_version, runtime.model_version_id
        interval_s = runtime.settings.sample_interval_s
    params = row.params
    n = max(2, round(float(params["window_min"]) * 60.0 / interval_s))
    y, u, mask, seqs = _training_rows(ctx, row.session_id, int(params["trigger_seq"]), n)
    refusal = held_back_refusal(y, mask)
    if refusal is not None:
        refused: dict[str, Any] = {
            "accepted": False,
            "rmse_before_mmhg": None,
            "rmse_after_mmhg": None,
            "n_windows": 0,
            "epochs_run": 0,
            "reason": refusal,
            "n_readings": int(y.size),
        }
        _reject(ctx, runtime, job_id, refused, fine_tune_rejected_alarm)
        return
    # the controller's disturbance estimates at the window's readings, when it solved at every one
    with runtime.lock:
        disturbance = runtime.disturbance_for(seqs)
    result = fine_tune_transition(
        base,
        y,
        u,
        epochs=int(params["epochs"]),
        seed=int(params["seed"]),
        should_stop=should_stop,
        artefact_mask=mask,
        reference=ctx.registry.base_model,
        disturbance_ml_min=disturbance,
    )
    summary: dict[str, Any] = {
        "accepted": bool(result.accepted),
        # NaN when there was too little data or the job was cancelled before an evaluation.
        "rmse_before_mmhg": finite_or_none(float(result.rmse_before_mmhg)),
        "rmse_after_mmhg": finite_or_none(float(result.rmse_after_mmhg)),
        "n_windows": int(result.n_windows),
        "epochs_run": int(result.epochs_run),
        "reason": str(result.reason),
        "n_readings": int(y.size),
        "gain_before_mmhg": finite_or_none(result.gain_before_mmhg),
        "gain_after_mmhg": finite_or_none(result.gain_after_mmhg),
        "gain_reference_mmhg": finite_or_none(result.gain_reference_mmhg),
        "checks": result.checks,
    }
    if result.cancelled or should_stop():
        _finish(ctx, job_id, "CANCELLED", result=summary)
        return
    if not _swappable(result):
        _reject(ctx, runtime, job_id, summary, fine_tune_rejected_alarm)
        return
    _swap(ctx, runtime, job_id, result.model, summary, version_before, parent_id)


def held_back_refusal(y: np.ndarray, mask: np.ndarray | None) -> str | None:
    """Why the gate could not judge a fine-tune on this data, or None: when readings of the held-back
    slice (the last HOLDBACK_FRACTION) are flagged, at least MIN_VALID_HELD_BACK must remain unflagged,
    or a "0.000 -> 0.000" RMSE on carried-forward values would pass it (defence in depth beside the
    gate in models/ssm/fine_tune.py, which owns the full rule)."""
    n_hold = round(HOLDBACK_FRACTION * y.size)
    flagged = 0 if mask is None else int(np.count_nonzero(np.asarray(mask, dtype=bool)[y.size - n_hold :]))
    valid = n_hold - flagged
    # Clean but short data is the science gate's call; flags eating the slice are refused here.
    if flagged == 0 or valid >= MIN_VALID_HELD_BACK:
        return None
    return (
        f"refused: too few valid held-back readings ({valid} of {n_hold} unflagged, "
        f"need {MIN_VALID_HELD_BACK}); the current model stays in use"
    )


def _still_ours(ctx: ServiceContext, row: JobRow) -> bool:
    """The job (read FOR UPDATE) is still this instance's to finish: if its lease ran out while it
    trained (a pause longer than the lease), another instance may have adopted it."""
    if row.status == "RUNNING" and row.claimed_by == ctx.settings.instance_id:
        return True
    log.warning(
        "job %s was taken over (%s, held by %s): its result is dropped", row.id, row.status, row.claimed_by
    )
    return False


def _swappable(result: Any) -> bool:
    """Swap only an accepted result with a finite, real comparison behind it (never a refused one)."""
    if not bool(result.accepted) or bool(getattr(result, "refused", False)):
        return False
    if "refused" in str(result.reason).lower() or int(result.n_windows) <= 0:
        return False
    before, after = float(result.rmse_before_mmhg), float(result.rmse_after_mmhg)
    return bool(np.isfinite(before) and np.isfinite(after))


def _reject(
    ctx: ServiceContext, runtime: PatientRuntime, job_id: str, summary: dict[str, Any], make_alarm: Any
) -> None:
    now = ctx.clock.now()
    # The alarm text formats the RMSEs; a missing one (too little data) reads "nan" there, null in detail.
    before, after = (
        math.nan if v is None else v for v in (summary["rmse_before_mmhg"], summary["rmse_after_mmhg"])
    )
    spec = make_alarm(summary["reason"], before, after, now_s=now.timestamp())
    with ctx.db.write() as db:
        row = repo.get_job(db, job_id, for_update=True)
        assert row is not None
        if not _still_ours(ctx, row):
            return
        row.status, row.finished_at, row.result = "SUCCEEDED", now, summary
        stored = alarms.store_specs(db, runtime.session_id, [spec], now)
        audit.record(
            db,
            None,
            "fine_tune.rejected",
            at=now,
            session_id=runtime.session_id,
            model_version=runtime.model_version,
            details={"job_id": job_id, **summary},
        )
    _publish(ctx, row)
    alarms.publish(ctx, stored)


def _swap(
    ctx: ServiceContext,
    runtime: PatientRuntime,
    job_id: str,
    model: Any,
    summary: dict[str, Any],
    version_before: str,
    parent_id: str,
) -> None:
    blob = weights.to_bytes(model)
    with runtime.lock:
        if not runtime.open:
            _finish(ctx, job_id, "FAILED", error="the session was closed during the fine-tune")
            return
        now = ctx.clock.now()
        stored: tuple[JobRow, ModelVersionRow] | None = None
        with ctx.db.write() as db:
            job_row = repo.get_job(db, job_id, for_update=True)
            assert job_row is not None
            if not _still_ours(ctx, job_row):
                return
            session_row = repo.get_session(db, runtime.session_id, for_update=True)
            assert session_row is not None
            # Another instance may have closed the session or swapped in a version meanwhile: then this
            # result is not the successor of the version it was trained from, and is not stored.
            if session_row.status == "open" and session_row.model_version_id == parent_id:
                stored = _store_swap(
                    ctx, db, session_row, job_row, blob, summary, version_before, parent_id, now
                )
        if stored is None:
            _finish(
                ctx,
                job_id,
                "FAILED",
                error="the session's model version changed or the session was closed during the fine-tune",
            )
            return
        row, mv = stored
        # Committed: now the live session uses it (still under the lock, so no solve sees half a swap).
        runtime.swap_model(model, mv.version, mv.id)
    _publish(ctx, row)


def _store_swap(
    ctx: ServiceContext,
    db: Session,
    session_row: SessionRow,
    row: JobRow,
    blob: bytes,
    summary: dict[str, Any],
    version_before: str,
    parent_id: str,
    now: datetime,
) -> tuple[JobRow, ModelVersionRow]:
    """The new version, the session's pointer to it, the job's result and the audit entry (one transaction)."""
    session_id, job_id = session_row.id, row.id
    count = repo.count_fine_tuned_versions(db, session_id)
    base = ctx.registry.base_version if parent_id is None else version_before.split("/")[0]
    version = f"{base}/{session_id}/ft{count + 1}"
    mv = ModelVersionRow(
        id=new_id("mv"),
        session_id=session_id,
        version=version,
        parent_id=parent_id,
        source="fine_tune",
        job_id=job_id,
        created_at=now,
        metrics=summary,
        sha256=weights.sha256(blob),
        weights=blob,
    )
    db.add(mv)
    db.flush()
    session_row.model_version_id = mv.id
    session_row.updated_at = now
    row.status, row.finished_at, row.result, row.model_version_after = "SUCCEEDED", now, summary, version
    audit.record(
        db,
        None,
        "model.swap",
        at=now,
        session_id=session_id,
        model_version=version,
        details={"job_id": job_id, "from": version_before, "to": version, **summary},
    )
    return row, mv


def get(ctx: ServiceContext, principal: Principal, job_id: str) -> JobOut:
    with ctx.db.read() as db:
        row = visible(db, principal, repo.get_job(db, job_id), "job", job_id)
        return JobOut.model_validate(row)


def list_for_session(ctx: ServiceContext, principal: Principal, session_id: str) -> JobList:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        return JobList(items=[JobOut.model_validate(r) for r in repo.session_jobs(db, session_id)])


def cancel(ctx: ServiceContext, principal: Principal, job_id: str) -> JobOut:
    now = ctx.clock.now()
    with ctx.db.write() as db:
        row = visible(db, principal, repo.get_job(db, job_id, for_update=True), "job", job_id)
        require_role(principal, "admin", "clinician")
        if row.status in TERMINAL_JOB_STATES:
            raise Conflict(f"job is already {row.status}", code="job_not_cancellable")
        if row.status == "PENDING":
            row.status, row.finished_at, row.error = "CANCELLED", now, "cancelled before it started"
        audit.record(
            db,
            principal,
            "fine_tune.cancel",
            at=now,
            session_id=row.session_id,
            model_version=row.model_version_before,
            details={"job_id": job_id, "status": row.status},
        )
    ctx.jobs.request_stop(job_id)  # a RUNNING job stops at its next epoch and records CANCELLED
    if row.status == "CANCELLED":
        _publish(ctx, row)
    return JobOut.model_validate(row)


def _executor(ctx: ServiceContext, row: JobRow) -> Callable[[Callable[[], bool]], None]:
    def work(should_stop: Callable[[], bool]) -> None:
        _execute(ctx, row, should_stop)

    return work


def adopt_orphans(ctx: ServiceContext) -> list[str]:
    """Claim and run the fine-tune jobs whose holder's lease ran out (its instance died), while this
    instance's job queue has room; the ids adopted. Each is claimed in its own transaction (FOR UPDATE
    SKIP LOCKED), so two instances sweeping at once never take the same job, and audited."""
    adopted: list[str] = []
    while ctx.jobs.has_room():
        with ctx.db.write() as db:
            claimed = repo.claim_orphaned_job(
                db, ctx.settings.instance_id, repo.lease_now(), ctx.settings.job_lease_s, kind="fine_tune"
            )
            if claimed is None:
                break
            row, previous = claimed
            audit.record(
                db,
                None,
                "fine_tune.adopt",
                at=ctx.clock.now(),
                session_id=row.session_id,
                model_version=row.model_version_before,
                details={
                    "job_id": row.id,
                    "from_instance": previous,
                    "to_instance": ctx.settings.instance_id,
                },
            )
        log.warning("adopted fine-tune job %s of instance %s (its lease ran out)", row.id, previous)
        if not ctx.jobs.submit(row.id, _executor(ctx, row)):
            _finish(ctx, row.id, "FAILED", error="the job queue was full")
        adopted.append(row.id)
    return adopted


def fail_interrupted(ctx: ServiceContext) -> list[str]:
    # several instances may share a PostgreSQL database: leave jobs a live instance holds alone
    owner = None if ctx.db.backend == "sqlite" else ctx.settings.instance_id
    return fail_interrupted_in(ctx.db, ctx.clock.now(), owner)


def fail_interrupted_in(database: Database, now: datetime, owner: str | None) -> list[str]:
    """Start-up, before this process (or `serve`'s workers) runs any job: the active jobs a previous run
    left (``owner`` None: every one; else ``repositories.fail_interrupted_jobs``) marked FAILED, audited."""
    with database.write() as db:
        ids = repo.fail_interrupted_jobs(db, now, RESTART_REASON, owner=owner, lease_now=repo.lease_now())
        for job_id in ids:
            audit.record(db, None, "fine_tune.interrupted", at=now, details={"job_id": job_id})
    return ids
