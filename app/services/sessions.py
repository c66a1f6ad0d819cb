"""Sessions: create, read, update, mode, close; start-up restore of every open session."""

from __future__ import annotations

import contextlib
import logging

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.tables import ModelVersionRow, SessionRow
from app.errors import Conflict, Invalid, NotFound, NotReady, RateLimited
from app.ids import new_id
from app.runtime import weights
from app.runtime.patient import PatientRuntime, PatientSettings
from app.schemas.enums import Role, SessionStatus
from app.schemas.jobs import ModelVersionList, ModelVersionOut
from app.schemas.sessions import ModeChange, SessionCreate, SessionOut, SessionPage, SessionUpdate
from app.services import audit, cache
from app.services.auth import Principal, require_role, require_session_access, visible_session_ids
from app.services.context import ServiceContext

log = logging.getLogger(__name__)


def ensure_base_version(ctx: ServiceContext) -> str:
    """The shipped weights as a model_versions row (stored, so sessions survive a checkpoint change)."""
    reg = ctx.registry
    with ctx.db.write() as db:
        row = repo.model_version_by_name(db, reg.base_version)
        if row is None:
            blob = weights.to_bytes(reg.base_model)
            row = ModelVersionRow(
                id=new_id("mv"),
                session_id=None,
                version=reg.base_version,
                parent_id=None,
                source="shipped",
                job_id=None,
                created_at=ctx.clock.now(),
                metrics={},
                sha256=weights.sha256(blob),
                weights=blob,
            )
            row = repo.add_model_version_once(db, row)  # another instance may be storing it right now
        return row.id


def session_out(ctx: ServiceContext, db: Session, row: SessionRow) -> SessionOut:
    """The session as served, with the model version it runs (the live one if it is open)."""
    runtime = ctx.registry.get(row.id)
    if runtime is not None and runtime.model_version_id == row.model_version_id:
        version = runtime.model_version
    else:  # not cached here, or cached behind another instance's swap: the stored one
        mv = repo.get_model_version(db, row.model_version_id)
        version = mv.version if mv else "unknown"
    return SessionOut.from_row(row, version)


def create(ctx: ServiceContext, principal: Principal, body: SessionCreate) -> SessionOut:
    require_role(principal, "admin", "clinician")
    if body.u_max_ml_min > ctx.settings.absolute_max_rate_ml_min:
        raise Invalid(
            f"u_max_ml_min exceeds the system cap RDSS_ABSOLUTE_MAX_RATE_ML_MIN={ctx.settings.absolute_max_rate_ml_min:g}",
            field="u_max_ml_min",
        )
    if ctx.admission is not None:
        ctx.admission.admit_session_create(principal.token_id)
    now = ctx.clock.now()
    base_id = ensure_base_version(ctx)
    with ctx.db.write() as db:
        cap = ctx.admission.max_open_sessions_per_token if ctx.admission is not None else None
        if cap is not None and repo.open_sessions_created_by(db, principal.token_id) >= cap:
            raise RateLimited(
                f"this token already has {cap} open sessions (RDSS_MAX_OPEN_SESSIONS_PER_TOKEN); close one first",
                retry_after_s=60.0,
                code="too_many_open_sessions",
            )
        row = SessionRow(
            id=new_id("ses"),
            **body.model_dump(),
            status="open",
            model_version_id=base_id,
            last_seq=None,
            readings_count=0,
            created_by_token_id=principal.token_id,
            created_at=now,
            updated_at=now,
        )
        db.add(row)
        db.flush()
        if principal.role == "clinician":
            repo.add_grant(db, principal.token_id, row.id)
        audit.record(
            db,
            principal,
            "session.create",
            at=now,
            session_id=row.id,
            model_version=ctx.registry.base_version,
            details={"settings": body.model_dump()},
        )
    # The runtime exists only once the row is committed.
    model = weights.private_copy(ctx.registry.base_model)
    ctx.registry.install(ctx.registry.make(row, model=model, model_version=ctx.registry.base_version))
    return SessionOut.from_row(row, ctx.registry.base_version)


