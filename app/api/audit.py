"""The audit trail, newest first (admins: every entry; clinicians: their sessions')."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import ERRORS, CtxDep, Limit, PrincipalDep, named_examples
from app.schemas import examples as ex
from app.schemas.admin import AuditPage
from app.services import audit as audit_service

router = APIRouter(tags=["alarms and audit"], responses=ERRORS)


@router.get("/v1/audit", response_model=AuditPage, summary="The audit trail, newest first")
def audit(
    ctx: CtxDep,
    principal: PrincipalDep,
    session_id: Annotated[
        str | None,
        Query(
            max_length=40,
            description="Only entries of this session.",
            openapi_examples=named_examples(session=("one session's entries", ex.SESSION_ID)),
        ),
    ] = None,
    before_id: Annotated[
        int | None,
        Query(
            ge=1,
            le=2**62,
            description="Only entries older than this id (the previous page's next_before_id).",
            openapi_examples=named_examples(next_page=("the page after next_before_id 4", 4)),
        ),
    ] = None,
    limit: Limit = 100,
) -> AuditPage:
    return audit_service.page(ctx, principal, session_id, before_id, limit)
