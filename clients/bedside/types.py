"""Plain dataclasses for what the service sends and receives (docs/API.md is the wire reference).

Every ``from_json`` reads the documented fields and ignores fields it does not know, so a newer
service with extra fields still works; a missing or mistyped documented field raises
``ProtocolError`` naming it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Generic, TypeVar

from clients.bedside.errors import ProtocolError

T = TypeVar("T")
Json = Mapping[str, Any]


# --------------------------------------------------------------------------------------------------
# Field readers: each names the field it failed on.
# --------------------------------------------------------------------------------------------------


def _get(data: Json, key: str, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ProtocolError(f"{where}: expected a JSON object, got {type(data).__name__}")
    try:
        return data[key]
    except KeyError:
        raise ProtocolError(f"{where}: missing field {key!r}") from None


def _str(data: Json, key: str, where: str) -> str:
    value = _get(data, key, where)
    if not isinstance(value, str):
        raise ProtocolError(f"{where}.{key}: expected a string, got {value!r}")
    return value


def _opt_str(data: Json, key: str, where: str) -> str | None:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value is None:
        return None
    if not isinstance(value, str):
        raise ProtocolError(f"{where}.{key}: expected a string or null, got {value!r}")
    return value


def _float(data: Json, key: str, where: str) -> float:
    value = _get(data, key, where)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{where}.{key}: expected a number, got {value!r}")
    return float(value)


def _opt_float(data: Json, key: str, where: str) -> float | None:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{where}.{key}: expected a number or null, got {value!r}")
    return float(value)


def _int(data: Json, key: str, where: str) -> int:
    value = _get(data, key, where)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{where}.{key}: expected an integer, got {value!r}")
    return value


def _opt_int(data: Json, key: str, where: str) -> int | None:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{where}.{key}: expected an integer or null, got {value!r}")
    return value


def _bool(data: Json, key: str, where: str, default: bool | None = None) -> bool:
    if default is not None and isinstance(data, Mapping) and key not in data:
        return default
    value = _get(data, key, where)
    if not isinstance(value, bool):
        raise ProtocolError(f"{where}.{key}: expected true or false, got {value!r}")
    return value


def _opt_bool(data: Json, key: str, where: str) -> bool | None:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value is None:
        return None
    if not isinstance(value, bool):
        raise ProtocolError(f"{where}.{key}: expected true, false or null, got {value!r}")
    return value


def parse_time(value: str, where: str = "time") -> datetime:
    """An RFC 3339 timestamp as an aware ``datetime`` (``Z`` accepted)."""
    try:
        parsed = datetime.fromisoformat(value)
    except (TypeError, ValueError):
        raise ProtocolError(f"{where}: not an RFC 3339 timestamp: {value!r}") from None
    if parsed.tzinfo is None:
        raise ProtocolError(f"{where}: timestamp has no time zone: {value!r}")
    return parsed


def format_time(value: datetime) -> str:
    """An aware ``datetime`` as the service's RFC 3339 UTC form (``...Z``, microseconds kept)."""
    if value.tzinfo is None:
        raise ValueError("timestamps sent to the service must be timezone-aware")
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _time(data: Json, key: str, where: str) -> datetime:
    return parse_time(_str(data, key, where), f"{where}.{key}")


def _opt_time(data: Json, key: str, where: str) -> datetime | None:
    value = _opt_str(data, key, where)
    return None if value is None else parse_time(value, f"{where}.{key}")


def _list(data: Json, key: str, where: str, item: Callable[[Any], T], default_empty: bool = False) -> list[T]:
    if default_empty and isinstance(data, Mapping) and data.get(key) is None:
        return []
    value = _get(data, key, where)
    if not isinstance(value, list):
        raise ProtocolError(f"{where}.{key}: expected a list, got {type(value).__name__}")
    return [item(entry) for entry in value]


def _strings(data: Json, key: str, where: str) -> list[str]:
    return _list(data, key, where, lambda v: str(v), default_empty=True)


def _dict(data: Json, key: str, where: str) -> dict[str, Any]:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(f"{where}.{key}: expected an object, got {value!r}")
    return dict(value)


