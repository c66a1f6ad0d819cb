"""Exceptions raised by the bedside client.

The whole tree, in one place::

    BedsideError                  base class: catch this to catch everything the client raises
    ├── TransportError            the service could not be reached, or the connection broke
    │   ├── ConnectFailed         no connection could be made: the request never reached the service
    │   └── RequestTimeout        no answer within the client's timeout
    ├── ProtocolError             the service answered, but not in the documented shape
    └── ServiceError              the service answered with its JSON error {error, detail, field}
        ├── InvalidRequest        400 / 413 / 422: malformed, too large, or a field out of range
        │                              (see ``.field``)
        ├── AuthenticationFailed  401: missing or unknown bearer token
        ├── PermissionDenied      403: the token's role may not do this
        ├── NotFound              404: no such session, job, alarm or recommendation
        ├── Conflict              409: the request clashes with the current state
        │                              (closed session, sequence already used with other values, ...)
        ├── RateLimited           429: too many requests; ``.retry_after_s`` when the service says
        └── ServerError           5xx: the service failed or is unavailable

``ServiceError`` keeps the HTTP ``status_code`` and the three fields of the service's error body:
``error`` (a short machine-readable code), ``detail`` (a sentence for a person) and ``field`` (the
request field at fault, or ``None``).
"""

from __future__ import annotations

from typing import Any


class BedsideError(Exception):
    """Base class of every error the bedside client raises."""


class TransportError(BedsideError):
    """The request did not reach the service or its answer did not come back."""


class ConnectFailed(TransportError):
    """No connection to the service could be made (refused, unreachable, name unknown, connect timeout):
    the request was never sent, so any call may go to another instance (clients.bedside.retry.Failover)."""


class RequestTimeout(TransportError):
    """The service did not answer within the client's timeout."""


class ProtocolError(BedsideError):
    """The service answered with a body the client cannot read as documented."""


class ServiceError(BedsideError):
    """The service refused or failed the request and said why in its JSON error body."""

    def __init__(self, status_code: int, error: str, detail: str, field: str | None = None) -> None:
        self.status_code = status_code
        self.error = error
        self.detail = detail
        self.field = field
        where = f" (field {field!r})" if field else ""
        super().__init__(f"{status_code} {error}: {detail}{where}")


class InvalidRequest(ServiceError):
    """400, 413 or 422: the request is malformed, too large, or a value is out of range."""


class AuthenticationFailed(ServiceError):
    """401: the bearer token is missing or unknown."""


class PermissionDenied(ServiceError):
    """403: the token is valid but its role may not perform this request."""


class NotFound(ServiceError):
    """404: the addressed resource does not exist."""


class Conflict(ServiceError):
    """409: the request conflicts with the resource's current state."""


class RateLimited(ServiceError):
    """429: the service asks the client to slow down."""

    def __init__(
        self,
        status_code: int,
        error: str,
        detail: str,
        field: str | None = None,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(status_code, error, detail, field)
        self.retry_after_s = retry_after_s


class ServerError(ServiceError):
    """5xx: the service failed or is temporarily unavailable."""


_BY_STATUS: dict[int, type[ServiceError]] = {
    400: InvalidRequest,
    401: AuthenticationFailed,
    403: PermissionDenied,
    404: NotFound,
    409: Conflict,
    413: InvalidRequest,
    422: InvalidRequest,
    429: RateLimited,
}


def error_from_response(status_code: int, body: Any, retry_after: str | None = None) -> ServiceError:
    """Build the matching ``ServiceError`` from a status code and a decoded JSON body.

    A body that is not the documented ``{error, detail, field}`` shape still yields an error of the
    right class, with the raw text kept in ``detail`` so nothing the service said is lost.
    """
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        error = body["error"]
        detail = str(body.get("detail") or "")
        field = body.get("field")
        field = str(field) if field is not None else None
    else:
        error = "http_error"
        detail = str(body)[:500] if body is not None else ""
        field = None
    cls = _BY_STATUS.get(status_code, ServerError if status_code >= 500 else ServiceError)
    if cls is RateLimited:
        return RateLimited(status_code, error, detail, field, retry_after_s=_parse_retry_after(retry_after))
    return cls(status_code, error, detail, field)


def _parse_retry_after(value: str | None) -> float | None:
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None
