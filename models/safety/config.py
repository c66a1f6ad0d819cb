"""Safety configuration: signal-quality thresholds, layered caps and the fallback policy."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from models.safety.codes import FallbackPolicy


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ValueError(f"{name}: {message}")


def _finite_positive(value: float, name: str) -> None:
    _require(math.isfinite(value) and value > 0, name, f"must be a finite positive number, got {value!r}")


@dataclass(frozen=True)
class QualityConfig:
    sample_interval_s: float = 6.0
    plausible_low_mmhg: float = 30.0
    plausible_high_mmhg: float = 200.0
    zeroing_below_mmhg: float = 5.0
    flush_above_mmhg: float = 250.0
    future_tolerance_s: float = 5.0
    flat_line_count: int = 10
    flat_tolerance_mmhg: float = 1e-6
    jump_threshold_mmhg: float = 15.0
    baseline_count: int = 5
    level_shift_confirm_count: int = 5
    large_jump_mmhg: float = 30.0  # a jump this big is only accepted as a level after ...
    large_shift_confirm_count: int = 10  # ... this many readings (flush/sampling episodes last 2-6)
    # Profound hypotension (docs/safety.md): readings in [zeroing_below, plausible_low) are physiology
    # once this many in a row follow on from the last reading within jump_threshold per sample ...
    profound_confirm_count: int = 3
    # ... or, without such an approach (a fast fall, a session that starts that low), this many.
    profound_sustained_count: int = 10
    profound_hover_mmhg: float = 5.0  # usable readings below plausible_low + this keep the low run going
    stale_after_intervals: float = 2.0
    window: int = 20
    # readings kept for the controller: the encoder window (20) plus the disturbance estimate's fit
    # stretch (DisturbanceConfig.fit_steps, 150; tests/test_safety_quality.py keeps the two in step)
    history: int = 170
    max_gap_fill_samples: int = 3
    max_filled_in_window: int = 5

    def __post_init__(self) -> None:
        _finite_positive(self.sample_interval_s, "sample_interval_s")
        _require(
            self.plausible_low_mmhg < self.plausible_high_mmhg,
            "plausible_low_mmhg",
            "must be below plausible_high_mmhg",
        )
        _require(self.future_tolerance_s >= 0, "future_tolerance_s", "must be >= 0")
        _require(self.flat_line_count >= 2, "flat_line_count", "must be >= 2")
        _finite_positive(self.jump_threshold_mmhg, "jump_threshold_mmhg")
        _require(self.baseline_count >= 1, "baseline_count", "must be >= 1")
        _require(self.level_shift_confirm_count >= 1, "level_shift_confirm_count", "must be >= 1")
        _require(
            self.large_shift_confirm_count >= self.level_shift_confirm_count,
            "large_shift_confirm_count",
            "must be >= level_shift_confirm_count",
        )
        _require(self.profound_confirm_count >= 2, "profound_confirm_count", "must be >= 2")
        _require(
            self.profound_sustained_count >= self.profound_confirm_count,
            "profound_sustained_count",
            "must be >= profound_confirm_count",
        )
        _finite_positive(self.stale_after_intervals, "stale_after_intervals")
        _require(self.window >= 1, "window", "must be >= 1")
        _require(self.max_gap_fill_samples >= 0, "max_gap_fill_samples", "must be >= 0")
        _require(self.max_filled_in_window >= 0, "max_filled_in_window", "must be >= 0")

    @property
    def stale_after_s(self) -> float:
        return self.stale_after_intervals * self.sample_interval_s


@dataclass(frozen=True)
class CapConfig:
    u_max_ml_min: float = 100.0
    session_max_ml_min: float = 100.0
    max_step_increase_ml_min: float = 25.0
    volume_cap_ml_per_kg: float = 40.0
    volume_period_min: float = 60.0
    weight_kg: float = 70.0
    step_min: float = 0.1

    def __post_init__(self) -> None:
        _finite_positive(self.u_max_ml_min, "u_max_ml_min")
        _finite_positive(self.session_max_ml_min, "session_max_ml_min")
        _finite_positive(self.max_step_increase_ml_min, "max_step_increase_ml_min")
        _finite_positive(self.volume_cap_ml_per_kg, "volume_cap_ml_per_kg")
        _finite_positive(self.volume_period_min, "volume_period_min")
        _finite_positive(self.weight_kg, "weight_kg")
        _finite_positive(self.step_min, "step_min")

    @property
    def volume_cap_ml(self) -> float:
        return self.volume_cap_ml_per_kg * self.weight_kg

    @property
    def ceiling_ml_min(self) -> float:
        """The lower of the absolute and the session maximum (the session max never raises u_max)."""
        return min(self.u_max_ml_min, self.session_max_ml_min)


@dataclass(frozen=True)
class FallbackConfig:
    policy: FallbackPolicy = FallbackPolicy.HOLD_LAST
    safe_rate_ml_min: float = 0.0
    floor_mmhg: float = 60.0
    accepted_statuses: tuple[str, ...] = ("optimal", "iteration_limit", "constraint_unmet")
    breach_rate_tolerance_ml_min: float = 0.5
    rescue_rate_ml_min: float | None = None  # profound hypotension: None = the cap ceiling (u_max)
    alarm_clear_after_s: float = 60.0  # a patient alarm's episode ends after this long clear

    def __post_init__(self) -> None:
        _require(
            math.isfinite(self.safe_rate_ml_min) and self.safe_rate_ml_min >= 0,
            "safe_rate_ml_min",
            f"must be a finite rate >= 0, got {self.safe_rate_ml_min!r}",
        )
        _require(math.isfinite(self.floor_mmhg), "floor_mmhg", "must be finite")
        _require(self.breach_rate_tolerance_ml_min >= 0, "breach_rate_tolerance_ml_min", "must be >= 0")
        _require(
            self.rescue_rate_ml_min is None
            or (math.isfinite(self.rescue_rate_ml_min) and self.rescue_rate_ml_min > 0),
            "rescue_rate_ml_min",
            f"must be None or a finite rate > 0, got {self.rescue_rate_ml_min!r}",
        )
        _require(
            math.isfinite(self.alarm_clear_after_s) and self.alarm_clear_after_s >= 0,
            "alarm_clear_after_s",
            f"must be a finite number >= 0, got {self.alarm_clear_after_s!r}",
        )
        object.__setattr__(self, "policy", FallbackPolicy(self.policy))
        object.__setattr__(self, "accepted_statuses", tuple(self.accepted_statuses))


@dataclass(frozen=True)
class SafetyConfig:
    quality: QualityConfig = field(default_factory=QualityConfig)
    caps: CapConfig = field(default_factory=CapConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)

    @classmethod
    def for_session(
        cls,
        *,
        weight_kg: float,
        u_max_ml_min: float = 100.0,
        sample_interval_s: float = 6.0,
        floor_mmhg: float = 60.0,
        window: int = 20,
        absolute_u_max_ml_min: float = 100.0,
        **overrides: Any,
    ) -> SafetyConfig:
        """One session's config; ``overrides`` may name any field of the three parts."""
        quality = QualityConfig(sample_interval_s=sample_interval_s, window=window)
        caps = CapConfig(
            u_max_ml_min=absolute_u_max_ml_min,
            session_max_ml_min=u_max_ml_min,
            weight_kg=weight_kg,
            step_min=sample_interval_s / 60.0,
        )
        fallback = FallbackConfig(floor_mmhg=floor_mmhg)
        parts: dict[str, Any] = {"quality": quality, "caps": caps, "fallback": fallback}
        names = {name: {f.name for f in fields(part)} for name, part in parts.items()}
        for key, value in overrides.items():
            owner = next((name for name, known in names.items() if key in known), None)
            if owner is None:
                raise ValueError(f"{key}: not a safety setting")
            parts[owner] = replace(parts[owner], **{key: value})
        return cls(**parts)
