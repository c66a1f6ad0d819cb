"""Typed frames of the session WebSocket (docs/API.md, "WebSocket"), joined by their ``type``.

Each frame is a pydantic model of the client's own (unknown fields ignored, like every record in
``clients.bedside.types``); ``parse_frame`` picks the model by ``type``.
``tests/test_clients_drift.py`` checks them against the service's frame schemas.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, TypeAdapter, ValidationError, model_validator

from clients.bedside.errors import ProtocolError
from clients.bedside.types import Alarm, Codes, Job, Recommendation, Wire


def _int_or_none(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _text_or(default: str) -> BeforeValidator:
    return BeforeValidator(lambda value: default if value is None else str(value))


SeqOrNone = Annotated[int | None, BeforeValidator(_int_or_none)]  # anything but an integer: no seq


class ReadyFrame(Wire):
    type: Literal["ready"] = "ready"
    session_id: Annotated[str, _text_or("")]
    last_seq: SeqOrNone = None
    mode: Annotated[str, _text_or("")] = ""
    model_version: Annotated[str, _text_or("")] = ""


class AckFrame(Wire):
    type: Literal["ack"] = "ack"
    seq: int
    duplicate: bool = False
    status: Annotated[str, _text_or("")]
    readings_needed: Annotated[int, BeforeValidator(lambda value: value or 0)] = 0
    quality_flags: Codes = Field(default_factory=list)

    @property
    def warming_up(self) -> bool:
        return self.status == "warming_up"


class RecommendationFrame(Wire):
    type: Literal["recommendation"] = "recommendation"
    seq: int  # the reading's seq: the recommendation's after_seq when the frame does not say
    recommendation: Recommendation

    @model_validator(mode="before")
    @classmethod
    def _seq_from_recommendation(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and _int_or_none(data.get("seq")) is None:
            rec = data.get("recommendation")
            return {**data, "seq": rec.get("after_seq") if isinstance(rec, Mapping) else None}
        return data


class AlarmFrame(Wire):
    type: Literal["alarm"] = "alarm"
    seq: SeqOrNone = None
    alarm: Alarm


class JobFrame(Wire):
    type: Literal["job"] = "job"
    job: Job


class ErrorFrame(Wire):
    type: Literal["error"] = "error"
    error: Annotated[str, _text_or("")] = ""
    detail: Annotated[str, _text_or("")] = ""
    field: Annotated[str | None, BeforeValidator(lambda value: None if value is None else str(value))] = None
    seq: SeqOrNone = None


Frame = ReadyFrame | AckFrame | RecommendationFrame | AlarmFrame | JobFrame | ErrorFrame
FRAME_TYPES: dict[str, type[Wire]] = {
    cls.model_fields["type"].default: cls
    for cls in (ReadyFrame, AckFrame, RecommendationFrame, AlarmFrame, JobFrame, ErrorFrame)
}
_FRAME: TypeAdapter[Frame] = TypeAdapter(Annotated[Frame, Field(discriminator="type")])


def parse_frame(data: Any) -> Frame:
    """Read one decoded JSON frame; an unknown ``type`` or a malformed frame is a ``ProtocolError``."""
    if not isinstance(data, Mapping) or not isinstance(data.get("type"), str):
        raise ProtocolError(f"WebSocket frame without a type: {data!r}"[:300])
    kind = data["type"]
    if kind not in FRAME_TYPES:
        raise ProtocolError(f"unknown WebSocket frame type {kind!r}")
    try:
        return _FRAME.validate_python(data)
    except ValidationError as exc:
        problem = exc.errors(include_url=False)[0]
        where = ".".join(str(part) for part in problem["loc"][1:])  # after the union's tag
        raise ProtocolError(f"malformed {kind!r} frame ({where}: {problem['msg']}): {data!r}"[:400]) from None
