"""Served recommendations: the latest one (raising the stale alarm if it has expired) and pages by seq."""

from __future__ import annotations

from app.db import repositories as repo
from app.errors import NotFound
from app.schemas.recommendations import RecommendationOut, RecommendationPage
from app.services import audit, cache
from app.services.auth import Principal, require_session_access
from app.services.context import ServiceContext
from app.services.ingest import stale_check
from app.services.session_clock import session_now


def latest(ctx: ServiceContext, principal: Principal, session_id: str) -> RecommendationOut:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
    # Any instance serves any open session: load it if it is not cached here (its clock and stale check).
    runtime = cache.get_or_load(ctx, session_id)
    if runtime is not None:
        stale_check(ctx, runtime)  # serving an expired recommendation raises the stale alarm
    with ctx.db.read() as db:
        row = repo.latest_recommendation(db, session_id)
        if row is None:
            raise NotFound("no recommendation yet (warming up)")
        return RecommendationOut.from_row(row, session_now(ctx, runtime))


def page(
    ctx: ServiceContext, principal: Principal, session_id: str, since_seq: int, limit: int
) -> RecommendationPage:
    now = session_now(ctx, ctx.registry.get(session_id))
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        items = [
            RecommendationOut.from_row(r, now)
            for r in repo.recommendations_page(db, session_id, since_seq, limit)
        ]
    audit.record_read(
        ctx, principal, "recommendations.read", session_id, {"since_seq": since_seq, "count": len(items)}
    )
    return RecommendationPage(
        items=items, next_since_seq=items[-1].after_seq if len(items) == limit else None
    )
