"""The WebSocket stream's decisions (the route, app/api/stream.py, only moves frames): who may open a
session's stream, the ready frame, the replay since a seq, whether an open connection's token still
holds, and what a reading frame becomes (acks, or an error frame)."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from pydantic import ValidationError

from app.db import repositories as repo
from app.errors import ServiceError, Unauthorized, validation_field
from app.schemas.readings import ReadingIn
from app.schemas.stream import (
    AckFrame,
    AuthFrame,
    ErrorFrame,
    ReadingFrame,
    ReadingsFrame,
    ReadyFrame,
    ServerFrame,
)
from app.services import frames, ingest
from app.services.auth import Principal, can_see
from app.services.context import ServiceContext
from app.services.tokens import principal_from_token

MAX_FRAME_BYTES = 65_536
# A readings frame names its type so (no reading has a "type" field): found without a second JSON parse.
_READINGS_TYPE = re.compile(r'"type"\s*:\s*"readings"')


class StreamRefused(Exception):
    """The first frame does not open this stream (close 1008 with this reason)."""


class TokenRejected(Exception):
    """The connection's token was revoked or expired while it was open (close 1008)."""


@dataclass(frozen=True)
class StreamGrant:
    principal: Principal
    token: str
    since_seq: int | None


def open_stream(ctx: ServiceContext, first_frame: str, session_id: str) -> StreamGrant:
    """The auth frame checked: a valid token that may see the session, else StreamRefused."""
    try:
        auth = AuthFrame.model_validate_json(first_frame)
        principal = principal_from_token(ctx, auth.token)
        with ctx.db.read() as db:
            allowed = repo.get_session(db, session_id) is not None and can_see(db, principal, session_id)
    except Exception:  # bad JSON, a bad frame, a bad token: all the same refusal
        raise StreamRefused("first frame must be a valid auth frame") from None
    if not allowed:
        raise StreamRefused("no access to this session")
    return StreamGrant(principal, auth.token, auth.since_seq)


def ready(ctx: ServiceContext, session_id: str) -> ReadyFrame:
    with ctx.db.read() as db:
        row = repo.get_session(db, session_id)
        assert row is not None
        mv = repo.get_model_version(db, row.model_version_id)
        return ReadyFrame.of(row, session_id=row.id, model_version=mv.version if mv else None)


def replay_page(
    ctx: ServiceContext, session_id: str, since_seq: int, page: int
) -> tuple[list[ServerFrame], int | None]:
    """Frames for recommendations (at most ``page``) and alarms after since_seq up to the page's last
    seq, in seq order; the next cursor, or None after the last page."""
    now = ctx.clock.now()
    with ctx.db.read() as db:
        recs = repo.recommendations_page(db, session_id, since_seq, page)
        last_page = len(recs) < page
        up_to = None if last_page else recs[-1].after_seq
        alarm_rows = repo.alarms_after_seq(db, session_id, since_seq, up_to)
        keyed: list[tuple[int, int, ServerFrame]] = [
            (r.after_seq, 0, frames.recommendation(r, now)) for r in recs
        ] + [(a.after_seq or 0, 1, frames.alarm(a)) for a in alarm_rows]
    ordered = [frame for _, _, frame in sorted(keyed, key=lambda item: (item[0], item[1]))]
    return ordered, None if last_page else up_to


def recheck(ctx: ServiceContext, token: str) -> Principal:
    """The connection's principal now; TokenRejected once the token is revoked or expired."""
    try:
        return principal_from_token(ctx, token)
    except Unauthorized as exc:
        raise TokenRejected(exc.detail) from None


def checked_reading(
    ctx: ServiceContext, token: str, session_id: str, raw: str | None
) -> list[AckFrame] | ErrorFrame:
    """The token re-checked, then the frame: one trip to a worker thread per frame, not two."""
    return reading(ctx, recheck(ctx, token), session_id, raw)


def reading(
    ctx: ServiceContext, principal: Principal, session_id: str, raw: str | None
) -> list[AckFrame] | ErrorFrame:
    """A frame the client sent: ingested (an ack per reading: one for a ``reading`` frame, one for each
    reading of a ``readings`` frame, in seq order), or why not (an error frame, never a dropped
    connection; a ``readings`` frame is one batch: refused whole, nothing of it stored)."""
    if raw is None:
        return ErrorFrame(error="bad_request", detail="binary frames are not accepted; send JSON text frames")
    if len(raw) > MAX_FRAME_BYTES:
        return ErrorFrame(error="payload_too_large", detail=f"frames are limited to {MAX_FRAME_BYTES} bytes")
    batch: list[ReadingIn]
    try:
        if _READINGS_TYPE.search(raw):
            batch = list(ReadingsFrame.model_validate_json(raw).readings)
        else:
            batch = [ReadingFrame.model_validate_json(raw)]
    except ValidationError as exc:
        field, detail = validation_field(exc.errors())
        return ErrorFrame(error="validation_error", detail=detail, field=field, seq=_seq_of(raw))
    except (RecursionError, ValueError) as exc:  # nesting too deep for the parser
        return ErrorFrame(error="bad_request", detail=f"the frame could not be parsed: {type(exc).__name__}")
    try:
        result = ingest.ingest(ctx, principal, session_id, batch)
    except ServiceError as exc:
        return ErrorFrame(error=exc.code, detail=exc.detail, field=exc.field, seq=batch[-1].seq)
    by_seq = {r.seq: r for r in result.readings}
    return [
        AckFrame(
            seq=r.seq,
            duplicate=by_seq[r.seq].duplicate,
            status=result.status,
            readings_needed=result.readings_needed,
            quality_flags=by_seq[r.seq].quality_flags,
        )
        for r in batch
    ]


def _seq_of(raw: str) -> int | None:
    try:
        value = json.loads(raw).get("seq")
    except (ValueError, AttributeError, RecursionError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) else None
