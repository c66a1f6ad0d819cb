"""Enacted infusions: what was actually started (kept apart from what was recommended)."""

from __future__ import annotations

from datetime import datetime

from app.db import repositories as repo
from app.db.tables import InfusionRow
from app.errors import Invalid, NotFound
from app.ids import new_id
from app.runtime.patient import PatientRuntime
from app.schemas.jobs import InfusionIn, InfusionOut, InfusionPage
from app.services import audit, cache
from app.services.auth import Principal, require_session_access
from app.services.context import ServiceContext
from app.services.sessions import open_runtime_checked


def create(ctx: ServiceContext, principal: Principal, session_id: str, body: InfusionIn) -> InfusionOut:
    runtime = open_runtime_checked(ctx, principal, session_id, "admin", "clinician", "device")
    now = ctx.clock.now()
    started = body.started_at or now
    with runtime.lock:
        cache.refresh(ctx, runtime)  # the settings another instance may have changed
        if body.rate_ml_min > runtime.settings.u_max_ml_min:
            raise Invalid("rate_ml_min is above the session's u_max_ml_min", field="rate_ml_min")
        return _record(ctx, principal, runtime, body, now, started)


def _record(
    ctx: ServiceContext,
    principal: Principal,
    runtime: PatientRuntime,
    body: InfusionIn,
    now: datetime,
    started: datetime,
) -> InfusionOut:
    session_id = runtime.session_id
    with ctx.db.write() as db:
        rec_id = body.recommendation_id
        if rec_id is not None:
            rec = repo.get_recommendation(db, rec_id)
            if rec is None or rec.session_id != session_id:
                raise NotFound(
                    f"recommendation {rec_id!r} not found in this session", field="recommendation_id"
                )
        row = InfusionRow(
            id=new_id("inf"),
            session_id=session_id,
            rate_ml_min=body.rate_ml_min,
            started_at=started,
            by=body.by,
            recommendation_id=rec_id,
            token_id=principal.token_id,
            created_at=now,
        )
        db.add(row)
        audit.record(
            db,
            principal,
            "infusion.create",
            at=now,
            session_id=session_id,
            model_version=runtime.model_version,
            details={
                "infusion_id": row.id,
                "rate_ml_min": row.rate_ml_min,
                "by": row.by,
                "recommendation_id": rec_id,
                "mode": runtime.mode.value,
            },
        )
        # other instances see the enacted rate (their cached runtime is stale until rebuilt)
        revision = repo.bump_revision(db, session_id)
    runtime.safety.record_enacted(row.rate_ml_min, started.timestamp())
    cache.note_revision(runtime, revision)
    return InfusionOut.model_validate(row)


def page(ctx: ServiceContext, principal: Principal, session_id: str, limit: int, offset: int) -> InfusionPage:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        rows, total = repo.infusions_page(db, session_id, limit, offset)
        return InfusionPage(
            items=[InfusionOut.model_validate(r) for r in rows], total=total, limit=limit, offset=offset
        )
