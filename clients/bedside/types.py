"""What the service sends and receives (docs/API.md is the wire reference; ``/openapi.json`` its schema).

Everything the service sends is a pydantic model of the client's own (``Wire``): it reads the fields
the client uses and ignores fields it does not know, so a newer service with extra fields still works.
``Model.from_json(data)`` raises ``ProtocolError`` naming the first missing or mistyped field. JSON
types are not coerced: a number is never a string, a flag never a number (an integer is a number).
``tests/test_clients_drift.py`` checks every field here against the service's own schemas.

``ReadingIn`` is the one record the client sends: a plain dataclass that checks its values before
anything goes on the wire.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any, ClassVar, Generic, Self, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    model_validator,
)

from clients.bedside.errors import ProtocolError

T = TypeVar("T")


# --------------------------------------------------------------------------------------------------
# Timestamps and field types
# --------------------------------------------------------------------------------------------------


def _rfc3339(value: Any) -> datetime:
    if isinstance(value, datetime) and value.tzinfo is not None:
        return value  # already parsed (a model built in Python)
    if not isinstance(value, str):
        raise ValueError(f"expected an RFC 3339 timestamp string, got {value!r}")
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        raise ValueError(f"not an RFC 3339 timestamp: {value!r}") from None
    if parsed.tzinfo is None:
        raise ValueError(f"timestamp has no time zone: {value!r}")
    return parsed


def parse_time(value: str, where: str = "time") -> datetime:
    """An RFC 3339 timestamp as an aware ``datetime`` (``Z`` accepted)."""
    try:
        return _rfc3339(value)
    except ValueError as exc:
        raise ProtocolError(f"{where}: {exc}") from None


def format_time(value: datetime) -> str:
    """An aware ``datetime`` as the service's RFC 3339 UTC form (``...Z``, microseconds kept)."""
    if value.tzinfo is None:
        raise ValueError("timestamps sent to the service must be timezone-aware")
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _null_as(default: Any) -> BeforeValidator:
    """Read a JSON null (and, for text, an empty string) as ``default``."""

    def fill(value: Any) -> Any:
        if value is None or (isinstance(default, str) and value == ""):
            return copy.copy(default)
        return value

    return BeforeValidator(fill)


def _as_text(value: Any) -> Any:
    return None if value is None else str(value)


Time = Annotated[datetime, BeforeValidator(_rfc3339)]
Codes = Annotated[list[Annotated[str, BeforeValidator(str)]], _null_as([])]  # flags: any value as text
Extras = Annotated[dict[str, Any], _null_as({})]  # a free-form object; null reads as {}
Items = Annotated[list[T], _null_as([])]  # a list that may be missing or null (read as empty)


def _describe(where: str, exc: ValidationError) -> str:
    first = exc.errors(include_url=False)[0]
    path = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"])
    if first["type"] == "missing":
        parent, _, name = path.rpartition(".")
        return f"{where}{parent}: missing field {name!r}"
    if first["type"] == "model_type" and not path:
        return f"{where}: expected a JSON object, got {type(first['input']).__name__}"
    return f"{where}{path}: {first['msg']}, got {first['input']!r}"[:500]


class Wire(BaseModel):
    """A record the service sends: documented fields read, unknown fields ignored, never changed."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    @classmethod
    def from_json(cls, data: Any) -> Self:
        """Read one decoded JSON value; ``ProtocolError`` names the first field that is off."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ProtocolError(_describe(cls.__name__, exc)) from None


# --------------------------------------------------------------------------------------------------
# Sessions
# --------------------------------------------------------------------------------------------------


class Session(Wire):
    id: StrictStr
    patient_label: StrictStr
    weight_kg: StrictFloat
    controller: StrictStr
    target_map_mmhg: StrictFloat
    floor_map_mmhg: StrictFloat
    confidence: StrictFloat
    u_max_ml_min: StrictFloat
    sample_interval_s: StrictFloat
    mode: StrictStr
    status: StrictStr
    model_version: StrictStr
    last_seq: StrictInt | None = None
    readings_count: Annotated[StrictInt, _null_as(0)] = 0
    created_at: Time
    updated_at: Time | None = None
    closed_at: Time | None = None
    first_reading_time: Time | None = None
    fine_tune: Extras = Field(default_factory=dict)
    safety: Extras = Field(default_factory=dict)


class ItemList(Wire, Generic[T]):
    """A list route's answer (jobs, model versions); the pages below add how they page."""

    items: list[T]


class Page(ItemList[T]):
    """One page of a route paged by offset (sessions, infusions, alarms)."""

    total: StrictInt | None = None
    limit: StrictInt | None = None
    offset: StrictInt | None = None


class SeqPage(ItemList[T]):
    """One page of a route paged by seq (readings, recommendations): the next page is after ``next_since_seq``."""

    next_since_seq: StrictInt | None = None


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


class Reading(Wire):
    """A stored reading as the service returns it."""

    seq: StrictInt
    time: Time
    map_mmhg: StrictFloat
    delivered_rate_ml_min: StrictFloat | None = None
    received_at: Time | None = None
    quality_flags: Codes = Field(default_factory=list)
    used_by_model: StrictBool = True


class ReadingStatus(Wire):
    seq: StrictInt
    duplicate: StrictBool = False
    quality_flags: Codes = Field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Recommendations
# --------------------------------------------------------------------------------------------------


class HorizonStep(Wire):
    step: StrictInt
    time_offset_min: StrictFloat
    planned_rate_ml_min: StrictFloat
    predicted_map_mean_mmhg: StrictFloat
    predicted_map_sigma_mmhg: StrictFloat
    lower_bound_mmhg: StrictFloat
    margin_mmhg: StrictFloat


