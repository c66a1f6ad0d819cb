"""Session schemas: create, update, mode switch, the session as served."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from app.schemas import examples as ex
from app.schemas.base import JSON_INTEGER, JsonInt, Label, Out, Strict, with_examples
from app.schemas.enums import ClockSource, ControllerKind, CostMode, FallbackPolicy, Mode, SessionStatus


class FineTuneSchedule(Strict):
    enabled: bool = Field(default=True, description="Run the automatic fine-tunes at all.")
    start_min: float = Field(
        default=60.0, ge=0, le=10_000, description="First fine-tune, minutes of session time."
    )
    every_min: float = Field(
        default=30.0, gt=0, le=10_000, description="Minutes between scheduled fine-tunes."
    )
    stop_min: float = Field(
        default=150.0, ge=0, le=10_000, description="No scheduled fine-tune after this minute."
    )
    window_min: float = Field(
        default=30.0, ge=2, le=600, description="Train on the latest this many minutes of data."
    )
    epochs: JsonInt = Field(default=12, ge=1, le=200, description="Epochs per fine-tune (the paper's 12).")
    # Bounds before the validator, inside the optional type: else the OpenAPI shows raw "ge"/"le" keys
    # instead of minimum/maximum, and clients (and schemathesis) cannot see them.
    seed: Annotated[int, Field(ge=0, le=2**31 - 1), JSON_INTEGER] | None = Field(
        default=None,
        description="Fine-tune seed (with the trigger seq) for reproducible runs; null = derived from the session id.",
    )

    model_config = with_examples(ex.FINE_TUNE_DEFAULTS, {**ex.FINE_TUNE_DEFAULTS, "enabled": False})


class SafetySettings(Strict):
    max_rate_ml_min: float | None = Field(
        default=None, gt=0, le=1000, description="The session's own rate cap; null = u_max_ml_min."
    )
    max_step_increase_ml_min: float | None = Field(
        default=25.0,
        gt=0,
        le=1000,
        description="Largest increase over the last enacted rate per step; null = off.",
    )
    volume_cap_ml_kg: float | None = Field(
        default=40.0,
        gt=0,
        le=1000,
        description="Cumulative volume cap (ml/kg) per volume_period_min; null = off.",
    )
    volume_period_min: float = Field(
        default=60.0, gt=0, le=1440, description="Trailing period of the volume cap."
    )
    fallback: FallbackPolicy = Field(
        default="hold_last", description="On a fallback hold the last enacted rate, or give safe_rate_ml_min."
    )
    safe_rate_ml_min: float = Field(
        default=0.0, ge=0, le=1000, description="Rate used by the safe_rate fallback."
    )
    rescue_rate_ml_min: float | None = Field(
        default=None,
        gt=0,
        le=1000,
        description="Rate recommended in profound hypotension (MAP < 30 mmHg, confirmed); null = u_max.",
    )
    escalate_after_min: float = Field(
        default=2.0,
        gt=0,
        le=60,
        description="An unacknowledged urgent alarm is notified again (escalated) after each this many minutes.",
    )
    clock: ClockSource = Field(
        default="server",
        description=(
            "server: reading times are checked against the server clock (bedside). readings: the "
            "session's clock is its readings' own times (replay, simulators, load tests); set at creation."
        ),
    )

    model_config = with_examples(ex.SAFETY_DEFAULTS)


class SessionSettings(Strict):
    """A session's settings: declared once here, taken by create, stored in the session row, run by the
    runtime (``app.runtime.patient.PatientSettings``) and recorded in the audit log."""

    patient_label: Label
    weight_kg: float = Field(gt=0, le=300)
    controller: ControllerKind = "srbf"
    cost_mode: CostMode = Field(
        default="tracking",
        description=(
            "MPC cost: tracking (offset-free: disturbance estimate, steady-state target; the default) or "
            "paper (the paper's Q, R, S, for reproduction; MAP settles below target)"
        ),
    )
    target_map_mmhg: float = Field(default=80.0, ge=40, le=150)
    floor_map_mmhg: float = Field(default=60.0, ge=30, le=150)
    confidence: float = Field(default=0.95, ge=0.5, le=0.999)
    u_max_ml_min: float = Field(default=100.0, gt=0, le=1000)
    sample_interval_s: float = Field(default=6.0, ge=1, le=60)
    mode: Mode = "advisory"
    fine_tune: FineTuneSchedule = Field(default_factory=FineTuneSchedule)
    safety: SafetySettings = Field(default_factory=SafetySettings)


class SessionCreate(SessionSettings):
    model_config = with_examples(ex.SESSION_CREATE_MINIMAL, ex.SESSION_CREATE_FULL)

    # A field validator (target is declared before floor), so the 422 names floor_map_mmhg as its field.
    @field_validator("floor_map_mmhg")
    @classmethod
    def _floor_below_target(cls, floor: float, info: ValidationInfo) -> float:
        target = info.data.get("target_map_mmhg")
        if target is not None and floor >= target:
            raise PydanticCustomError(
                "floor_not_below_target", "floor_map_mmhg must be below target_map_mmhg"
            )
        return floor


class SessionUpdate(Strict):
    patient_label: Label | None = None
    cost_mode: CostMode | None = None
    target_map_mmhg: float | None = Field(default=None, ge=40, le=150)
    floor_map_mmhg: float | None = Field(default=None, ge=30, le=150)
    confidence: float | None = Field(default=None, ge=0.5, le=0.999)
    u_max_ml_min: float | None = Field(default=None, gt=0, le=1000)
    fine_tune: FineTuneSchedule | None = None
    safety: SafetySettings | None = None

    model_config = with_examples({"target_map_mmhg": 75.0, "floor_map_mmhg": 60.0})


class ModeChange(Strict):
    mode: Mode
    by: Label = Field(description="Who switched (recorded in the audit log).")
    reason: str | None = Field(default=None, max_length=500)

    model_config = with_examples({"mode": "closed_loop", "by": "dr. a", "reason": "pump attached"})


class SessionOut(Out):
    id: str
    patient_label: str
    weight_kg: float
    controller: ControllerKind
    cost_mode: CostMode
    target_map_mmhg: float
    floor_map_mmhg: float
    confidence: float
    u_max_ml_min: float
    sample_interval_s: float
    mode: Mode
    status: SessionStatus
    fine_tune: FineTuneSchedule
    safety: SafetySettings
    model_version: str
    last_seq: int | None
    readings_count: int
    first_reading_time: datetime | None
    created_at: datetime
    updated_at: datetime
    closed_at: datetime | None

    model_config = with_examples(ex.SESSION, ex.SESSION_CLOSED)

    @classmethod
    def from_row(cls, row: object, model_version: str) -> SessionOut:
        return cls.of(row, model_version=model_version)


class SessionPage(Out):
    items: list[SessionOut]
    total: int
    limit: int
    offset: int

    model_config = with_examples({"items": [ex.SESSION], "total": 1, "limit": 50, "offset": 0})
