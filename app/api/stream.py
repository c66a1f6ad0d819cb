"""WebSocket /v1/sessions/{id}/stream: first frame authenticates (else close 1008), typed frames, ack by
seq, and a reconnect with since_seq replays what was missed without duplicates."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from anyio import to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from app import jsonsafe
from app.api.deps import principal_from_token
from app.api.errors import validation_field
from app.db import repositories as repo
from app.errors import ServiceError
from app.schemas.stream import AuthFrame, ReadingFrame
from app.services import ingest, serialize
from app.services.auth import Principal, can_see
from app.services.context import ServiceContext

router = APIRouter()
MAX_FRAME_BYTES = 65_536
POLICY_VIOLATION = status.WS_1008_POLICY_VIOLATION


class _Connection:
    def __init__(self, ws: WebSocket) -> None:
        self.ws = ws
        self.lock = asyncio.Lock()
        self.sent: set[tuple[str, str]] = set()

    async def send(self, frame: dict[str, Any], key: tuple[str, str] | None = None) -> None:
        async with self.lock:
            if key is not None:
                if key in self.sent:
                    return  # replayed already: never twice on one connection
                self.sent.add(key)
            await self.ws.send_text(jsonsafe.dumps(frame))

    async def error(self, code: str, detail: str, field: str | None = None, seq: int | None = None) -> None:
        await self.send({"type": "error", "error": code, "detail": detail, "field": field, "seq": seq})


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
    principal, since_seq = auth
    conn = _Connection(ws)
    sub = ctx.broker.subscribe(session_id)  # before the replay query, so nothing falls in between
    try:
        ready = await to_thread.run_sync(_ready_frame, ctx, session_id)
        await conn.send(ready)
        if since_seq is not None:
            for frame in await to_thread.run_sync(_replay, ctx, session_id, since_seq):
                await conn.send(frame, _frame_key(frame))
        reader = asyncio.create_task(_read_loop(conn, ctx, principal, session_id))
        writer = asyncio.create_task(_write_loop(conn, sub))
        done, pending = await asyncio.wait({reader, writer}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in done:
            if task.exception() and not isinstance(task.exception(), WebSocketDisconnect):
                raise task.exception()  # type: ignore[misc]
    except WebSocketDisconnect:
        pass
    finally:
        ctx.broker.unsubscribe(sub)


async def _authenticate(
    ws: WebSocket, ctx: ServiceContext, session_id: str
) -> tuple[Principal, int | None] | None:
    try:
        raw = await asyncio.wait_for(ws.receive_text(), timeout=ctx.settings.ws_auth_timeout_s)
        frame = AuthFrame.model_validate_json(raw)
        principal = await to_thread.run_sync(principal_from_token, ctx, frame.token)
        allowed = await to_thread.run_sync(_may_stream, ctx, principal, session_id)
    except (TimeoutError, ValidationError, ServiceError, KeyError, TypeError, ValueError):
        await ws.close(code=POLICY_VIOLATION, reason="first frame must be a valid auth frame")
        return None
    except WebSocketDisconnect:
        return None
    if not allowed:
        await ws.close(code=POLICY_VIOLATION, reason="no access to this session")
        return None
    return principal, frame.since_seq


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


def _replay(ctx: ServiceContext, session_id: str, since_seq: int) -> list[dict[str, Any]]:
    now = ctx.clock.now()
    with ctx.db.read() as db:
        recs = repo.recommendations_page(db, session_id, since_seq, 100_000)
        alarm_rows = repo.alarms_after_seq(db, session_id, since_seq)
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
    return [f for _, _, f in sorted(frames, key=lambda item: (item[0], item[1]))]


async def _write_loop(conn: _Connection, sub: Any) -> None:
    while True:
        frame = await sub.queue.get()
        if sub.overflowed:
            await conn.error("too_slow", "the client fell behind; reconnect with since_seq")
            await conn.ws.close(code=status.WS_1013_TRY_AGAIN_LATER)
            return
        await conn.send(frame, _frame_key(frame))


async def _read_loop(conn: _Connection, ctx: ServiceContext, principal: Principal, session_id: str) -> None:
    while True:
        raw = await conn.ws.receive_text()
        if len(raw) > MAX_FRAME_BYTES:
            await conn.error("payload_too_large", f"frames are limited to {MAX_FRAME_BYTES} bytes")
            continue
        try:
            frame = ReadingFrame.model_validate_json(raw)
        except ValidationError as exc:
            field, detail = validation_field(exc.errors())
            await conn.error("validation_error", detail, field, _seq_of(raw))
            continue
        reading = ingest.ReadingInput(frame.seq, frame.time, frame.map_mmhg, frame.delivered_rate_ml_min)
        try:
            result = await to_thread.run_sync(ingest.ingest, ctx, principal, session_id, [reading])
        except ServiceError as exc:
            await conn.error(exc.code, exc.detail, exc.field, frame.seq)
            continue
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
    except (ValueError, AttributeError):
        return None
    return value if isinstance(value, int) else None