# --------------------------------------------------------------------------------------------------
# Sessions
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Session:
    id: str
    patient_label: str
    weight_kg: float
    controller: str
    target_map_mmhg: float
    floor_map_mmhg: float
    confidence: float
    u_max_ml_min: float
    sample_interval_s: float
    mode: str
    status: str
    model_version: str
    last_seq: int | None
    readings_count: int
    created_at: datetime
    updated_at: datetime | None
    closed_at: datetime | None
    first_reading_time: datetime | None = None
    fine_tune: dict[str, Any] = field(default_factory=dict)
    safety: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, data: Json) -> Session:
        w = "Session"
        return cls(
            id=_str(data, "id", w),
            patient_label=_str(data, "patient_label", w),
            weight_kg=_float(data, "weight_kg", w),
            controller=_str(data, "controller", w),
            target_map_mmhg=_float(data, "target_map_mmhg", w),
            floor_map_mmhg=_float(data, "floor_map_mmhg", w),
            confidence=_float(data, "confidence", w),
            u_max_ml_min=_float(data, "u_max_ml_min", w),
            sample_interval_s=_float(data, "sample_interval_s", w),
            mode=_str(data, "mode", w),
            status=_str(data, "status", w),
            model_version=_str(data, "model_version", w),
            last_seq=_opt_int(data, "last_seq", w),
            readings_count=_opt_int(data, "readings_count", w) or 0,
            created_at=_time(data, "created_at", w),
            updated_at=_opt_time(data, "updated_at", w),
            closed_at=_opt_time(data, "closed_at", w),
            first_reading_time=_opt_time(data, "first_reading_time", w),
            fine_tune=_dict(data, "fine_tune", w),
            safety=_dict(data, "safety", w),
        )


@dataclass(frozen=True)
class Page(Generic[T]):
    """One page of a list route (``total`` is None where the route does not count)."""

    items: list[T]
    total: int | None = None
    limit: int | None = None
    offset: int | None = None
    next_since_seq: int | None = None

    @classmethod
    def parse(cls, data: Json, item: Callable[[Any], T], where: str) -> Page[T]:
        return cls(
            items=_list(data, "items", where, item),
            total=_opt_int(data, "total", where),
            limit=_opt_int(data, "limit", where),
            offset=_opt_int(data, "offset", where),
            next_since_seq=_opt_int(data, "next_since_seq", where),
        )


# --------------------------------------------------------------------------------------------------
# Readings
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReadingIn:
    """One measurement to send: MAP at ``time`` and the rate delivered since the previous reading."""

    seq: int
    time: datetime
    map_mmhg: float
    delivered_rate_ml_min: float | None = None

    def __post_init__(self) -> None:
        if self.seq < 0:
            raise ValueError(f"seq must be >= 0, got {self.seq}")
        if not math.isfinite(self.map_mmhg):
            raise ValueError(f"map_mmhg must be finite, got {self.map_mmhg}")
        rate = self.delivered_rate_ml_min
        if rate is not None and not (math.isfinite(rate) and rate >= 0.0):
            raise ValueError(f"delivered_rate_ml_min must be finite and >= 0, got {rate}")
        if self.time.tzinfo is None:
            raise ValueError("reading time must be timezone-aware")

    def to_json(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "time": format_time(self.time),
            "map_mmhg": float(self.map_mmhg),
            "delivered_rate_ml_min": None
            if self.delivered_rate_ml_min is None
            else float(self.delivered_rate_ml_min),
        }


@dataclass(frozen=True)
class Reading:
    """A stored reading as the service returns it."""

    seq: int
    time: datetime
    map_mmhg: float
    delivered_rate_ml_min: float | None
    received_at: datetime | None
    quality_flags: list[str]
    used_by_model: bool

    @classmethod
    def from_json(cls, data: Json) -> Reading:
        w = "Reading"
        return cls(
            seq=_int(data, "seq", w),
            time=_time(data, "time", w),
            map_mmhg=_float(data, "map_mmhg", w),
            delivered_rate_ml_min=_opt_float(data, "delivered_rate_ml_min", w),
            received_at=_opt_time(data, "received_at", w),
            quality_flags=_strings(data, "quality_flags", w),
            used_by_model=_bool(data, "used_by_model", w, default=True),
        )


@dataclass(frozen=True)
class ReadingStatus:
    seq: int
    duplicate: bool
    quality_flags: list[str]

    @classmethod
    def from_json(cls, data: Json) -> ReadingStatus:
        w = "IngestResult.readings[]"
        return cls(
            seq=_int(data, "seq", w),
            duplicate=_bool(data, "duplicate", w, default=False),
            quality_flags=_strings(data, "quality_flags", w),
        )


