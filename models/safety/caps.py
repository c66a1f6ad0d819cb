"""Layered caps on the recommended rate, applied after the controller; each reports when it bound.

All caps are upper bounds (plus the floor at 0): they can only lower a rate, never raise it, so the
controller's own constraints are never weakened. Decreases are never limited: stopping fluid is
always allowed.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

from models.safety.codes import ReasonCode
from models.safety.config import CapConfig


@dataclass(frozen=True)
class CapBinding:
    code: ReasonCode
    limit_ml_min: float
    before_ml_min: float
    after_ml_min: float
    detail: str

    def to_dict(self) -> dict[str, float | str]:
        return {
            "code": self.code.value,
            "limit_ml_min": self.limit_ml_min,
            "before_ml_min": self.before_ml_min,
            "after_ml_min": self.after_ml_min,
            "detail": self.detail,
        }


@dataclass(frozen=True)
class CapOutcome:
    rate_ml_min: float
    bindings: tuple[CapBinding, ...]

    def bound(self, code: ReasonCode) -> bool:
        return any(b.code == code for b in self.bindings)


@dataclass
class VolumeLedger:
    """Delivered volume as piecewise-constant rates over non-overlapping [start, end) intervals (seconds)."""

    _starts: list[float] = field(default_factory=list)
    _ends: list[float] = field(default_factory=list)
    _rates: list[float] = field(default_factory=list)
    horizon_s: float = 25 * 3600.0  # older intervals are dropped: longer than any cap period (max 24 h)

    def add(self, start_s: float, end_s: float, rate_ml_min: float) -> None:
        if not (math.isfinite(start_s) and math.isfinite(end_s) and end_s > start_s):
            return
        rate = rate_ml_min if math.isfinite(rate_ml_min) and rate_ml_min > 0 else 0.0
        if self._ends and start_s < self._ends[-1]:
            start_s = self._ends[-1]  # never count the same interval twice
            if end_s <= start_s:
                return
        self._starts.append(start_s)
        self._ends.append(end_s)
        self._rates.append(rate)
        cutoff = end_s - self.horizon_s
        drop = bisect.bisect_left(self._ends, cutoff)
        if drop:
            del self._starts[:drop], self._ends[:drop], self._rates[:drop]

    @property
    def last_end_s(self) -> float | None:
        return self._ends[-1] if self._ends else None

    def volume_ml(self, since_s: float, until_s: float) -> float:
        total = 0.0
        first = bisect.bisect_right(self._ends, since_s)  # intervals are sorted and disjoint
        for i in range(first, len(self._ends)):
            start, end = self._starts[i], self._ends[i]
            if start >= until_s:
                break
            overlap = min(end, until_s) - max(start, since_s)
            if overlap > 0:
                total += self._rates[i] * overlap / 60.0
        return total


def apply_caps(
    rate_ml_min: float,
    cfg: CapConfig,
    *,
    last_enacted_ml_min: float | None,
    volume_in_period_ml: float,
    limit_step: bool = True,
) -> CapOutcome:
    """Negative -> u_max -> session max -> step increase -> volume window. Result finite, in [0, u_max]."""
    bindings: list[CapBinding] = []
    rate = rate_ml_min if math.isfinite(rate_ml_min) else 0.0

    def bind(code: ReasonCode, limit: float, detail: str) -> None:
        nonlocal rate
        bindings.append(CapBinding(code, limit, rate, limit, detail))
        rate = limit

    if rate < 0.0:
        bind(ReasonCode.CAP_NEGATIVE, 0.0, f"negative rate {rate:.2f} ml/min raised to 0")
    if rate > cfg.u_max_ml_min:
        bind(ReasonCode.CAP_U_MAX, cfg.u_max_ml_min, f"absolute maximum {cfg.u_max_ml_min:.1f} ml/min")
    if rate > cfg.session_max_ml_min:
        bind(
            ReasonCode.CAP_SESSION_MAX,
            cfg.session_max_ml_min,
            f"session maximum {cfg.session_max_ml_min:.1f} ml/min",
        )
    if limit_step and last_enacted_ml_min is not None and math.isfinite(last_enacted_ml_min):
        step_limit = max(0.0, last_enacted_ml_min) + cfg.max_step_increase_ml_min
        if rate > step_limit:
            bind(
                ReasonCode.CAP_STEP_CHANGE,
                step_limit,
                f"increase limited to +{cfg.max_step_increase_ml_min:.1f} ml/min per step "
                f"over the enacted {max(0.0, last_enacted_ml_min):.1f} ml/min",
            )
    # An unknown volume counts as the whole cap: no more fluid until the ledger is sane again.
    used = max(0.0, volume_in_period_ml) if math.isfinite(volume_in_period_ml) else cfg.volume_cap_ml
    volume_limit = max(0.0, (cfg.volume_cap_ml - used) / cfg.step_min)
    if rate > volume_limit:
        bind(
            ReasonCode.CAP_VOLUME_WINDOW,
            volume_limit,
            f"{used:.0f} of {cfg.volume_cap_ml:.0f} ml ({cfg.volume_cap_ml_per_kg:.1f} ml/kg) given in the "
            f"last {cfg.volume_period_min:.0f} min",
        )
    # Belt and braces: the result is in [0, u_max] whatever happened above.
    rate = min(max(rate, 0.0), cfg.u_max_ml_min, cfg.session_max_ml_min)
    return CapOutcome(rate, tuple(bindings))


def effective_ceiling_ml_min(cfg: CapConfig, volume_in_period_ml: float) -> float:
    """The highest rate the caps would allow now, ignoring the step limit (for the breach check)."""
    used = max(0.0, volume_in_period_ml) if math.isfinite(volume_in_period_ml) else cfg.volume_cap_ml
    return max(0.0, min(cfg.ceiling_ml_min, (cfg.volume_cap_ml - used) / cfg.step_min))
