"""Typed frames of the session WebSocket (docs/API.md, "WebSocket")."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from clients.bedside.errors import ProtocolError
from clients.bedside.types import Alarm, Job, Recommendation


@dataclass(frozen=True)
class ReadyFrame:
    session_id: str
    last_seq: int | None
    mode: str
    model_version: str


@dataclass(frozen=True)
class AckFrame:
    seq: int
    duplicate: bool
    status: str
    readings_needed: int
    quality_flags: list[str]

    @property
    def warming_up(self) -> bool:
        return self.status == "warming_up"


@dataclass(frozen=True)
class RecommendationFrame:
    seq: int
    recommendation: Recommendation


@dataclass(frozen=True)
class AlarmFrame:
    seq: int | None
    alarm: Alarm


@dataclass(frozen=True)
class JobFrame:
    job: Job


@dataclass(frozen=True)
class ErrorFrame:
    error: str
    detail: str
    field: str | None
    seq: int | None


Frame = ReadyFrame | AckFrame | RecommendationFrame | AlarmFrame | JobFrame | ErrorFrame


def _int_or_none(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def parse_frame(data: Any) -> Frame:
    """Read one decoded JSON frame; an unknown ``type`` or a malformed frame is a ``ProtocolError``."""
    if not isinstance(data, Mapping) or not isinstance(data.get("type"), str):
        raise ProtocolError(f"WebSocket frame without a type: {data!r}"[:300])
    kind = data["type"]
    try:
        if kind == "ready":
            return ReadyFrame(
                session_id=str(data["session_id"]),
                last_seq=_int_or_none(data.get("last_seq")),
                mode=str(data.get("mode", "")),
                model_version=str(data.get("model_version", "")),
            )
        if kind == "ack":
            return AckFrame(
                seq=int(data["seq"]),
                duplicate=bool(data.get("duplicate", False)),
                status=str(data["status"]),
                readings_needed=int(data.get("readings_needed") or 0),
                quality_flags=[str(f) for f in data.get("quality_flags") or []],
            )
        if kind == "recommendation":
            rec = Recommendation.from_json(data["recommendation"])
            seq = _int_or_none(data.get("seq"))
            return RecommendationFrame(seq=rec.after_seq if seq is None else seq, recommendation=rec)
        if kind == "alarm":
            return AlarmFrame(seq=_int_or_none(data.get("seq")), alarm=Alarm.from_json(data["alarm"]))
        if kind == "job":
            return JobFrame(job=Job.from_json(data["job"]))
        if kind == "error":
            field = data.get("field")
            return ErrorFrame(
                error=str(data.get("error", "")),
                detail=str(data.get("detail", "")),
                field=None if field is None else str(field),
                seq=_int_or_none(data.get("seq")),
            )
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"malformed {kind!r} frame ({exc!r}): {data!r}"[:400]) from None
    raise ProtocolError(f"unknown WebSocket frame type {kind!r}")
