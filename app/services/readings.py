"""Stored readings, paged by seq (the ingest itself: ``app.services.ingest``)."""

from __future__ import annotations

from app.db import repositories as repo
from app.schemas.readings import ReadingOut, ReadingPage
from app.services import audit
from app.services.auth import Principal, require_session_access
from app.services.context import ServiceContext


def page(
    ctx: ServiceContext, principal: Principal, session_id: str, since_seq: int, limit: int
) -> ReadingPage:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        items = [ReadingOut.model_validate(r) for r in repo.readings_page(db, session_id, since_seq, limit)]
    audit.record_read(
        ctx, principal, "readings.read", session_id, {"since_seq": since_seq, "count": len(items)}
    )
    return ReadingPage(items=items, next_since_seq=items[-1].seq if len(items) == limit else None)