@dataclass(frozen=True)
class IngestResult:
    """The answer to a batch of readings: ``recommendation`` is None while the model warms up."""

    accepted: int
    duplicates: int
    last_seq: int
    status: str
    readings_needed: int
    readings: list[ReadingStatus]
    recommendation: Recommendation | None

    @property
    def warming_up(self) -> bool:
        return self.status == "warming_up"

    @classmethod
    def from_json(cls, data: Json) -> IngestResult:
        w = "IngestResult"
        rec = data.get("recommendation") if isinstance(data, Mapping) else None
        return cls(
            accepted=_int(data, "accepted", w),
            duplicates=_opt_int(data, "duplicates", w) or 0,
            last_seq=_int(data, "last_seq", w),
            status=_str(data, "status", w),
            readings_needed=_opt_int(data, "readings_needed", w) or 0,
            readings=_list(data, "readings", w, ReadingStatus.from_json, default_empty=True),
            recommendation=None if rec is None else Recommendation.from_json(rec),
        )


# --------------------------------------------------------------------------------------------------
# Recommendations
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HorizonStep:
    step: int
    time_offset_min: float
    planned_rate_ml_min: float
    predicted_map_mean_mmhg: float
    predicted_map_sigma_mmhg: float
    lower_bound_mmhg: float
    margin_mmhg: float

    @classmethod
    def from_json(cls, data: Json) -> HorizonStep:
        w = "Recommendation.horizon[]"
        return cls(
            step=_int(data, "step", w),
            time_offset_min=_float(data, "time_offset_min", w),
            planned_rate_ml_min=_float(data, "planned_rate_ml_min", w),
            predicted_map_mean_mmhg=_float(data, "predicted_map_mean_mmhg", w),
            predicted_map_sigma_mmhg=_float(data, "predicted_map_sigma_mmhg", w),
            lower_bound_mmhg=_float(data, "lower_bound_mmhg", w),
            margin_mmhg=_float(data, "margin_mmhg", w),
        )


@dataclass(frozen=True)
class Reason:
    """One limit or event that shaped the rate (controller bound, cap, fallback cause)."""

    code: str
    message: str
    level: str = "info"

    @classmethod
    def from_json(cls, data: Any) -> Reason:
        if isinstance(data, str):  # tolerate a bare code
            return cls(code=data, message="")
        w = "Recommendation.reasons[]"
        return cls(
            code=_str(data, "code", w),
            message=_opt_str(data, "message", w) or "",
            level=_opt_str(data, "level", w) or "info",
        )


@dataclass(frozen=True)
class CapBound:
    """A safety cap that lowered the controller's rate, from ``before_ml_min`` to ``after_ml_min``."""

    code: str
    limit_ml_min: float | None = None
    before_ml_min: float | None = None
    after_ml_min: float | None = None
    message: str = ""

    @classmethod
    def from_json(cls, data: Any) -> CapBound:
        if isinstance(data, str):  # tolerate a bare code
            return cls(code=data)
        w = "Recommendation.caps_bound[]"
        return cls(
            code=_str(data, "code", w),
            limit_ml_min=_opt_float(data, "limit_ml_min", w),
            before_ml_min=_opt_float(data, "before_ml_min", w),
            after_ml_min=_opt_float(data, "after_ml_min", w),
            message=_opt_str(data, "message", w) or "",
        )


@dataclass(frozen=True)
class SolverInfo:
    status: str | None
    message: str
    iterations: int | None
    solve_ms: float | None

    @classmethod
    def from_json(cls, data: Any) -> SolverInfo:
        if data is None:
            return cls(status=None, message="", iterations=None, solve_ms=None)
        w = "Recommendation.solver"
        return cls(
            status=_opt_str(data, "status", w),
            message=_opt_str(data, "message", w) or "",
            iterations=_opt_int(data, "iterations", w),
            solve_ms=_opt_float(data, "solve_ms", w),
        )


