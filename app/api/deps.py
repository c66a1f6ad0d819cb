"""Annotated dependencies: the service context, the authenticated principal, common query parameters."""

from __future__ import annotations

import threading
from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.errors import Unauthorized
from app.schemas.base import ErrorBody
from app.services import audit
from app.services.auth import Principal, authenticate
from app.services.context import ServiceContext

_bearer = HTTPBearer(
    auto_error=False, description="A token from `python -m app tokens create` or POST /v1/tokens."
)
_seen_tokens: set[str] = set()
_seen_lock = threading.Lock()


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def get_principal(
    ctx: CtxDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]
) -> Principal:
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise Unauthorized("missing bearer token")
    return principal_from_token(ctx, credentials.credentials)


def principal_from_token(ctx: ServiceContext, raw: str | None) -> Principal:
    with ctx.db.read() as db:
        principal = authenticate(db, raw)
    _audit_first_use(ctx, principal)
    return principal


def _audit_first_use(ctx: ServiceContext, principal: Principal) -> None:
    """Token use is audited once per token per process (every request would flood the log)."""
    key = f"{id(ctx)}:{principal.token_id}"
    with _seen_lock:
        if key in _seen_tokens:
            return
        _seen_tokens.add(key)
    with ctx.db.write() as db:
        audit.record(db, principal, "token.use", at=ctx.clock.now(), session_id=principal.session_id)


PrincipalDep = Annotated[Principal, Depends(get_principal)]
Limit = Annotated[int, Query(ge=1, le=500, description="Page length (at most 500).")]
Offset = Annotated[int, Query(ge=0, le=10**9)]
SinceSeq = Annotated[
    int, Query(ge=-1, le=2**53, description="Only items after this seq (-1 = from the start).")
]
IdPath = Annotated[str, Path(min_length=1, max_length=40, description="A server-assigned id.")]

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text}
    for code, text in {
        400: "Bad request",
        401: "Missing, unknown or revoked token",
        403: "The token's role may not do this",
        404: "Not found, or not visible to this token",
        409: "Conflict (seq, closed session, job state)",
        413: "Body too large",
        422: "Validation error",
        429: "Job queue full",
        500: "Internal error",
        503: "Not ready",
    }.items()
}
