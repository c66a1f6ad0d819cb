"""The one place outgoing WebSocket frames are built (``app.schemas.stream``), live and in the replay,
and how a frame goes on the wire."""

from __future__ import annotations

from datetime import datetime

from app import jsonsafe
from app.db.tables import AlarmRow, JobRow, RecommendationRow
from app.schemas.admin import AlarmOut
from app.schemas.jobs import JobOut
from app.schemas.recommendations import RecommendationOut
from app.schemas.stream import (
    AlarmFrame,
    Escalation,
    JobFrame,
    RecommendationFrame,
    ServerFrame,
    StaleFallback,
)


def recommendation(row: RecommendationRow, now: datetime) -> RecommendationFrame:
    """``now`` on the session's clock (it decides ``stale``)."""
    return RecommendationFrame(seq=row.after_seq, recommendation=RecommendationOut.from_row(row, now))


def alarm(
    row: AlarmRow, *, fallback: StaleFallback | None = None, escalation: Escalation | None = None
) -> AlarmFrame:
    return AlarmFrame(
        seq=row.after_seq, alarm=AlarmOut.from_row(row), fallback=fallback, escalation=escalation
    )


def job(row: JobRow) -> JobFrame:
    return JobFrame(job=JobOut.model_validate(row))


def key(frame: ServerFrame) -> tuple[str, str] | None:
    """What a connection sends at most once (a record replayed and then published live)."""
    if isinstance(frame, RecommendationFrame):
        return ("recommendation", frame.recommendation.id)
    if isinstance(frame, AlarmFrame):
        if frame.escalation is not None:  # a re-notification of an alarm the client has: its own record
            return ("alarm", f"{frame.alarm.id}#{frame.escalation.count}")
        return ("alarm", frame.alarm.id)
    return None


def encode(frame: ServerFrame) -> str:
    """The frame as JSON text: times in RFC 3339, non-finite floats as null."""
    return jsonsafe.dumps(frame.model_dump(mode="json"))