@dataclass(frozen=True)
class Recommendation:
    """A suggested rate (after the safety layer) with the forecast and every reason that shaped it."""

    id: str
    session_id: str
    after_seq: int
    rate_ml_min: float
    controller_rate_ml_min: float | None
    controller: str
    mode: str
    model_version: str
    created_at: datetime
    reading_time: datetime | None
    valid_until: datetime | None
    stale: bool
    fallback: bool
    fallback_reason: str | None
    min_margin_mmhg: float | None
    constraint_enforced: bool
    constraint_satisfied: bool | None  # None when no solve ran (a fallback)
    solver: SolverInfo
    horizon: list[HorizonStep]
    reasons: list[Reason]
    caps_bound: list[CapBound]
    quality_flags: list[str]

    @property
    def band_mmhg(self) -> tuple[float, float] | None:
        """The predicted MAP band (mean ± 2 sigma) of the first horizon step, if there is a horizon."""
        if not self.horizon:
            return None
        first = self.horizon[0]
        return (
            first.predicted_map_mean_mmhg - 2.0 * first.predicted_map_sigma_mmhg,
            first.predicted_map_mean_mmhg + 2.0 * first.predicted_map_sigma_mmhg,
        )

    @classmethod
    def from_json(cls, data: Json) -> Recommendation:
        w = "Recommendation"
        return cls(
            id=_str(data, "id", w),
            session_id=_str(data, "session_id", w),
            after_seq=_int(data, "after_seq", w),
            rate_ml_min=_float(data, "rate_ml_min", w),
            controller_rate_ml_min=_opt_float(data, "controller_rate_ml_min", w),
            controller=_str(data, "controller", w),
            mode=_opt_str(data, "mode", w) or "advisory",
            model_version=_str(data, "model_version", w),
            created_at=_time(data, "created_at", w),
            reading_time=_opt_time(data, "reading_time", w),
            valid_until=_opt_time(data, "valid_until", w),
            stale=_bool(data, "stale", w, default=False),
            fallback=_bool(data, "fallback", w, default=False),
            fallback_reason=_opt_str(data, "fallback_reason", w),
            min_margin_mmhg=_opt_float(data, "min_margin_mmhg", w),
            constraint_enforced=_bool(data, "constraint_enforced", w, default=False),
            constraint_satisfied=_opt_bool(data, "constraint_satisfied", w),
            solver=SolverInfo.from_json(data.get("solver")),
            horizon=_list(data, "horizon", w, HorizonStep.from_json, default_empty=True),
            reasons=_list(data, "reasons", w, Reason.from_json, default_empty=True),
            caps_bound=_list(data, "caps_bound", w, CapBound.from_json, default_empty=True),
            quality_flags=_strings(data, "quality_flags", w),
        )


# --------------------------------------------------------------------------------------------------
# Infusions, jobs, model versions, alarms, audit, tokens
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Infusion:
    """A rate that was actually started (enacted), kept apart from what was suggested."""

    id: str
    session_id: str
    rate_ml_min: float
    started_at: datetime
    by: str | None
    recommendation_id: str | None
    created_at: datetime | None

    @classmethod
    def from_json(cls, data: Json) -> Infusion:
        w = "Infusion"
        return cls(
            id=_str(data, "id", w),
            session_id=_str(data, "session_id", w),
            rate_ml_min=_float(data, "rate_ml_min", w),
            started_at=_time(data, "started_at", w),
            by=_opt_str(data, "by", w),
            recommendation_id=_opt_str(data, "recommendation_id", w),
            created_at=_opt_time(data, "created_at", w),
        )


@dataclass(frozen=True)
class Job:
    id: str
    session_id: str
    kind: str
    trigger: str
    status: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    params: dict[str, Any]
    model_version_before: str | None
    model_version_after: str | None
    result: dict[str, Any]
    error: str | None

    FINISHED = frozenset({"SUCCEEDED", "FAILED", "CANCELLED"})

    @property
    def finished(self) -> bool:
        return self.status in self.FINISHED

    @classmethod
    def from_json(cls, data: Json) -> Job:
        w = "Job"
        error = data.get("error") if isinstance(data, Mapping) else None
        return cls(
            id=_str(data, "id", w),
            session_id=_str(data, "session_id", w),
            kind=_opt_str(data, "kind", w) or "fine_tune",
            trigger=_opt_str(data, "trigger", w) or "",
            status=_str(data, "status", w),
            created_at=_time(data, "created_at", w),
            started_at=_opt_time(data, "started_at", w),
            finished_at=_opt_time(data, "finished_at", w),
            params=_dict(data, "params", w),
            model_version_before=_opt_str(data, "model_version_before", w),
            model_version_after=_opt_str(data, "model_version_after", w),
            result=_dict(data, "result", w),
            error=None if error is None else str(error),
        )


