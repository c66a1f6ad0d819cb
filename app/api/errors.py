"""Every error leaves as ``{"error", "detail", "field"}``; oversized bodies are refused before parsing."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import RateLimited, ServiceError, validation_field
from app.jsonsafe import finite
from app.runtime.limits import retry_after_header

log = logging.getLogger(__name__)
_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
    415: "unsupported_media_type",
}


def allowed_methods(app: FastAPI, request: Request) -> list[str]:
    """Every method the API serves on this path (Starlette's own 405 names only the first route's)."""
    table = getattr(app.state, "allow_table", None)
    if table is None:
        table = [
            (compile_path(path)[0], {m.upper() for m in ops if m != "parameters"})
            for path, ops in app.openapi().get("paths", {}).items()
        ]
        app.state.allow_table = table
    methods: set[str] = set()
    for regex, served in table:
        if regex.match(request.url.path):
            methods |= served
    return sorted(methods)


class SafeJSONResponse(JSONResponse):
    """The default response class: a non-finite float is served as null instead of failing with a 500."""

    def render(self, content: Any) -> bytes:
        return super().render(finite(content))


def error_response(status: int, code: str, detail: str, field: str | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"error": code, "detail": detail, "field": field})


def install(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        response = JSONResponse(status_code=exc.status_code, content=exc.body())
        if isinstance(exc, RateLimited):
            response.headers["Retry-After"] = retry_after_header(exc.retry_after_s)
        return response

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        field, detail = validation_field(exc.errors())
        return error_response(422, "validation_error", detail, field)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        response = error_response(exc.status_code, code, str(exc.detail))
        if exc.headers:
            response.headers.update(exc.headers)
        if exc.status_code == 405:
            response.headers["Allow"] = ", ".join(allowed_methods(app, request))
        return response

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return error_response(500, "internal_error", "internal server error")


class BodySizeLimit:
    """Refuse bodies over ``max_bytes`` (declared or streamed) with 413, before any parsing.

    The body is read here in full (at most ``max_bytes``) before the app sees it: a chunked body that
    grows past the limit is a 413, not whatever error the app's parser turns an abort into (a 400).
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._reject(send)
            return
        chunks: list[bytes] = []
        seen = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away mid-body
                return
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.max_bytes:
                await self._reject(send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        delivered = False

        async def replay() -> Message:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send: Send) -> None:
        response = error_response(
            413, "payload_too_large", f"request body is larger than {self.max_bytes} bytes"
        )
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(response.body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": response.body})
