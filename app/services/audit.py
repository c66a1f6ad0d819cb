"""Append one audit entry (inside the caller's transaction, so an action and its record commit together)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.services.auth import Principal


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