@dataclass(frozen=True)
class ModelVersion:
    id: str
    version: str
    parent_version: str | None
    source: str
    job_id: str | None
    created_at: datetime | None
    metrics: dict[str, Any]

    @classmethod
    def from_json(cls, data: Json) -> ModelVersion:
        w = "ModelVersion"
        raw_id = _get(data, "id", w)
        return cls(
            id=str(raw_id),
            version=_str(data, "version", w),
            parent_version=_opt_str(data, "parent_version", w),
            source=_opt_str(data, "source", w) or "",
            job_id=_opt_str(data, "job_id", w),
            created_at=_opt_time(data, "created_at", w),
            metrics=_dict(data, "metrics", w),
        )


@dataclass(frozen=True)
class Alarm:
    id: str
    session_id: str
    type: str
    level: str
    message: str
    after_seq: int | None
    created_at: datetime
    acknowledged_by: str | None
    acknowledged_at: datetime | None
    silenced_until: datetime | None
    active: bool

    @classmethod
    def from_json(cls, data: Json) -> Alarm:
        w = "Alarm"
        return cls(
            id=_str(data, "id", w),
            session_id=_str(data, "session_id", w),
            type=_str(data, "type", w),
            level=_str(data, "level", w),
            message=_opt_str(data, "message", w) or "",
            after_seq=_opt_int(data, "after_seq", w),
            created_at=_time(data, "created_at", w),
            acknowledged_by=_opt_str(data, "acknowledged_by", w),
            acknowledged_at=_opt_time(data, "acknowledged_at", w),
            silenced_until=_opt_time(data, "silenced_until", w),
            active=_bool(data, "active", w, default=True),
        )


@dataclass(frozen=True)
class AuditEntry:
    id: int
    at: datetime
    actor: str
    action: str
    session_id: str | None
    model_version: str | None
    details: dict[str, Any]

    @classmethod
    def from_json(cls, data: Json) -> AuditEntry:
        w = "AuditEntry"
        return cls(
            id=_int(data, "id", w),
            at=_time(data, "at", w),
            actor=_str(data, "actor", w),
            action=_str(data, "action", w),
            session_id=_opt_str(data, "session_id", w),
            model_version=_opt_str(data, "model_version", w),
            details=_dict(data, "details", w),
        )


@dataclass(frozen=True)
class AuditPage:
    items: list[AuditEntry]
    next_before_id: int | None

    @classmethod
    def from_json(cls, data: Json) -> AuditPage:
        return cls(
            items=_list(data, "items", "AuditPage", AuditEntry.from_json),
            next_before_id=_opt_int(data, "next_before_id", "AuditPage"),
        )


@dataclass(frozen=True)
class CreatedToken:
    """A new bearer token; ``token`` is the plaintext, shown by the service only this once."""

    id: str
    role: str
    label: str | None
    session_id: str | None
    token: str

    @classmethod
    def from_json(cls, data: Json) -> CreatedToken:
        w = "CreatedToken"
        return cls(
            id=_str(data, "id", w),
            role=_str(data, "role", w),
            label=_opt_str(data, "label", w),
            session_id=_opt_str(data, "session_id", w),
            token=_str(data, "token", w),
        )


@dataclass(frozen=True)
class History:
    """A whole session as exported by ``GET .../history?format=json``."""

    session: Session
    readings: list[Reading]
    recommendations: list[Recommendation]
    infusions: list[Infusion]
    jobs: list[Job]
    model_versions: list[ModelVersion]
    alarms: list[Alarm]

    @classmethod
    def from_json(cls, data: Json) -> History:
        w = "History"
        return cls(
            session=Session.from_json(_get(data, "session", w)),
            readings=_list(data, "readings", w, Reading.from_json, default_empty=True),
            recommendations=_list(data, "recommendations", w, Recommendation.from_json, default_empty=True),
            infusions=_list(data, "infusions", w, Infusion.from_json, default_empty=True),
            jobs=_list(data, "jobs", w, Job.from_json, default_empty=True),
            model_versions=_list(data, "model_versions", w, ModelVersion.from_json, default_empty=True),
            alarms=_list(data, "alarms", w, Alarm.from_json, default_empty=True),
        )
