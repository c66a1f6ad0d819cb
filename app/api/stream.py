"""WebSocket /v1/sessions/{id}/stream: first frame authenticates (else close 1008), typed frames, ack by
seq, and a reconnect with since_seq replays what was missed without duplicates.

Robustness (issue 12): any frame the client sends (binary, deeply nested, malformed) gets an error frame,
never a dropped connection; the token is re-checked on every frame and every ``ws_token_recheck_s``
(revoked or expired: close 1008); the replay is read in bounded pages, yielding to the event loop between
them; a client that does not take a frame within ``ws_send_timeout_s``, or falls ``ws_queue_frames``
live frames behind, is told ``too_slow`` and closed with 1013.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from anyio import to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from app import jsonsafe
from app.api.deps import principal_from_token
from app.api.errors import validation_field
from app.db import repositories as repo
from app.errors import ServiceError, Unauthorized
from app.runtime.broker import Subscription
from app.schemas.stream import AuthFrame, ReadingFrame
from app.services import ingest, serialize
from app.services.auth import Principal, can_see
from app.services.context import ServiceContext

log = logging.getLogger(__name__)
router = APIRouter()
MAX_FRAME_BYTES = 65_536
POLICY_VIOLATION = status.WS_1008_POLICY_VIOLATION
TRY_AGAIN_LATER = status.WS_1013_TRY_AGAIN_LATER
CLOSE_TIMEOUT_S = 5.0  # each of the error and close frames to a client that may not be reading


class TooSlow(Exception):
    """The client did not take its frames in time."""


class TokenRejected(Exception):
    """The connection's token was revoked or expired while it was open."""


class _Connection:
    def __init__(self, ws: WebSocket, send_timeout_s: float) -> None:
        self.ws = ws
        self.lock = asyncio.Lock()
        self.sent: set[tuple[str, str]] = set()
        self.send_timeout_s = send_timeout_s

    async def send(self, frame: dict[str, Any], key: tuple[str, str] | None = None) -> None:
        async with self.lock:
            if key is not None:
                if key in self.sent:
                    return  # replayed already: never twice on one connection
                self.sent.add(key)
            try:
                await asyncio.wait_for(self.ws.send_text(jsonsafe.dumps(frame)), self.send_timeout_s)
            except TimeoutError:
                raise TooSlow from None

    async def error(self, code: str, detail: str, field: str | None = None, seq: int | None = None) -> None:
        await self.send({"type": "error", "error": code, "detail": detail, "field": field, "seq": seq})

    async def close(self, code: int, reason: str, error: tuple[str, str] | None = None) -> None:
        """Best effort: an error frame then the close frame, each bounded (the client may not be reading)."""
        with contextlib.suppress(Exception):
            if error is not None:
                frame = {"type": "error", "error": error[0], "detail": error[1], "field": None, "seq": None}
                await asyncio.wait_for(self.ws.send_text(jsonsafe.dumps(frame)), CLOSE_TIMEOUT_S)
            await asyncio.wait_for(self.ws.close(code=code, reason=reason), CLOSE_TIMEOUT_S)


def _frame_key(frame: dict[str, Any]) -> tuple[str, str] | None:
    if frame["type"] == "recommendation":
        return ("recommendation", frame["recommendation"]["id"])
    if frame["type"] == "alarm":
        return ("alarm", frame["alarm"]["id"])
    return None


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(ws: WebSocket, session_id: str) -> None:
    ctx: ServiceContext = ws.app.state.ctx
    await ws.accept()
    auth = await _authenticate(ws, ctx, session_id)
    if auth is None:
        return
    _, token, since_seq = auth
    conn = _Connection(ws, ctx.settings.ws_send_timeout_s)
    # Subscribe before the replay query, so nothing falls in between.
    sub = ctx.broker.subscribe(session_id, ctx.settings.ws_queue_frames)
    tasks: set[asyncio.Task[None]] = set()
    try:
        await conn.send(await to_thread.run_sync(_ready_frame, ctx, session_id))
        if since_seq is not None:
            await _replay(conn, ctx, session_id, since_seq)
        tasks = {
            asyncio.create_task(_read_loop(conn, ctx, token, session_id)),
            asyncio.create_task(_write_loop(conn, sub)),
            asyncio.create_task(_token_watch(ctx, token)),
        }
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if exc is not None:
                raise exc
    except WebSocketDisconnect:
        pass
    except TooSlow:
        log.info("closing a slow WebSocket consumer of %s (1013 too_slow)", session_id)
        await conn.close(
            TRY_AGAIN_LATER, "too_slow", ("too_slow", "the client fell behind; reconnect with since_seq")
        )
    except TokenRejected as exc:
        await conn.close(POLICY_VIOLATION, str(exc)[:120])
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(BaseException):
                await task
        ctx.broker.unsubscribe(sub)


async def _authenticate(
    ws: WebSocket, ctx: ServiceContext, session_id: str
) -> tuple[Principal, str, int | None] | None:
    try:
        raw = await asyncio.wait_for(ws.receive_text(), timeout=ctx.settings.ws_auth_timeout_s)
        frame = AuthFrame.model_validate_json(raw)
        principal = await to_thread.run_sync(principal_from_token, ctx, frame.token)
        allowed = await to_thread.run_sync(_may_stream, ctx, principal, session_id)
    except WebSocketDisconnect:
        return None
    except Exception:  # timeout, a binary frame, bad JSON, a bad token: all the same refusal
        await ws.close(code=POLICY_VIOLATION, reason="first frame must be a valid auth frame")
        return None
    if not allowed:
        await ws.close(code=POLICY_VIOLATION, reason="no access to this session")
        return None
    return principal, frame.token, frame.since_seq