def get(ctx: ServiceContext, principal: Principal, session_id: str) -> SessionOut:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        row = repo.get_session(db, session_id)
        assert row is not None
        return session_out(ctx, db, row)


def list_page(
    ctx: ServiceContext, principal: Principal, *, status: SessionStatus | None, limit: int, offset: int
) -> SessionPage:
    with ctx.db.read() as db:
        rows, total = repo.list_sessions(
            db, status=status, visible_ids=visible_session_ids(db, principal), limit=limit, offset=offset
        )
        return SessionPage(
            items=[session_out(ctx, db, r) for r in rows], total=total, limit=limit, offset=offset
        )


def update(ctx: ServiceContext, principal: Principal, session_id: str, body: SessionUpdate) -> SessionOut:
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    now = ctx.clock.now()
    runtime = ctx.registry.get(session_id)
    lock = runtime.lock if runtime is not None else None
    if lock is not None:
        lock.acquire()
    try:
        with ctx.db.write() as db:
            require_session_access(db, principal, session_id, "admin", "clinician")
            row = repo.get_session(db, session_id, for_update=True)  # other instances write it too
            assert row is not None
            if row.status != "open":
                raise Conflict("the session is closed", code="session_closed")
            current = PatientSettings.model_validate(row)
            updated = PatientSettings.model_validate({**current.model_dump(), **changes})
            if updated.floor_map_mmhg >= updated.target_map_mmhg:
                raise Invalid("floor_map_mmhg must be below target_map_mmhg", field="floor_map_mmhg")
            if updated.u_max_ml_min > ctx.settings.absolute_max_rate_ml_min:
                raise Invalid("u_max_ml_min exceeds RDSS_ABSOLUTE_MAX_RATE_ML_MIN", field="u_max_ml_min")
            if updated.safety.clock != current.safety.clock:
                raise Invalid(
                    "safety.clock is set when the session is created and cannot change",
                    field="safety.clock",
                )
            before = current.model_dump()
            for key, value in changes.items():
                setattr(row, key, value)
            row.updated_at = now
            db.flush()
            revision = repo.bump_revision(db, session_id)
            if runtime is not None:
                _apply_settings(ctx, runtime, updated)
                cache.note_revision(runtime, revision)
            audit.record(
                db,
                principal,
                "session.update",
                at=now,
                session_id=session_id,
                model_version=runtime.model_version if runtime else None,
                details={"before": {k: before[k] for k in changes}, "after": changes},
            )
            return session_out(ctx, db, row)
    finally:
        if lock is not None:
            lock.release()


def _apply_settings(ctx: ServiceContext, runtime: PatientRuntime, settings: PatientSettings) -> None:
    from models.safety import SessionSafety

    runtime.settings = settings
    cfg = runtime.settings.safety_config(
        ctx.settings.absolute_max_rate_ml_min, ctx.settings.future_tolerance_s
    )
    # Keep the monitor's history and the volume ledger; only the limits change.
    old = runtime.safety
    fresh = SessionSafety(cfg, mode=old.mode, last_enacted_rate_ml_min=old.last_enacted_rate_ml_min)
    fresh.monitor = old.monitor
    fresh.state = old.state
    runtime.safety = fresh
    runtime.rebuild_controller()


def set_mode(ctx: ServiceContext, principal: Principal, session_id: str, body: ModeChange) -> SessionOut:
    from models.safety import Mode

    now = ctx.clock.now()
    # Access first: another owner's closed session is a 404, not a 409 that reveals it exists.
    runtime = open_runtime_checked(ctx, principal, session_id, "admin", "clinician")
    with runtime.lock, ctx.db.write() as db:
        require_session_access(db, principal, session_id, "admin", "clinician")
        row = repo.get_session(db, session_id, for_update=True)  # other instances write it too
        assert row is not None
        if row.status != "open":
            raise Conflict("the session is closed", code="session_closed")
        before = row.mode
        row.mode = body.mode
        row.updated_at = now
        db.flush()
        revision = repo.bump_revision(db, session_id)
        runtime.settings = runtime.settings.model_copy(update={"mode": body.mode})
        runtime.safety.set_mode(Mode(body.mode))
        cache.note_revision(runtime, revision)
        audit.record(
            db,
            principal,
            "session.mode",
            at=now,
            session_id=session_id,
            model_version=runtime.model_version,
            details={"from": before, "to": body.mode, "by": body.by, "reason": body.reason},
        )
        return session_out(ctx, db, row)


