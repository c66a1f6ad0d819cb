"""Fine-tune jobs: start one now, list a session's, read and cancel one."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, status

from app.api.deps import (
    ERRORS,
    CtxDep,
    JobIdPath,
    PrincipalDep,
    SessionIdPath,
    example_response,
    named_examples,
)
from app.schemas import examples as ex
from app.schemas.jobs import FineTuneRequest, JobList, JobOut
from app.services import finetune

router = APIRouter(tags=["jobs"], responses=ERRORS)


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
) -> JobOut:
    return finetune.request(ctx, principal, session_id, body or FineTuneRequest())


@router.get("/v1/sessions/{session_id}/jobs", response_model=JobList, summary="The session's jobs")
def session_jobs(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> JobList:
    return finetune.list_for_session(ctx, principal, session_id)


@router.get("/v1/jobs/{job_id}", response_model=JobOut, summary="A job's status")
def get_job(job_id: JobIdPath, ctx: CtxDep, principal: PrincipalDep) -> JobOut:
    return finetune.get(ctx, principal, job_id)


@router.post(
    "/v1/jobs/{job_id}/cancel",
    response_model=JobOut,
    summary="Cancel a pending or running job",
    responses={
        200: example_response("The cancelled job", cancelled=("cancelled before it ran", ex.JOB_CANCELLED))
    },
)
def cancel_job(job_id: JobIdPath, ctx: CtxDep, principal: PrincipalDep) -> JobOut:
    return finetune.cancel(ctx, principal, job_id)
