"""Annotated dependencies: the service context, the authenticated principal, common query parameters."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.types import ASGIApp

from app.errors import NotReady, Unauthorized
from app.schemas import examples as ex
from app.schemas.base import ErrorBody
from app.services.auth import Principal
from app.services.context import ServiceContext
from app.services.tokens import principal_from_token

_bearer = HTTPBearer(
    auto_error=False, description="A token from `python -m app tokens create` or POST /v1/tokens."
)


def service_context(app: ASGIApp) -> ServiceContext:
    """The context the lifespan built (``app.state.ctx``), typed; 503 while the service is starting."""
    ctx = getattr(getattr(app, "state", None), "ctx", None)
    if not isinstance(ctx, ServiceContext):
        raise NotReady("the service is starting; retry shortly")
    return ctx


def get_ctx(request: Request) -> ServiceContext:
    return service_context(request.app)


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def get_principal(
    ctx: CtxDep,
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> Principal:
    admission = ctx.admission
    client = request.client.host if request.client else "unknown"
    if admission is not None:
        admission.admit()
        admission.refuse_if_blocked(client)
    try:
        if credentials is None or credentials.scheme.lower() != "bearer":
            raise Unauthorized("missing bearer token")
        principal = principal_from_token(ctx, credentials.credentials)
    except Unauthorized:
        if admission is not None:
            admission.failed(client)
        raise
    if admission is not None:
        admission.admit_token(principal.token_id)
    return principal


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def _example(value: Any, summary: str) -> dict[str, Any]:
    return {"summary": summary, "value": value}


def named_examples(**named: tuple[str, Any]) -> dict[str, Any]:
    """OpenAPI Example Objects from ``name=(summary, value)``, for ``openapi_examples=``."""
    return {name: _example(value, summary) for name, (summary, value) in named.items()}


def example_response(description: str, **named: tuple[str, Any]) -> dict[str, Any]:
    """A ``responses=`` entry whose JSON body has these named examples."""
    return {
        "description": description,
        "content": {"application/json": {"examples": named_examples(**named)}},
    }


def _id_path(kind: str, example_id: str) -> Any:
    return Path(
        min_length=1,
        max_length=40,
        description=f"A server-assigned {kind} id.",
        openapi_examples=named_examples(**{kind: (f"a {kind} id", example_id)}),
    )


SessionIdPath = Annotated[str, _id_path("session", ex.SESSION_ID)]
JobIdPath = Annotated[str, _id_path("job", ex.JOB_ID)]
AlarmIdPath = Annotated[str, _id_path("alarm", ex.ALARM_ID)]
TokenIdPath = Annotated[str, _id_path("token", ex.DEVICE_TOKEN_ID)]
Limit = Annotated[
    int,
    Query(
        ge=1,
        le=500,
        description="Page length (at most 500).",
        openapi_examples={"page": _example(50, "50 items per page")},
    ),
]
Offset = Annotated[
    int,
    Query(
        ge=0,
        le=10**9,
        description="Items to skip (paging).",
        openapi_examples={
            "first": _example(0, "the first page"),
            "second": _example(50, "the second page of 50"),
        },
    ),
]
SinceSeq = Annotated[
    int,
    Query(
        ge=-1,
        le=2**53,
        description="Only items after this seq (-1 = from the start).",
        openapi_examples={
            "all": _example(-1, "from the start"),
            "resume": _example(19, "after the last seq the client has"),
        },
    ),
]


def _error(status: int, code: str, detail: str, field: str | None = None) -> dict[str, Any]:
    return _example({"error": code, "detail": detail, "field": field}, f"{status} {code}")


# One documented error per status, every one in the shape {error, detail, field} (app.api.errors).
_ERROR_EXAMPLES: dict[int, tuple[str, dict[str, dict[str, Any]]]] = {
    400: ("Bad request", {"bad_request": _error(400, "bad_request", "There was an error parsing the body")}),
    401: (
        "Missing, unknown or revoked token",
        {"unauthorized": _error(401, "unauthorized", "missing bearer token")},
    ),
    403: (
        "The token's role may not do this",
        {"forbidden": _error(403, "forbidden", "role 'device' may not do this (needs admin or clinician)")},
    ),
    404: (
        "Not found, or not visible to this token",
        {"not_found": _error(404, "not_found", f"session '{ex.SESSION_ID}' not found", "session_id")},
    ),
    409: (
        "Conflict (seq, closed session, job state)",
        {
            "seq_conflict": _error(
                409, "seq_conflict", "seq 3 is already stored with a different payload", "readings.0.seq"
            ),
            "seq_out_of_order": _error(
                409, "seq_out_of_order", "seq 7 is not after the last stored seq 19", "readings.0.seq"
            ),
            "session_closed": _error(409, "session_closed", "the session is closed"),
            "job_not_cancellable": _error(409, "job_not_cancellable", "job is already SUCCEEDED"),
            "no_data": _error(409, "no_data", "no readings yet: nothing to fine-tune on"),
            "job_already_active": _error(
                409, "job_already_active", "the session already has a pending or running job"
            ),
        },
    ),
    413: (
        "Body too large",
        {"payload_too_large": _error(413, "payload_too_large", "request body is larger than 1000000 bytes")},
    ),
    422: (
        "Validation error",
        {
            "non_finite": _error(
                422,
                "validation_error",
                "readings.0.map_mmhg: Input should be a finite number",
                "readings.0.map_mmhg",
            ),
            "unknown_field": _error(
                422, "validation_error", "colour: Extra inputs are not permitted", "colour"
            ),
        },
    ),
    429: (
        "Job queue full, or an admission limit (with Retry-After)",
        {
            "job_queue_full": _error(429, "job_queue_full", "the fine-tune queue is full; try again later"),
            "rate_limited": _error(429, "rate_limited", "too many requests for this token; retry later"),
        },
    ),
    500: ("Internal error", {"internal_error": _error(500, "internal_error", "internal server error")}),
    503: (
        "Not ready",
        {"not_ready": _error(503, "not_ready", "the service is starting; retry shortly")},
    ),
}
ERRORS: dict[int | str, dict[str, Any]] = {
    status: {
        "model": ErrorBody,
        "description": description,
        "content": {"application/json": {"examples": examples}},
    }
    for status, (description, examples) in _ERROR_EXAMPLES.items()
}
