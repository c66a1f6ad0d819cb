"""WebSocket frames: in (auth, reading, readings) and out (ready, ack, recommendation, alarm, job, error).

Every outgoing frame is one of the models below, joined by its ``type`` (``ServerFrame``); the records
inside them are the same schemas the HTTP routes serve. ``app.services.frames`` builds them, for the
live stream and for the replay alike.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, SerializerFunctionWrapHandler, TypeAdapter, model_serializer

from app.schemas import examples as ex
from app.schemas.admin import AlarmOut
from app.schemas.base import JSON_INTEGER, Out, Strict, with_examples
from app.schemas.enums import IngestStatus, Mode, SessionStatus
from app.schemas.jobs import JobOut
from app.schemas.readings import MAX_SEQ, ReadingIn
from app.schemas.recommendations import RecommendationOut


class AuthFrame(Strict):
    type: Literal["auth"]
    token: str = Field(min_length=1, max_length=200)
    since_seq: Annotated[int, Field(ge=-1, le=MAX_SEQ), JSON_INTEGER] | None = None

    model_config = with_examples({"type": "auth", "token": ex.TOKEN_CREATED["token"], "since_seq": 19})


class ReadingFrame(ReadingIn):
    type: Literal["reading"]

    model_config = with_examples({"type": "reading", **ex.READING_BATCH_ONE["readings"][0]})


class ReadingsFrame(Strict):
    """Several readings in one frame, ingested as one batch, as ``POST .../readings`` takes them (a monitor
    catching up after a gap, or the first encoder window at once); one ack frame per reading, in seq order."""

    type: Literal["readings"]
    readings: list[ReadingIn] = Field(min_length=1)

    model_config = with_examples({"type": "readings", "readings": ex.READING_BATCH_ONE["readings"]})


class ReadyFrame(Out):
    """The first frame after a valid auth frame."""

    type: Literal["ready"] = "ready"
    session_id: str
    last_seq: int | None
    mode: Mode
    status: SessionStatus
    model_version: str | None


class AckFrame(Out):
    """A reading frame committed (or recognised as a duplicate)."""

    type: Literal["ack"] = "ack"
    seq: int
    duplicate: bool
    status: IngestStatus
    readings_needed: int
    quality_flags: list[str]


class RecommendationFrame(Out):
    type: Literal["recommendation"] = "recommendation"
    seq: int
    recommendation: RecommendationOut


class StaleFallback(Out):
    """What the safety layer falls back to when the stream stopped (rides on the stale-data alarm)."""

    rate_ml_min: float
    fallback_reason: str | None
    mode: Mode
    fresh: bool


class Escalation(Out):
    """An unacknowledged urgent alarm notified again."""

    count: int
    unacknowledged_s: float


class AlarmFrame(Out):
    type: Literal["alarm"] = "alarm"
    seq: int | None
    alarm: AlarmOut
    fallback: StaleFallback | None = None
    escalation: Escalation | None = None

    @model_serializer(mode="wrap")
    def _only_present(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # fallback and escalation are on the frame only when they apply (docs/API.md)
        data: dict[str, Any] = handler(self)
        for key in ("fallback", "escalation"):
            if data.get(key) is None:
                data.pop(key, None)
        return data


class JobFrame(Out):
    type: Literal["job"] = "job"
    job: JobOut


class ErrorFrame(Out):
    """A frame refused (its seq when it had one), or the reason before a close."""

    type: Literal["error"] = "error"
    error: str
    detail: str
    field: str | None = None
    seq: int | None = None


ServerFrame = Annotated[
    ReadyFrame | AckFrame | RecommendationFrame | AlarmFrame | JobFrame | ErrorFrame,
    Field(discriminator="type"),
]
SERVER_FRAME: TypeAdapter[ServerFrame] = TypeAdapter(ServerFrame)
