"""/v1/sessions: create, list, read, update, mode, close, grants, model versions, history."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Body, Query, Response, status

from app import jsonsafe
from app.api.deps import (
    ERRORS,
    CtxDep,
    Limit,
    Offset,
    PrincipalDep,
    SessionIdPath,
    example_response,
    named_examples,
)
from app.schemas import examples as ex
from app.schemas.admin import GrantIn
from app.schemas.enums import SessionStatus
from app.schemas.history import HistoryExport
from app.schemas.jobs import ModelVersionList
from app.schemas.sessions import ModeChange, SessionCreate, SessionOut, SessionPage, SessionUpdate
from app.services import fhir, sessions, tokens
from app.services import history as history_service

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], responses=ERRORS)
# The CSV and FHIR exports of the JSON example, written by the exporters themselves.
_HISTORY_EXAMPLE = HistoryExport.model_validate(ex.HISTORY)
HISTORY_CSV_EXAMPLE = history_service.to_csv(_HISTORY_EXAMPLE)
HISTORY_FHIR_EXAMPLE = fhir.history_bundle(_HISTORY_EXAMPLE, datetime(2026, 12, 13, 9, 30, tzinfo=UTC))


@router.post(
    "",
    response_model=SessionOut,
    status_code=status.HTTP_201_CREATED,
    summary="Create a session",
    responses={
        201: example_response("The new session", created=("a new session, no readings yet", ex.SESSION_NEW))
    },
)
def create_session(
    body: Annotated[
        SessionCreate,
        Body(
            openapi_examples=named_examples(
                minimal=(
                    "only the required fields (the paper's defaults for the rest)",
                    ex.SESSION_CREATE_MINIMAL,
                ),
                full=("every field, at the paper's defaults", ex.SESSION_CREATE_FULL),
            )
        ),
    ],
    ctx: CtxDep,
    principal: PrincipalDep,
) -> SessionOut:
    return sessions.create(ctx, principal, body)


@router.get("", response_model=SessionPage, summary="List the sessions this token may see")
def list_sessions(
    ctx: CtxDep,
    principal: PrincipalDep,
    limit: Limit = 50,
    offset: Offset = 0,
    status_filter: Annotated[
        SessionStatus | None,
        Query(
            alias="status",
            description="Only open or only closed sessions (default: both).",
            openapi_examples=named_examples(open=("sessions still running", "open")),
        ),
    ] = None,
) -> SessionPage:
    return sessions.list_page(ctx, principal, status=status_filter, limit=limit, offset=offset)


@router.get("/{session_id}", response_model=SessionOut, summary="Read a session")
def get_session(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> SessionOut:
    return sessions.get(ctx, principal, session_id)


@router.patch(
    "/{session_id}",
    response_model=SessionOut,
    summary="Update a session's settings",
    responses={
        200: example_response(
            "The updated session", retargeted=("target MAP lowered to 75 mmHg", ex.SESSION_RETARGETED)
        )
    },
)
def update_session(
    session_id: SessionIdPath,
    body: Annotated[
        SessionUpdate,
        Body(
            openapi_examples=named_examples(
                target=("a lower MAP target", {"target_map_mmhg": 75.0}),
                no_fine_tune=(
                    "switch the fine-tune schedule off",
                    {"fine_tune": {**ex.FINE_TUNE_DEFAULTS, "enabled": False}},
                ),
                safety=(
                    "a tighter step cap",
                    {"safety": {**ex.SAFETY_DEFAULTS, "max_step_increase_ml_min": 10.0}},
                ),
            )
        ),
    ],
    ctx: CtxDep,
    principal: PrincipalDep,
) -> SessionOut:
    return sessions.update(ctx, principal, session_id, body)


@router.put(
    "/{session_id}/mode",
    response_model=SessionOut,
    summary="Switch advisory / closed-loop mode",
    responses={
        200: example_response(
            "The session in its new mode", closed_loop=("now closed-loop", ex.SESSION_CLOSED_LOOP)
        )
    },
)
def set_mode(session_id: SessionIdPath, body: ModeChange, ctx: CtxDep, principal: PrincipalDep) -> SessionOut:
    return sessions.set_mode(ctx, principal, session_id, body)


@router.post(
    "/{session_id}/close",
    response_model=SessionOut,
    summary="Close a session",
    responses={200: example_response("The closed session", closed=("status closed", ex.SESSION_CLOSED))},
)
def close_session(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> SessionOut:
    return sessions.close(ctx, principal, session_id)


@router.post(
    "/{session_id}/grants", status_code=status.HTTP_204_NO_CONTENT, summary="Grant a clinician token"
)
def grant(session_id: SessionIdPath, body: GrantIn, ctx: CtxDep, principal: PrincipalDep) -> Response:
    tokens.grant(ctx, principal, session_id, body.token_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/model-versions", response_model=ModelVersionList, summary="The session's model lineage"
)
def model_versions(session_id: SessionIdPath, ctx: CtxDep, principal: PrincipalDep) -> ModelVersionList:
    return sessions.model_versions(ctx, principal, session_id)


@router.get(
    "/{session_id}/history",
    summary="Export everything recorded for the session",
    responses={
        200: {
            "model": HistoryExport,
            "content": {
                "application/json": {"examples": named_examples(json=("format=json", ex.HISTORY))},
                "text/csv": {
                    "schema": {"type": "string"},
                    "examples": named_examples(
                        csv=("format=csv: one table, first column record_type", HISTORY_CSV_EXAMPLE)
                    ),
                },
                fhir.FHIR_JSON: {
                    "schema": {"type": "object", "description": "A FHIR R4 collection Bundle"},
                    "examples": named_examples(
                        fhir=(
                            "format=fhir: readings as Observations, infusions as MedicationAdministration",
                            HISTORY_FHIR_EXAMPLE,
                        )
                    ),
                },
            },
            "description": "JSON object, one CSV table or a FHIR R4 Bundle (see docs/API.md)",
        }
    },
)
def history(
    session_id: SessionIdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    format: Annotated[
        Literal["json", "csv", "fhir"],
        Query(
            description="json, csv or fhir (a FHIR R4 Bundle)",
            openapi_examples=named_examples(
                json=("one JSON object", "json"),
                csv=("one CSV table", "csv"),
                fhir=("a FHIR R4 Bundle", "fhir"),
            ),
        ),
    ] = "json",
) -> Response:
    export = history_service.export(ctx, principal, session_id)
    if format == "fhir":
        bundle = fhir.history_bundle(export, ctx.clock.now())
        return Response(json.dumps(bundle, allow_nan=False), media_type=fhir.FHIR_JSON)
    if format == "csv":
        return Response(
            history_service.to_csv(export),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{session_id}.csv"'},
        )
    return Response(jsonsafe.dumps(export.model_dump(mode="json")), media_type="application/json")
