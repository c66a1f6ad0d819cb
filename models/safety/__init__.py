"""Safety layer around the controller: signal quality, layered caps, fallbacks, alarms and modes.

Pure (standard library + numpy); the app wires it into ingest -> controller -> store.
The API is documented in docs/SAFETY_API.md, the checks in docs/safety.md.
"""

from models.safety.alarms import AlarmSpec, alarm_key, fine_tune_rejected_alarm
from models.safety.caps import CapBinding, CapOutcome, VolumeLedger, apply_caps, effective_ceiling_ml_min
from models.safety.checks import (
    EncoderWindow,
    QualityVerdict,
    Reading,
    check_timestamp,
    check_value,
    is_stale,
    valid_until,
)
from models.safety.codes import (
    ARTEFACT_CODES,
    SOLVER_FAILURE_CODES,
    AlarmType,
    FallbackPolicy,
    Level,
    Mode,
    Reason,
    ReasonCode,
)
from models.safety.config import CapConfig, FallbackConfig, QualityConfig, SafetyConfig
from models.safety.decision import ControlResultLike, SafetyDecision, SessionSafetyState, SolverTimeout
from models.safety.quality import SignalQualityMonitor
from models.safety.session import SessionSafety, readings_to_restore
from models.safety.supervisor import stale_decision, supervise

__all__ = [
    "ARTEFACT_CODES",
    "SOLVER_FAILURE_CODES",
    "AlarmSpec",
    "AlarmType",
    "CapBinding",
    "CapConfig",
    "CapOutcome",
    "ControlResultLike",
    "EncoderWindow",
    "FallbackConfig",
    "FallbackPolicy",
    "Level",
    "Mode",
    "QualityConfig",
    "QualityVerdict",
    "Reading",
    "Reason",
    "ReasonCode",
    "SafetyConfig",
    "SafetyDecision",
    "SessionSafety",
    "SessionSafetyState",
    "SignalQualityMonitor",
    "SolverTimeout",
    "VolumeLedger",
    "alarm_key",
    "apply_caps",
    "check_timestamp",
    "check_value",
    "effective_ceiling_ml_min",
    "fine_tune_rejected_alarm",
    "is_stale",
    "readings_to_restore",
    "stale_decision",
    "supervise",
    "valid_until",
]
