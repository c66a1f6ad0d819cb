"""The fallback rates: what the supervisor infuses when it cannot use the controller's move.

``fallback_base``: hold the last enacted rate or use the configured safe rate (and below the floor never
cut the fluid); ``rescue_rate`` / ``rescue_reason``: profound hypotension outside the model's range.
"""

from __future__ import annotations

import math

from models.safety.caps import effective_ceiling_ml_min
from models.safety.codes import FallbackPolicy, Level, Reason, ReasonCode
from models.safety.config import SafetyConfig
from models.safety.decision import SessionSafetyState


def fallback_base(
    cfg: SafetyConfig,
    state: SessionSafetyState,
    suspect_since_s: float | None = None,
    map_mmhg: float | None = None,
) -> tuple[float, str]:
    base, how = _policy_base(cfg, state, suspect_since_s)
    floor = cfg.fallback.floor_mmhg
    if map_mmhg is None or not math.isfinite(map_mmhg) or map_mmhg >= floor:
        return base, how
    # Below the floor a fallback never cuts the fluid: at least what was last recommended or enacted.
    candidates = [
        (rate, what)
        for rate, what in (
            (state.last_recommended_rate_ml_min, "recommended"),
            (state.last_enacted_rate_ml_min, "enacted"),
        )
        if rate is not None and math.isfinite(rate) and rate > base
    ]
    if not candidates:
        return base, how
    rate, what = max(candidates)
    return (
        rate,
        f"MAP {map_mmhg:.1f} mmHg is below the {floor:.0f} mmHg floor: holding the last {what} rate "
        f"{rate:.1f} ml/min (a fallback below the floor never reduces the rate)",
    )


def _policy_base(
    cfg: SafetyConfig, state: SessionSafetyState, suspect_since_s: float | None = None
) -> tuple[float, str]:
    last = state.last_enacted_rate_ml_min
    if cfg.fallback.policy == FallbackPolicy.HOLD_LAST and last is not None and math.isfinite(last):
        last = max(0.0, last)
        if suspect_since_s is not None and math.isfinite(suspect_since_s):
            # The stuck readings before the detection already steered the rate: go back to the rate
            # in force before they began if that is lower (never higher).
            before = state.rate_in_force_at(suspect_since_s)
            if before is not None and before < last:
                return (
                    before,
                    f"back to {before:.1f} ml/min, the rate in force before the stuck readings began",
                )
        return last, f"holding the last enacted rate {last:.1f} ml/min"
    return (
        cfg.fallback.safe_rate_ml_min,
        f"using the configured safe rate {cfg.fallback.safe_rate_ml_min:.1f} ml/min",
    )


def rescue_rate(cfg: SafetyConfig, volume_ml: float) -> float:
    configured = cfg.fallback.rescue_rate_ml_min
    return configured if configured is not None else effective_ceiling_ml_min(cfg.caps, volume_ml)


def rescue_reason(cfg: SafetyConfig, map_mmhg: float | None) -> Reason:
    shown = f"{map_mmhg:.1f}" if map_mmhg is not None and math.isfinite(map_mmhg) else "?"
    rate = cfg.fallback.rescue_rate_ml_min
    what = f"rescue rate {rate:.1f} ml/min" if rate is not None else "rescue rate = the maximum allowed"
    return Reason(
        ReasonCode.RESCUE_PROFOUND_HYPOTENSION,
        Level.URGENT,
        f"rescue: profound hypotension (MAP {shown} mmHg, below the {cfg.fallback.floor_mmhg:.0f} mmHg "
        f"floor and outside the model's range); {what} until MAP is back in range and the encoder "
        "window refills",
    )
