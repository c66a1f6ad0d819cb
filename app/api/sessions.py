"""/v1/sessions: create, list, read, update, mode, close, grants, model versions, history."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response, status

from app.api.deps import ERRORS, CtxDep, IdPath, Limit, Offset, PrincipalDep
from app.schemas.admin import GrantIn
from app.schemas.jobs import ModelVersionList
from app.schemas.sessions import ModeChange, SessionCreate, SessionOut, SessionPage, SessionUpdate
from app.services import records, sessions

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], responses=ERRORS)


@router.post("", response_model=SessionOut, status_code=status.HTTP_201_CREATED, summary="Create a session")
def create_session(body: SessionCreate, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.create(ctx, principal, body.model_dump())


@router.get("", response_model=SessionPage, summary="List the sessions this token may see")
def list_sessions(
    ctx: CtxDep,
    principal: PrincipalDep,
    limit: Limit = 50,
    offset: Offset = 0,
    status_filter: Annotated[Literal["open", "closed"] | None, Query(alias="status")] = None,
) -> Any:
    return sessions.list_page(ctx, principal, status=status_filter, limit=limit, offset=offset)


@router.get("/{session_id}", response_model=SessionOut, summary="Read a session")
def get_session(session_id: IdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.get(ctx, principal, session_id)


@router.patch("/{session_id}", response_model=SessionOut, summary="Update a session's settings")
def update_session(session_id: IdPath, body: SessionUpdate, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.update(ctx, principal, session_id, body.model_dump(exclude_unset=True, exclude_none=True))


@router.put("/{session_id}/mode", response_model=SessionOut, summary="Switch advisory / closed-loop mode")
def set_mode(session_id: IdPath, body: ModeChange, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.set_mode(ctx, principal, session_id, body.model_dump())


@router.post("/{session_id}/close", response_model=SessionOut, summary="Close a session")
def close_session(session_id: IdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.close(ctx, principal, session_id)


@router.post(
    "/{session_id}/grants", status_code=status.HTTP_204_NO_CONTENT, summary="Grant a clinician token"
)
def grant(session_id: IdPath, body: GrantIn, ctx: CtxDep, principal: PrincipalDep) -> Response:
    records.grant(ctx, principal, session_id, body.token_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/model-versions", response_model=ModelVersionList, summary="The session's model lineage"
)
def model_versions(session_id: IdPath, ctx: CtxDep, principal: PrincipalDep) -> Any:
    return sessions.model_versions(ctx, principal, session_id)


@router.get(
    "/{session_id}/history",
    summary="Export everything recorded for the session",
    responses={
        200: {
            "content": {"application/json": {}, "text/csv": {}},
            "description": "JSON object or one CSV table (see docs/API.md)",
        }
    },
)
def history(
    session_id: IdPath,
    ctx: CtxDep,
    principal: PrincipalDep,
    format: Annotated[Literal["json", "csv"], Query(description="json or csv")] = "json",
) -> Response:
    import json

    from app.services.serialize import jsonable

    export = records.history(ctx, principal, session_id)
    if format == "csv":
        return Response(
            records.history_csv(export),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{session_id}.csv"'},
        )
    return Response(json.dumps(jsonable(export), allow_nan=False), media_type="application/json")
