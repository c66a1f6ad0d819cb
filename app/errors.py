"""One error base class, one JSON shape: ``{"error": code, "detail": text, "field": path | null}``.

ServiceError
 ├── Unauthorized (401)      no, unknown or revoked token
 ├── Forbidden (403)         the role may never use this route
 ├── NotFound (404)          no such object, or one the token may not see
 ├── Conflict (409)          seq conflicts, closed session, job state
 ├── Invalid (422)           a value the schema could not catch (cross-field, state dependent)
 ├── TooManyJobs (429)       the bounded job queue is full
 ├── RateLimited (429)       an admission limit (requests, failed authentications, sessions)
 └── NotReady (503)          the service cannot serve yet
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


class ServiceError(Exception):
    status_code = 500
    code = "internal_error"

    def __init__(self, detail: str, *, field: str | None = None, code: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field
        if code is not None:
            self.code = code

    def body(self) -> dict[str, str | None]:
        return {"error": self.code, "detail": self.detail, "field": self.field}


class Unauthorized(ServiceError):
    status_code = 401
    code = "unauthorized"


class Forbidden(ServiceError):
    status_code = 403
    code = "forbidden"


class NotFound(ServiceError):
    status_code = 404
    code = "not_found"


class Conflict(ServiceError):
    status_code = 409
    code = "conflict"


class Invalid(ServiceError):
    status_code = 422
    code = "validation_error"


class TooManyJobs(ServiceError):
    status_code = 429
    code = "job_queue_full"


class RateLimited(ServiceError):
    """429 with ``Retry-After`` (whole seconds)."""

    status_code = 429
    code = "rate_limited"

    def __init__(self, detail: str, *, retry_after_s: float, code: str | None = None) -> None:
        super().__init__(detail, code=code)
        self.retry_after_s = retry_after_s


class NotReady(ServiceError):
    status_code = 503
    code = "not_ready"


def validation_field(errors: Sequence[Any]) -> tuple[str | None, str]:
    """The first error's dotted location (without the body/query prefix) and a readable message."""
    if not errors:
        return None, "invalid input"
    first = errors[0]
    loc = [str(p) for p in first.get("loc", ()) if p not in ("body",)]
    if loc and loc[0] in ("query", "path", "header"):
        loc = loc[1:]
    field = ".".join(loc) or None
    detail = f"{field}: {first.get('msg', 'invalid')}" if field else str(first.get("msg", "invalid"))
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more)"
    return field, detail
