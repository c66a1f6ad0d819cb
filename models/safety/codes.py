"""Enumerations shared by the safety layer: levels, modes, alarm types and reason codes.

Every value is the string that goes on the wire and into the database, so they never change.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Level(StrEnum):
    INFO = "info"
    WARNING = "warning"
    URGENT = "urgent"


class Mode(StrEnum):
    """Advisory: a clinician enacts each rate. Closed loop: a pump applies it."""

    ADVISORY = "advisory"
    CLOSED_LOOP = "closed_loop"


class FallbackPolicy(StrEnum):
    HOLD_LAST = "hold_last"
    SAFE_RATE = "safe_rate"


class AlarmType(StrEnum):
    STALE_DATA = "stale_data"
    ARTEFACT = "artefact"
    PREDICTED_FLOOR_BREACH = "predicted_floor_breach"
    MEASURED_BELOW_FLOOR = "measured_below_floor"
    SOLVER_FALLBACK = "solver_fallback"
    FINE_TUNE_REJECTED = "fine_tune_rejected"
    PROFOUND_HYPOTENSION = "profound_hypotension"


class ReasonCode(StrEnum):
    # signal quality, per reading
    NON_FINITE_MAP = "non_finite_map"
    IMPLAUSIBLE_LOW = "implausible_low"
    IMPLAUSIBLE_HIGH = "implausible_high"
    ZEROING_ARTEFACT = "zeroing_artefact"
    FLUSH_ARTEFACT = "flush_artefact"
    FUTURE_TIMESTAMP = "future_timestamp"
    TIME_NOT_INCREASING = "time_not_increasing"
    FLAT_LINE = "flat_line"
    SUSPECT_JUMP = "suspect_jump"
    SPIKE = "spike"
    LEVEL_SHIFT = "level_shift"
    GAP_FILLED = "gap_filled"
    GAP_RESET = "gap_reset"
    WARMING_UP = "warming_up"
    WINDOW_DEGRADED = "window_degraded"
    STALE_STREAM = "stale_stream"
    PROFOUND_HYPOTENSION = "profound_hypotension"  # a sustained, consistent MAP below 30 mmHg: physiology
    # caps, applied after the controller in this order
    CAP_NEGATIVE = "cap_negative"
    CAP_U_MAX = "cap_u_max"
    CAP_SESSION_MAX = "cap_session_max"
    CAP_STEP_CHANGE = "cap_step_change"
    CAP_VOLUME_WINDOW = "cap_volume_window"
    # fallback reasons
    SOLVER_EXCEPTION = "solver_exception"
    SOLVER_TIMEOUT = "solver_timeout"
    SOLVER_STATUS = "solver_status"
    NON_FINITE_OUTPUT = "non_finite_output"
    FLAGGED_INPUT = "flagged_input"
    NO_CONTROLLER_RESULT = "no_controller_result"
    RESCUE_PROFOUND_HYPOTENSION = "rescue_profound_hypotension"  # the rescue rate, not the model's
    # alarm-only conditions
    PREDICTED_FLOOR_BREACH = "predicted_floor_breach"
    MEASURED_BELOW_FLOOR = "measured_below_floor"
    FINE_TUNE_REJECTED = "fine_tune_rejected"


# Flags on the newest reading that raise an artefact alarm, most specific first (the alarm names the
# first one present). All but LEVEL_SHIFT also make the reading unusable.
ARTEFACT_CODES: tuple[ReasonCode, ...] = (
    ReasonCode.FLUSH_ARTEFACT,
    ReasonCode.ZEROING_ARTEFACT,
    ReasonCode.NON_FINITE_MAP,
    ReasonCode.IMPLAUSIBLE_HIGH,
    ReasonCode.IMPLAUSIBLE_LOW,
    ReasonCode.FUTURE_TIMESTAMP,
    ReasonCode.TIME_NOT_INCREASING,
    ReasonCode.FLAT_LINE,
    ReasonCode.LEVEL_SHIFT,
    ReasonCode.SUSPECT_JUMP,
)

# Alarms about the patient, not the signal: an episode stays open until the condition has been clear
# for FallbackConfig.alarm_clear_after_s, so a MAP hovering at the floor is one episode, while a new
# breach after recovery opens a new one (and the app notifies again).
EPISODE_ALARM_TYPES: frozenset[AlarmType] = frozenset(
    {AlarmType.MEASURED_BELOW_FLOOR, AlarmType.PREDICTED_FLOOR_BREACH, AlarmType.PROFOUND_HYPOTENSION}
)

SOLVER_FAILURE_CODES: frozenset[ReasonCode] = frozenset(
    {
        ReasonCode.SOLVER_EXCEPTION,
        ReasonCode.SOLVER_TIMEOUT,
        ReasonCode.SOLVER_STATUS,
        ReasonCode.NON_FINITE_OUTPUT,
    }
)


@dataclass(frozen=True)
class Reason:
    """One machine-readable code with its level and a sentence a clinician can read."""

    code: ReasonCode
    level: Level
    detail: str

    def to_dict(self) -> dict[str, str]:
        return {"code": self.code.value, "level": self.level.value, "detail": self.detail}
