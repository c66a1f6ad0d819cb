"""The audit trail: append an entry (inside the caller's transaction, so an action and its record commit
together), record a read of patient data, and page through the trail."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.schemas.admin import AuditOut, AuditPage
from app.services.auth import Principal, require_role, require_session_access, visible_session_ids
from app.services.context import ServiceContext


def record(
    db: Session,
    principal: Principal | None,
    action: str,
    *,
    at: datetime,
    session_id: str | None = None,
    model_version: str | None = None,
    details: dict[str, Any] | None = None,
) -> None:
    repo.append_audit(
        db,
        at=at,
        actor=principal.actor if principal else "system",
        token_id=principal.token_id if principal else None,
        action=action,
        session_id=session_id,
        model_version=model_version,
        details=details or {},
    )


def record_read(
    ctx: ServiceContext, principal: Principal, action: str, session_id: str, details: dict[str, Any]
) -> None:
    """Reads of patient data are audited too (who looked at which patient's record, and when)."""
    with ctx.db.write() as db:
        record(db, principal, action, at=ctx.clock.now(), session_id=session_id, details=details)


def page(
    ctx: ServiceContext, principal: Principal, session_id: str | None, before_id: int | None, limit: int
) -> AuditPage:
    require_role(principal, "admin", "clinician")
    with ctx.db.read() as db:
        if session_id is not None:
            require_session_access(db, principal, session_id)
            scope: set[str] | None = {session_id}
        else:
            scope = visible_session_ids(db, principal)  # clinicians: their sessions only
        items = [
            AuditOut.model_validate(r)
            for r in repo.audit_page(db, session_ids=scope, before_id=before_id, limit=limit)
        ]
    return AuditPage(items=items, next_before_id=items[-1].id if len(items) == limit else None)