class Coded(Wire):
    """A record named by its ``code``; a bare code string is read as the record with only that code."""

    code: StrictStr

    @model_validator(mode="before")
    @classmethod
    def _bare_code(cls, data: Any) -> Any:
        return {"code": data} if isinstance(data, str) else data


class Reason(Coded):
    """One limit or event that shaped the rate (controller bound, cap, fallback cause)."""

    message: Annotated[StrictStr, _null_as("")] = ""
    level: Annotated[StrictStr, _null_as("info")] = "info"


class CapBound(Coded):
    """A safety cap that lowered the controller's rate, from ``before_ml_min`` to ``after_ml_min``."""

    limit_ml_min: StrictFloat | None = None
    before_ml_min: StrictFloat | None = None
    after_ml_min: StrictFloat | None = None
    message: Annotated[StrictStr, _null_as("")] = ""


class SolverInfo(Wire):
    status: StrictStr | None = None
    message: Annotated[StrictStr, _null_as("")] = ""
    iterations: StrictInt | None = None
    solve_ms: StrictFloat | None = None


class Recommendation(Wire):
    """A suggested rate (after the safety layer) with the forecast and every reason that shaped it."""

    id: StrictStr
    session_id: StrictStr
    after_seq: StrictInt
    rate_ml_min: StrictFloat
    controller_rate_ml_min: StrictFloat | None = None
    controller: StrictStr
    mode: Annotated[StrictStr, _null_as("advisory")] = "advisory"
    model_version: StrictStr
    created_at: Time
    reading_time: Time | None = None
    valid_until: Time | None = None
    stale: StrictBool = False
    fallback: StrictBool = False
    fallback_reason: StrictStr | None = None
    min_margin_mmhg: StrictFloat | None = None
    constraint_enforced: StrictBool = False
    constraint_satisfied: StrictBool | None = None  # None when no solve ran (a fallback)
    solver: Annotated[SolverInfo, _null_as({})] = Field(default_factory=SolverInfo)
    horizon: Items[HorizonStep] = Field(default_factory=list)
    reasons: Items[Reason] = Field(default_factory=list)
    caps_bound: Items[CapBound] = Field(default_factory=list)
    quality_flags: Codes = Field(default_factory=list)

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


class IngestResult(Wire):
    """The answer to a batch of readings: ``recommendation`` is None while the model warms up."""

    accepted: StrictInt
    duplicates: Annotated[StrictInt, _null_as(0)] = 0
    last_seq: StrictInt
    status: StrictStr
    readings_needed: Annotated[StrictInt, _null_as(0)] = 0
    readings: Items[ReadingStatus] = Field(default_factory=list)
    recommendation: Recommendation | None = None

    @property
    def warming_up(self) -> bool:
        return self.status == "warming_up"


# --------------------------------------------------------------------------------------------------
# Infusions, jobs, model versions, alarms, audit, tokens
# --------------------------------------------------------------------------------------------------


class Infusion(Wire):
    """A rate that was actually started (enacted), kept apart from what was suggested."""

    id: StrictStr
    session_id: StrictStr
    rate_ml_min: StrictFloat
    started_at: Time
    by: StrictStr | None = None
    recommendation_id: StrictStr | None = None
    created_at: Time | None = None


class Job(Wire):
    id: StrictStr
    session_id: StrictStr
    kind: Annotated[StrictStr, _null_as("fine_tune")] = "fine_tune"
    trigger: Annotated[StrictStr, _null_as("")] = ""
    status: StrictStr
    created_at: Time
    started_at: Time | None = None
    finished_at: Time | None = None
    params: Extras = Field(default_factory=dict)
    model_version_before: StrictStr | None = None
    model_version_after: StrictStr | None = None
    result: Extras = Field(default_factory=dict)
    error: Annotated[str | None, BeforeValidator(_as_text)] = None

    FINISHED: ClassVar[frozenset[str]] = frozenset({"SUCCEEDED", "FAILED", "CANCELLED"})

    @property
    def finished(self) -> bool:
        return self.status in self.FINISHED


class ModelVersion(Wire):
    id: Annotated[str, BeforeValidator(str)]
    version: StrictStr
    parent_id: StrictStr | None = None
    source: Annotated[StrictStr, _null_as("")] = ""
    job_id: StrictStr | None = None
    created_at: Time | None = None
    metrics: Extras = Field(default_factory=dict)


class Alarm(Wire):
    id: StrictStr
    session_id: StrictStr
    type: StrictStr
    level: StrictStr
    message: Annotated[StrictStr, _null_as("")] = ""
    after_seq: StrictInt | None = None
    created_at: Time
    acknowledged_by: StrictStr | None = None
    acknowledged_at: Time | None = None
    silenced_until: Time | None = None
    active: StrictBool = True


class AuditEntry(Wire):
    id: StrictInt
    at: Time
    actor: StrictStr
    action: StrictStr
    session_id: StrictStr | None = None
    model_version: StrictStr | None = None
    details: Extras = Field(default_factory=dict)


class AuditPage(Wire):
    items: list[AuditEntry]
    next_before_id: StrictInt | None = None


class CreatedToken(Wire):
    """A new bearer token; ``token`` is the plaintext, shown by the service only this once."""

    id: StrictStr
    role: StrictStr
    label: StrictStr | None = None
    session_id: StrictStr | None = None
    token: StrictStr


class History(Wire):
    """A whole session as exported by ``GET .../history?format=json``."""

    session: Session
    readings: Items[Reading] = Field(default_factory=list)
    recommendations: Items[Recommendation] = Field(default_factory=list)
    infusions: Items[Infusion] = Field(default_factory=list)
    jobs: Items[Job] = Field(default_factory=list)
    model_versions: Items[ModelVersion] = Field(default_factory=list)
    alarms: Items[Alarm] = Field(default_factory=list)
