"""Readings in, recommendations and infusions."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, status

from app.api.deps import (
    ERRORS,
    CtxDep,
    Limit,
    Offset,
    PrincipalDep,
    SessionIdPath,
    SinceSeq,
    example_response,
    named_examples,
)
from app.schemas import examples as ex
from app.schemas.jobs import InfusionIn, InfusionOut, InfusionPage
from app.schemas.readings import IngestOut, ReadingBatch, ReadingPage
from app.schemas.recommendations import RecommendationOut, RecommendationPage
from app.services import infusions, ingest, readings
from app.services import recommendations as served

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["readings"], responses=ERRORS)


@router.post(
    "/readings",
    response_model=IngestOut,
    summary="Post one reading or a batch",
    responses={
        200: example_response(
            "Committed; the recommendation after the latest reading, or how many readings are still needed",
            warming_up=("the encoder window is not full yet", ex.INGEST_WARMING_UP),
            ok=("window full: the recommendation after seq 19", ex.INGEST_OK),
        )
    },
)
def post_readings(
    session_id: SessionIdPath,
    body: Annotated[
        ReadingBatch,
        Body(
            openapi_examples=named_examples(
                one=("the first reading of a session", ex.READING_BATCH_ONE),
                backfill=("a batch; the last delivered rate unknown (null)", ex.READING_BATCH_BACKFILL),
            )
        ),
    ],
    ctx: CtxDep,
    principal: PrincipalDep,
) -> IngestOut:
    return ingest.ingest(ctx, principal, session_id, body.readings)


@router.get("/readings", response_model=ReadingPage, summary="Stored readings after since_seq")
def get_readings(
    session_id: SessionIdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    since_seq: SinceSeq = -1,
    limit: Limit = 500,
) -> ReadingPage:
    return readings.page(ctx, principal, session_id, since_seq, limit)


@router.get("/recommendations/latest", response_model=RecommendationOut, summary="The latest recommendation")
def latest(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> RecommendationOut:
    return served.latest(ctx, principal, session_id)


@router.get("/recommendations", response_model=RecommendationPage, summary="Recommendations after since_seq")
def recommendations(
    session_id: SessionIdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    since_seq: SinceSeq = -1,
    limit: Limit = 200,
) -> RecommendationPage:
    return served.page(ctx, principal, session_id, since_seq, limit)


@router.post(
    "/infusions",
    response_model=InfusionOut,
    status_code=status.HTTP_201_CREATED,
    summary="Record what was actually started (enacted)",
)
def post_infusion(
    session_id: SessionIdPath, body: InfusionIn, ctx: CtxDep, principal: PrincipalDep
) -> InfusionOut:
    return infusions.create(ctx, principal, session_id, body)


@router.get("/infusions", response_model=InfusionPage, summary="Enacted infusions")
def get_infusions(
    session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep, limit: Limit = 100, offset: Offset = 0
) -> InfusionPage:
    return infusions.page(ctx, principal, session_id, limit, offset)
