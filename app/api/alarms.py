"""A session's alarms and their acknowledgement."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import (
    ERRORS,
    AlarmIdPath,
    CtxDep,
    Limit,
    Offset,
    PrincipalDep,
    SessionIdPath,
    example_response,
    named_examples,
)
from app.schemas import examples as ex
from app.schemas.admin import AlarmAck, AlarmOut, AlarmPage
from app.services import alarms

router = APIRouter(tags=["alarms and audit"], responses=ERRORS)


@router.get("/v1/sessions/{session_id}/alarms", response_model=AlarmPage, summary="The session's alarms")
def list_alarms(
    session_id: SessionIdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    active_only: Annotated[
        bool,
        Query(
            description="Only alarms not yet acknowledged.",
            openapi_examples=named_examples(active=("only unacknowledged alarms", True)),
        ),
    ] = False,
    limit: Limit = 100,
    offset: Offset = 0,
) -> AlarmPage:
    return alarms.list_page(ctx, principal, session_id, active_only=active_only, limit=limit, offset=offset)


@router.post(
    "/v1/alarms/{alarm_id}/ack",
    response_model=AlarmOut,
    summary="Acknowledge an alarm",
    responses={
        200: example_response(
            "The acknowledged alarm", acknowledged=("silenced for 5 min", ex.ALARM_ACKNOWLEDGED)
        )
    },
)
def ack_alarm(alarm_id: AlarmIdPath, body: AlarmAck, ctx: CtxDep, principal: PrincipalDep) -> AlarmOut:
    return alarms.acknowledge(ctx, principal, alarm_id, body)