def close(ctx: ServiceContext, principal: Principal, session_id: str) -> SessionOut:
    now = ctx.clock.now()
    runtime = ctx.registry.get(session_id)
    # Lock order everywhere: the session lock first, then the database write transaction.
    with runtime.lock if runtime is not None else contextlib.nullcontext():
        with ctx.db.write() as db:
            require_session_access(db, principal, session_id, "admin", "clinician")
            row = repo.get_session(db, session_id, for_update=True)  # other instances write it too
            assert row is not None
            if row.status == "open":
                row.status = "closed"
                row.closed_at = now
                row.updated_at = now
                audit.record(
                    db,
                    principal,
                    "session.close",
                    at=now,
                    session_id=session_id,
                    model_version=runtime.model_version if runtime else None,
                )
            out = session_out(ctx, db, row)
        if runtime is not None and out.status == "closed":
            cache.drop(ctx, runtime)  # committed, still under the lock: no ingest can follow on it
    return out


def _open_runtime(ctx: ServiceContext, session_id: str) -> PatientRuntime:
    # Not cached here: an open session is loaded from the database (any instance serves any session).
    runtime = cache.get_or_load(ctx, session_id)
    if runtime is None:
        # Closed, unknown or quarantined: let the access check decide between 404 and 409.
        raise _closed_or_missing(ctx, session_id)
    return runtime


def _closed_or_missing(ctx: ServiceContext, session_id: str) -> Exception:
    with ctx.db.read() as db:
        row = repo.get_session(db, session_id)
    if row is None:
        return NotFound(f"session {session_id!r} not found", field="session_id")
    reason = ctx.registry.quarantined.get(session_id)
    if reason is not None and row.status == "open":
        return NotReady(
            f"the session's stored weights failed their integrity check ({reason})", code="model_integrity"
        )
    return Conflict("the session is closed", code="session_closed")


def open_runtime_checked(
    ctx: ServiceContext, principal: Principal, session_id: str, *roles: Role
) -> PatientRuntime:
    """Access check first (404/403 before revealing that a session is closed), then the live runtime."""
    runtime = ctx.registry.get(session_id)
    if runtime is not None and (
        principal.role == "admin" or (principal.role == "device" and principal.session_id == session_id)
    ):
        # A live runtime means the session row exists, and these tokens see it without a grant lookup.
        if roles:
            require_role(principal, *roles)
        return runtime
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id, *roles)
    return _open_runtime(ctx, session_id)


def restore_all(ctx: ServiceContext) -> int:
    """Start-up: every open session comes back with its current model version and recent window."""
    with ctx.db.read() as db:
        snaps = [cache.snapshot(db, row) for row in repo.open_sessions(db)]
    restored = 0
    for snap in snaps:
        try:
            runtime = cache.make(ctx, snap)
        except NotReady:
            continue  # quarantined (logged and audited): 503 model_integrity on every use
        ctx.registry.install(runtime)
        restored += 1
        log.info(
            "restored session %s at model version %s (%d recent readings)",
            snap.row.id,
            snap.version.version,
            len(snap.recent),
        )
    return restored


def model_versions(ctx: ServiceContext, principal: Principal, session_id: str) -> ModelVersionList:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        row = repo.get_session(db, session_id)
        assert row is not None
        versions = repo.session_model_versions(db, session_id, row.model_version_id)
        return ModelVersionList(items=[ModelVersionOut.model_validate(r) for r in versions])
