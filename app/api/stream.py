"""WebSocket /v1/sessions/{id}/stream: the route moves frames; app.services.stream decides access,
readiness, the replay and what each reading frame becomes.

The first frame authenticates (else close 1008); typed frames (app/schemas/stream.py), ack by seq, and a
reconnect with since_seq replays what was missed without duplicates. Robustness (issue 12): any frame
the client sends (binary, deeply nested, malformed) gets an error frame, never a dropped connection; the
token is re-checked on every frame and every ``ws_token_recheck_s`` (revoked or expired: close 1008);
the replay is read in bounded pages, yielding to the event loop between them; a client that does not
take a frame within ``ws_send_timeout_s``, or falls ``ws_queue_frames`` live frames behind, is told
``too_slow`` and closed with 1013.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from anyio import to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status

from app.api.deps import service_context
from app.runtime.broker import Delivery, Subscription
from app.schemas.stream import ErrorFrame, RecommendationFrame, ServerFrame
from app.services import frames
from app.services import stream as streams
from app.services.context import ServiceContext
from app.services.stream import StreamRefused, TokenRejected

log = logging.getLogger(__name__)
router = APIRouter()
POLICY_VIOLATION = status.WS_1008_POLICY_VIOLATION
TRY_AGAIN_LATER = status.WS_1013_TRY_AGAIN_LATER
CLOSE_TIMEOUT_S = 5.0  # each of the error and close frames to a client that may not be reading


class TooSlow(Exception):
    """The client did not take its frames in time."""


class _Connection:
    def __init__(self, ws: WebSocket, send_timeout_s: float) -> None:
        self.ws = ws
        self.lock = asyncio.Lock()
        self.sent: set[tuple[str, str]] = set()
        self.send_timeout_s = send_timeout_s
        # seq of the newest recommendation this client has (sent, or before its since_seq): None until known
        self.cursor: int | None = None

    async def send(self, frame: ServerFrame) -> None:
        key = frames.key(frame)
        async with self.lock:
            if key is not None:
                if key in self.sent:
                    return  # replayed already: never twice on one connection
                self.sent.add(key)
            if isinstance(frame, RecommendationFrame):
                self.cursor = frame.seq if self.cursor is None else max(self.cursor, frame.seq)
            try:
                await asyncio.wait_for(self.ws.send_text(frames.encode(frame)), self.send_timeout_s)
            except TimeoutError:
                raise TooSlow from None

    async def close(self, code: int, reason: str, error: ErrorFrame | None = None) -> None:
        """Best effort: an error frame then the close frame, each bounded (the client may not be reading)."""
        with contextlib.suppress(Exception):
            if error is not None:
                await asyncio.wait_for(self.ws.send_text(frames.encode(error)), CLOSE_TIMEOUT_S)
            await asyncio.wait_for(self.ws.close(code=code, reason=reason), CLOSE_TIMEOUT_S)


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(ws: WebSocket, session_id: str) -> None:
    ctx = service_context(ws.app)
    await ws.accept()
    try:
        first = await asyncio.wait_for(ws.receive_text(), timeout=ctx.settings.ws_auth_timeout_s)
        grant = await to_thread.run_sync(streams.open_stream, ctx, first, session_id)
    except WebSocketDisconnect:
        return
    except StreamRefused as exc:
        await ws.close(code=POLICY_VIOLATION, reason=str(exc))
        return
    except Exception:  # a timeout, a binary first frame
        await ws.close(code=POLICY_VIOLATION, reason="first frame must be a valid auth frame")
        return
    conn = _Connection(ws, ctx.settings.ws_send_timeout_s)
    # Subscribe before the replay query, so nothing falls in between.
    sub = ctx.broker.subscribe(session_id, ctx.settings.ws_queue_frames)
    tasks: set[asyncio.Task[None]] = set()
    try:
        await conn.send(await to_thread.run_sync(streams.ready, ctx, session_id))
        if grant.since_seq is not None:
            conn.cursor = grant.since_seq
            await _replay(conn, ctx, session_id, grant.since_seq)
        tasks = {
            asyncio.create_task(_read_loop(conn, ctx, grant.token, session_id)),
            asyncio.create_task(_write_loop(conn, ctx, session_id, sub)),
            asyncio.create_task(_token_watch(ctx, grant.token)),
        }
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            failure = task.exception()
            if failure is not None:
                raise failure
    except WebSocketDisconnect:
        pass
    except TooSlow:
        log.info("closing a slow WebSocket consumer of %s (1013 too_slow)", session_id)
        too_slow = ErrorFrame(error="too_slow", detail="the client fell behind; reconnect with since_seq")
        await conn.close(TRY_AGAIN_LATER, "too_slow", too_slow)
    except TokenRejected as exc:
        await conn.close(POLICY_VIOLATION, str(exc)[:120])
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(BaseException):
                await task
        ctx.broker.unsubscribe(sub)


async def _replay(
    conn: _Connection, ctx: ServiceContext, session_id: str, since_seq: int, before_seq: int | None = None
) -> None:
    """Everything after since_seq (and before ``before_seq``), one bounded page at a time (never the
    whole session in memory)."""
    cursor: int | None = since_seq
    while cursor is not None:
        page, cursor = await to_thread.run_sync(
            streams.replay_page, ctx, session_id, cursor, ctx.settings.ws_replay_page
        )
        for frame in page:
            seq = getattr(frame, "seq", None)
            if before_seq is not None and seq is not None and seq >= before_seq:
                return
            await conn.send(frame)
        await asyncio.sleep(0)  # let other connections and requests run between pages


async def _send_live(conn: _Connection, ctx: ServiceContext, session_id: str, delivery: Delivery) -> None:
    """A live frame, after the recommendations this client missed before it: a recommendation published
    by another worker or instance may overtake one or be dropped on the way, so one whose previous
    recommendation is newer than the client's is preceded by the stored ones in between (seq order kept,
    each sent once: the connection never sends a record twice)."""
    frame = delivery.frame
    if (
        isinstance(frame, RecommendationFrame)
        and conn.cursor is not None
        and delivery.previous_seq is not None
        and delivery.previous_seq > conn.cursor
    ):
        await _replay(conn, ctx, session_id, conn.cursor, before_seq=frame.seq)
    await conn.send(frame)


async def _write_loop(conn: _Connection, ctx: ServiceContext, session_id: str, sub: Subscription) -> None:
    while True:
        get = asyncio.ensure_future(sub.queue.get())
        overflow = asyncio.ensure_future(sub.overflow_event.wait())
        await asyncio.wait({get, overflow}, return_when=asyncio.FIRST_COMPLETED)
        overflow.cancel()
        if sub.overflowed:
            get.cancel()
            raise TooSlow
        await _send_live(conn, ctx, session_id, get.result())


async def _token_watch(ctx: ServiceContext, token: str) -> None:
    """A connection that only listens still loses its token's rights when it is revoked or expires."""
    while True:
        await asyncio.sleep(ctx.settings.ws_token_recheck_s)
        await to_thread.run_sync(streams.recheck, ctx, token)


async def _read_loop(conn: _Connection, ctx: ServiceContext, token: str, session_id: str) -> None:
    while True:
        message = await conn.ws.receive()
        if message["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(message.get("code", 1000))
        # the token is re-checked on every frame (revoked since the last one: 1008), in the same trip
        # to a worker thread as the reading itself
        answer = await to_thread.run_sync(streams.checked_reading, ctx, token, session_id, message.get("text"))
        for frame in answer if isinstance(answer, list) else [answer]:
            await conn.send(frame)
