"""Fine-tune jobs, alarms, audit and tokens."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Response, status

from app.api.deps import (
    ERRORS,
    AlarmIdPath,
    CtxDep,
    JobIdPath,
    Limit,
    Offset,
    PrincipalDep,
    SessionIdPath,
    TokenIdPath,
    example_response,
    named_examples,
)
from app.schemas import examples as ex
from app.schemas.admin import AlarmAck, AlarmOut, AlarmPage, AuditPage, TokenCreate, TokenCreated, TokenList
from app.schemas.jobs import FineTuneRequest, JobList, JobOut
from app.services import alarms, finetune, records

router = APIRouter(tags=["jobs"], responses=ERRORS)
admin_router = APIRouter(tags=["alarms and audit"], responses=ERRORS)


@router.post(
    "/v1/sessions/{session_id}/fine-tunes",
    response_model=JobOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Start a fine-tune now",
    responses={202: example_response("The queued job", pending=("queued, not started yet", ex.JOB_PENDING))},
)
def start_fine_tune(
    session_id: SessionIdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    body: Annotated[
        FineTuneRequest | None,
        Body(
            openapi_examples=named_examples(
                defaults=("the session's fine_tune epochs and window", {}),
                custom=("4 epochs on the latest 30 minutes", {"epochs": 4, "window_min": 30.0}),
            )
        ),
    ] = None,
) -> Any:
    return finetune.request(ctx, principal, session_id, (body or FineTuneRequest()).model_dump())


@router.get("/v1/sessions/{session_id}/jobs", response_model=JobList, summary="The session's jobs")
def session_jobs(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return finetune.list_for_session(ctx, principal, session_id)


@router.get("/v1/jobs/{job_id}", response_model=JobOut, summary="A job's status")
def get_job(job_id: JobIdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return finetune.get(ctx, principal, job_id)


@router.post(
    "/v1/jobs/{job_id}/cancel",
    response_model=JobOut,
    summary="Cancel a pending or running job",
    responses={
        200: example_response("The cancelled job", cancelled=("cancelled before it ran", ex.JOB_CANCELLED))
    },
)
def cancel_job(job_id: JobIdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return finetune.cancel(ctx, principal, job_id)


@admin_router.get(
    "/v1/sessions/{session_id}/alarms", response_model=AlarmPage, summary="The session's alarms"
)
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
) -> Any:
    return alarms.list_page(ctx, principal, session_id, active_only=active_only, limit=limit, offset=offset)


@admin_router.post(
    "/v1/alarms/{alarm_id}/ack",
    response_model=AlarmOut,
    summary="Acknowledge an alarm",
    responses={
        200: example_response(
            "The acknowledged alarm", acknowledged=("silenced for 5 min", ex.ALARM_ACKNOWLEDGED)
        )
    },
)
def ack_alarm(alarm_id: AlarmIdPath, body: AlarmAck, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return alarms.acknowledge(ctx, principal, alarm_id, body.model_dump())


@admin_router.get("/v1/audit", response_model=AuditPage, summary="The audit trail, newest first")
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
) -> Any:
    return records.audit_page(ctx, principal, session_id, before_id, limit)


@admin_router.post(
    "/v1/tokens",
    response_model=TokenCreated,
    status_code=status.HTTP_201_CREATED,
    summary="Create a token (admin)",
)
def create_token(
    body: Annotated[
        TokenCreate,
        Body(
            openapi_examples=named_examples(
                clinician=("a clinician token", {"role": "clinician", "label": "ward 3"}),
                device=("a device token bound to its session", ex.TOKEN_CREATE_DEVICE),
            )
        ),
    ],
    ctx: CtxDep,
    principal: PrincipalDep,
) -> Any:
    return records.token_create(ctx, principal, body.model_dump())


@admin_router.get("/v1/tokens", response_model=TokenList, summary="List tokens (admin)")
def list_tokens(ctx: CtxDep, principal: PrincipalDep) -> Any:
    return records.token_list(ctx, principal)


@admin_router.delete(
    "/v1/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Revoke a token"
)
def revoke_token(token_id: TokenIdPath, ctx: CtxDep, principal: PrincipalDep) -> Response:
    records.token_revoke(ctx, principal, token_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
