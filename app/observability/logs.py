"""Structured JSON logs: one JSON object per line, one ``request`` event per HTTP request or WebSocket.

Standard library only (``logging`` + a formatter), so uvicorn's and the app's own loggers come out in
the same shape. Why no patient data can leak: the request event is built from the route template, the
path parameters ``session_id``/``job_id``/``alarm_id`` and numbers, never from bodies, query strings or
headers (the Authorization header and the WebSocket auth frame are never read here); and every line
is passed through ``redact``, which masks anything shaped like a bearer token whatever logger it came from.
"""

from __future__ import annotations

import contextvars
import json
import logging
import os
import re
import sys
import time
import uuid
from datetime import UTC, datetime
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.observability.metrics import HTTP_SECONDS

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("rdss_request_id", default=None)
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
# Bearer tokens are 32 random bytes, url-safe base64: 43 characters.
_TOKEN = re.compile(r"(?i)(bearer\s+)\S+|(?<![A-Za-z0-9_-])[A-Za-z0-9_-]{43}(?![A-Za-z0-9_-])")
_PATH_IDS = ("session_id", "job_id", "alarm_id")
request_log = logging.getLogger("app.request")

# LogRecord attributes that are not user fields (everything else passed with extra= is emitted).
_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


def _mask(match: re.Match[str]) -> str:
    return f"{match.group(1)}[redacted]" if match.group(1) else "[redacted]"


def redact(text: str) -> str:
    return _TOKEN.sub(_mask, text)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        event: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, tz=UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "event": record.getMessage(),
        }
        request_id = request_id_var.get()
        if request_id is not None:
            event["request_id"] = request_id
        for key, value in vars(record).items():
            if key not in _RESERVED and not key.startswith("_"):
                event[key] = value
        if record.exc_info:
            event["exc"] = self.formatException(record.exc_info)
        return redact(json.dumps(event, default=str))  # the whole line: message, fields and traceback


def configure(level: str = "info", stream: Any = None) -> logging.Handler:
    """Route every logger (app, uvicorn, sqlalchemy, ...) through one JSON handler on the root logger."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers.clear()
        logging.getLogger(name).propagate = True
    return handler


class RequestLog:
    """ASGI middleware: a request id (``X-Request-ID`` in and out), one ``request`` event, latency metric."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = _incoming_id(scope) or uuid.uuid4().hex
        token = request_id_var.set(request_id)
        started = time.perf_counter()
        outcome: dict[str, int | None] = {"status": None, "close_code": None}

        async def send_wrapper(message: Message) -> None:
            kind = message["type"]
            if kind == "http.response.start":
                outcome["status"] = message["status"]
                message = {
                    **message,
                    "headers": [*message.get("headers", []), (b"x-request-id", request_id.encode())],
                }
            elif kind == "websocket.close":
                outcome["close_code"] = message.get("code", 1000)
            elif kind == "websocket.accept":
                outcome["status"] = 101
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception:
            outcome["status"] = outcome["status"] or 500
            raise
        finally:
            duration = time.perf_counter() - started
            _emit(scope, outcome, duration)
            request_id_var.reset(token)


def _incoming_id(scope: Scope) -> str | None:
    for name, value in scope.get("headers", []):
        if name == b"x-request-id":
            text = value.decode("latin-1")
            return text if _REQUEST_ID.match(text) else None
    return None


def _emit(scope: Scope, outcome: dict[str, int | None], duration_s: float) -> None:
    route = getattr(scope.get("route"), "path", None) or "unmatched"  # a template: no ids, bounded set
    params = scope.get("path_params") or {}
    fields: dict[str, Any] = {
        "kind": scope["type"],
        "method": scope.get("method", "WS"),
        "route": route,
        "status": outcome["status"],
        "duration_ms": round(duration_s * 1000.0, 3),
        "pid": os.getpid(),  # which worker process of `serve --workers N` answered
    }
    for key in _PATH_IDS:
        value = params.get(key)
        fields[key] = str(value) if value is not None and len(str(value)) <= 40 else None
    if scope["type"] == "websocket":
        fields["close_code"] = outcome["close_code"]
    else:
        HTTP_SECONDS.labels(fields["method"], route, str(outcome["status"])).observe(duration_s)
    request_log.info("request", extra=fields)