def _may_stream(ctx: ServiceContext, principal: Principal, session_id: str) -> bool:
    with ctx.db.read() as db:
        return repo.get_session(db, session_id) is not None and can_see(db, principal, session_id)


def _ready_frame(ctx: ServiceContext, session_id: str) -> dict[str, Any]:
    with ctx.db.read() as db:
        row = repo.get_session(db, session_id)
        assert row is not None
        mv = repo.get_model_version(db, row.model_version_id)
        return {
            "type": "ready",
            "session_id": session_id,
            "last_seq": row.last_seq,
            "mode": row.mode,
            "status": row.status,
            "model_version": mv.version if mv else None,
        }


async def _replay(conn: _Connection, ctx: ServiceContext, session_id: str, since_seq: int) -> None:
    """Everything after since_seq, one bounded page at a time (never the whole session in memory)."""
    cursor: int | None = since_seq
    while cursor is not None:
        frames, cursor = await to_thread.run_sync(
            replay_page, ctx, session_id, cursor, ctx.settings.ws_replay_page
        )
        for frame in frames:
            await conn.send(frame, _frame_key(frame))
        await asyncio.sleep(0)  # let other connections and requests run between pages


def replay_page(
    ctx: ServiceContext, session_id: str, since_seq: int, page: int
) -> tuple[list[dict[str, Any]], int | None]:
    """Frames for recommendations (at most ``page``) and alarms after since_seq up to the page's last
    seq, in seq order; the next cursor, or None after the last page."""
    now = ctx.clock.now()
    with ctx.db.read() as db:
        recs = repo.recommendations_page(db, session_id, since_seq, page)
        last_page = len(recs) < page
        up_to = None if last_page else recs[-1].after_seq
        alarm_rows = repo.alarms_after_seq(db, session_id, since_seq, up_to)
    frames = [
        (
            r.after_seq,
            0,
            {
                "type": "recommendation",
                "seq": r.after_seq,
                "recommendation": serialize.jsonable(serialize.recommendation(r, now)),
            },
        )
        for r in recs
    ] + [
        (
            a.after_seq or 0,
            1,
            {"type": "alarm", "seq": a.after_seq, "alarm": serialize.jsonable(serialize.alarm(a))},
        )
        for a in alarm_rows
    ]
    ordered = [f for _, _, f in sorted(frames, key=lambda item: (item[0], item[1]))]
    return ordered, None if last_page else up_to


async def _write_loop(conn: _Connection, sub: Subscription) -> None:
    while True:
        get = asyncio.ensure_future(sub.queue.get())
        overflow = asyncio.ensure_future(sub.overflow_event.wait())
        await asyncio.wait({get, overflow}, return_when=asyncio.FIRST_COMPLETED)
        overflow.cancel()
        if sub.overflowed:
            get.cancel()
            raise TooSlow
        frame = get.result()
        await conn.send(frame, _frame_key(frame))


async def _token_watch(ctx: ServiceContext, token: str) -> None:
    """A connection that only listens still loses its token's rights when it is revoked or expires."""
    while True:
        await asyncio.sleep(ctx.settings.ws_token_recheck_s)
        await _check_token(ctx, token)


async def _check_token(ctx: ServiceContext, token: str) -> Principal:
    try:
        return await to_thread.run_sync(principal_from_token, ctx, token)
    except Unauthorized as exc:
        raise TokenRejected(exc.detail) from None


async def _read_loop(conn: _Connection, ctx: ServiceContext, token: str, session_id: str) -> None:
    while True:
        message = await conn.ws.receive()
        if message["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(message.get("code", 1000))
        principal = await _check_token(ctx, token)  # revoked since the last frame: close 1008
        raw = message.get("text")
        if raw is None:
            await conn.error("bad_request", "binary frames are not accepted; send JSON text frames")
            continue
        if len(raw) > MAX_FRAME_BYTES:
            await conn.error("payload_too_large", f"frames are limited to {MAX_FRAME_BYTES} bytes")
            continue
        await _handle_reading(conn, ctx, principal, session_id, raw)


async def _handle_reading(
    conn: _Connection, ctx: ServiceContext, principal: Principal, session_id: str, raw: str
) -> None:
    try:
        frame = ReadingFrame.model_validate_json(raw)
    except ValidationError as exc:
        field, detail = validation_field(exc.errors())
        await conn.error("validation_error", detail, field, _seq_of(raw))
        return
    except (RecursionError, ValueError) as exc:  # nesting too deep for the parser
        await conn.error("bad_request", f"the frame could not be parsed: {type(exc).__name__}")
        return
    reading = ingest.ReadingInput(frame.seq, frame.time, frame.map_mmhg, frame.delivered_rate_ml_min)
    try:
        result = await to_thread.run_sync(ingest.ingest, ctx, principal, session_id, [reading])
    except ServiceError as exc:
        await conn.error(exc.code, exc.detail, exc.field, frame.seq)
        return
    mine = next(r for r in result["readings"] if r["seq"] == frame.seq)
    await conn.send(
        {
            "type": "ack",
            "seq": frame.seq,
            "duplicate": mine["duplicate"],
            "status": result["status"],
            "readings_needed": result["readings_needed"],
            "quality_flags": mine["quality_flags"],
        }
    )


def _seq_of(raw: str) -> int | None:
    try:
        value = json.loads(raw).get("seq")
    except (ValueError, AttributeError, RecursionError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) else None
