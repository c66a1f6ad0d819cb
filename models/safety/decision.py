"""What the supervisor remembers for a session (``SessionSafetyState``) and what it decides
(``SafetyDecision``), with the controller result it reads (``ControlResultLike``)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from models.safety.alarms import AlarmSpec
from models.safety.caps import CapBinding, VolumeLedger
from models.safety.codes import Mode, Reason, ReasonCode


class SolverTimeout(TimeoutError):
    """The app passes (or raises) this when ``solve()`` exceeded its time budget."""


class ControlResultLike(Protocol):
    """The fields of models.control.ControlResult the supervisor reads (docs/CONTRACTS.md)."""

    controller: str
    rate_ml_min: float
    lower_mmhg: np.ndarray
    mean_mmhg: np.ndarray
    solver_status: str


@dataclass
class SessionSafetyState:
    """What the supervisor remembers between decisions for one session."""

    mode: Mode = Mode.ADVISORY
    last_enacted_rate_ml_min: float | None = None
    last_enacted_s: float | None = None
    ledger: VolumeLedger = field(default_factory=VolumeLedger)
    active_alarm_keys: set[str] = field(default_factory=set)
    alarm_last_seen_s: dict[str, float] = field(default_factory=dict)  # when each open key last held
    last_recommended_rate_ml_min: float | None = None  # the previous decision's rate
    latest_map_mmhg: float | None = None  # the newest physiological MAP (usable, or a profound low)
    # (time, rate) each time the enacted rate was set: to find the rate in force before suspect data began
    enacted_history: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=256))

    def set_enacted(self, rate_ml_min: float, time_s: float) -> None:
        self.last_enacted_rate_ml_min = max(0.0, rate_ml_min)
        if math.isfinite(time_s):
            self.last_enacted_s = time_s
            self.enacted_history.append((time_s, self.last_enacted_rate_ml_min))

    def rate_in_force_at(self, time_s: float) -> float | None:
        """The enacted rate as of ``time_s`` (the latest set at or before it), if still remembered."""
        found = None
        for when, rate in self.enacted_history:
            if when > time_s:
                break
            found = rate
        return found

    def volume_in_period_ml(self, now_s: float, period_min: float) -> float:
        """Delivered volume over the trailing period, plus what the last rate has run since the ledger ends."""
        if not math.isfinite(now_s):
            return math.inf
        volume = self.ledger.volume_ml(now_s - period_min * 60.0, now_s)
        last_end = self.ledger.last_end_s
        running = self.last_enacted_rate_ml_min
        if last_end is not None and running is not None and math.isfinite(running) and now_s > last_end:
            start = max(last_end, now_s - period_min * 60.0)
            volume += max(0.0, running) * max(0.0, now_s - start) / 60.0
        return volume


@dataclass(frozen=True)
class SafetyDecision:
    rate_ml_min: float
    suggested_rate_ml_min: float | None
    fallback: bool
    fallback_reason: ReasonCode | None
    reasons: tuple[Reason, ...]
    caps_bound: tuple[CapBinding, ...]
    alarms: tuple[AlarmSpec, ...]
    cleared_alarm_keys: tuple[str, ...]
    issued_s: float
    valid_until_s: float
    fresh: bool
    mode: Mode
    based_on_seq: int | None
    controller: str | None = None
    solver_status: str | None = None

    def reason_codes(self) -> list[str]:
        return [r.code.value for r in self.reasons]

    def to_dict(self) -> dict[str, Any]:
        return {
            "rate_ml_min": self.rate_ml_min,
            "suggested_rate_ml_min": self.suggested_rate_ml_min,
            "fallback": self.fallback,
            "fallback_reason": self.fallback_reason.value if self.fallback_reason else None,
            "reasons": [r.to_dict() for r in self.reasons],
            "caps_bound": [b.to_dict() for b in self.caps_bound],
            "alarms": [a.to_dict() for a in self.alarms],
            "cleared_alarm_keys": list(self.cleared_alarm_keys),
            "issued_s": self.issued_s,
            "valid_until_s": self.valid_until_s,
            "fresh": self.fresh,
            "mode": self.mode.value,
            "based_on_seq": self.based_on_seq,
            "controller": self.controller,
            "solver_status": self.solver_status,
        }
