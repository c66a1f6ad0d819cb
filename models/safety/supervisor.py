"""The supervisor: controller outcome + signal verdict + caps + session state -> the final decision.

Whatever it is given (NaN everywhere, an exception, no result at all), the decision's rate is finite
and in [0, u_max]. The controller's output is only ever lowered by caps or replaced by a fallback.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from models.safety.alarms import AlarmSpec
from models.safety.caps import apply_caps, effective_ceiling_ml_min
from models.safety.checks import EncoderWindow, QualityVerdict, valid_until
from models.safety.codes import (
    ARTEFACT_CODES,
    EPISODE_ALARM_TYPES,
    SOLVER_FAILURE_CODES,
    AlarmType,
    Level,
    Mode,
    Reason,
    ReasonCode,
)
from models.safety.config import SafetyConfig
from models.safety.decision import ControlResultLike, SafetyDecision, SessionSafetyState
from models.safety.fallback import fallback_base, rescue_rate, rescue_reason


def _finite_or(value: float, default: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return default
    return value if math.isfinite(value) else default


def _recommend(rate_ml_min: float, cfg: SafetyConfig, state: SessionSafetyState) -> float:
    """The decision's rate: finite, in [0, u_max], remembered as the last recommendation."""
    rate = min(max(_finite_or(rate_ml_min, 0.0), 0.0), cfg.caps.u_max_ml_min)
    state.last_recommended_rate_ml_min = rate
    return rate


def _all_finite(values: Any) -> bool:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return bool(np.all(np.isfinite(array)))


def _judge_result(result: Any, cfg: SafetyConfig) -> tuple[Reason | None, float | None]:
    """(fallback reason or None, the controller's finite first move or None)."""
    rate = getattr(result, "rate_ml_min", math.nan)
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        rate = math.nan
    status = str(getattr(result, "solver_status", "missing"))
    if not math.isfinite(rate):
        return Reason(ReasonCode.NON_FINITE_OUTPUT, Level.WARNING, f"controller rate is {rate!r}"), None
    for name in ("mean_mmhg", "lower_mmhg"):
        values = getattr(result, name, None)
        if values is not None and not _all_finite(values):
            return (
                Reason(ReasonCode.NON_FINITE_OUTPUT, Level.WARNING, f"model prediction {name} is not finite"),
                rate,
            )
    if status not in cfg.fallback.accepted_statuses:
        message = str(getattr(result, "solver_message", ""))[:200]
        return (
            Reason(
                ReasonCode.SOLVER_STATUS, Level.WARNING, f"solver status {status!r}: {message}".rstrip(": ")
            ),
            rate,
        )
    return None, rate


def _predicted_breach(result: Any, rate: float, ceiling: float, cfg: SafetyConfig) -> Reason | None:
    lower = getattr(result, "lower_mmhg", None)
    if lower is None or not _all_finite(lower) or np.size(lower) == 0:
        return None
    lowest = float(np.min(np.asarray(lower, dtype=np.float64)))
    floor = cfg.fallback.floor_mmhg
    if lowest < floor and rate >= ceiling - cfg.fallback.breach_rate_tolerance_ml_min:
        return Reason(
            ReasonCode.PREDICTED_FLOOR_BREACH,
            Level.URGENT,
            f"predicted lower bound {lowest:.1f} mmHg below the {floor:.0f} mmHg floor even at the "
            f"maximum allowed rate {ceiling:.1f} ml/min",
        )
    return None


def _alarm_for(
    reason: Reason, alarm_type: AlarmType, level: Level, now_s: float, seq: int | None
) -> AlarmSpec:
    return AlarmSpec(alarm_type, level, reason.code, reason.detail, now_s, seq)


def _edge_trigger(
    state: SessionSafetyState,
    conditions: Sequence[AlarmSpec],
    *,
    now_s: float,
    clear_after_s: float,
    keep: set[str] | None = None,
) -> tuple[tuple[AlarmSpec, ...], tuple[str, ...]]:
    """New alarms are conditions not already active; active keys without a condition are cleared.

    A patient alarm (EPISODE_ALARM_TYPES) stays open until its condition has been absent for
    ``clear_after_s``: one episode while MAP hovers at the floor, a new one after a real recovery.
    """
    current = {a.key for a in conditions}
    for key in current:
        state.alarm_last_seen_s[key] = now_s
    new = tuple(a for a in conditions if a.key not in state.active_alarm_keys)
    kept = set(keep or set())
    episode_types = {t.value for t in EPISODE_ALARM_TYPES}
    for key in state.active_alarm_keys - current:
        seen = state.alarm_last_seen_s.get(key, -math.inf)
        if key.split(":", 1)[0] in episode_types and now_s - seen < clear_after_s:
            kept.add(key)
    cleared = tuple(sorted(k for k in state.active_alarm_keys if k not in current and k not in kept))
    state.active_alarm_keys = current | (state.active_alarm_keys & kept)
    for key in cleared:
        state.alarm_last_seen_s.pop(key, None)
    return new, cleared


def _stale_level(mode: Mode) -> Level:
    # Unsupervised in closed loop: the pump keeps running on data nobody is checking.
    return Level.URGENT if mode == Mode.CLOSED_LOOP else Level.WARNING


def _stale_reason(silent_s: float, cfg: SafetyConfig, mode: Mode) -> Reason:
    return Reason(
        ReasonCode.STALE_STREAM,
        _stale_level(mode),
        f"no reading for {silent_s:.0f} s (limit {cfg.quality.stale_after_intervals:g} sample intervals"
        f" = {cfg.quality.stale_after_s:.0f} s)",
    )


def supervise(
    outcome: ControlResultLike | BaseException | None,
    verdict: QualityVerdict,
    cfg: SafetyConfig,
    state: SessionSafetyState,
    *,
    now_s: float,
    window: EncoderWindow | None = None,
    earlier: Sequence[QualityVerdict] = (),
) -> SafetyDecision:
    """The final decision for one reading. Mutates the state's alarm episodes, last recommended rate
    and latest MAP only.

    ``earlier``: verdicts of readings that arrived in the same batch before ``verdict`` (no decision of
    their own); an artefact among them still raises the artefact alarm.
    """
    issued = now_s if math.isfinite(now_s) else _finite_or(verdict.anchor_s, 0.0)
    reasons: list[Reason] = list(verdict.flags)
    conditions: list[AlarmSpec] = []
    fallback: Reason | None = None
    suggested: float | None = None
    controller: str | None = None
    status: str | None = None
    seq = verdict.seq

    physiological = verdict.map_mmhg if verdict.usable else verdict.latest_map_mmhg
    if physiological is not None and math.isfinite(physiological):
        state.latest_map_mmhg = physiological
    floor = cfg.fallback.floor_mmhg
    rescue = verdict.rescue and state.latest_map_mmhg is not None and state.latest_map_mmhg < floor
    # In an open profound-hypotension episode the low readings are physiology, not artefacts.
    artefact_codes = [c for c in ARTEFACT_CODES if not (verdict.rescue and c == ReasonCode.IMPLAUSIBLE_LOW)]
    for source in (verdict, *reversed(earlier)):  # the newest reading's own flag names the alarm first
        artefact = next((c for c in artefact_codes if source.has(c)), None)
        if artefact is not None:
            flag = next(f for f in source.flags if f.code == artefact)
            conditions.append(_alarm_for(flag, AlarmType.ARTEFACT, Level.WARNING, issued, source.seq))
            break

    until = _finite_or(verdict.valid_until_s, issued)
    expired = not (math.isfinite(now_s) and issued < until)
    if expired:
        # Issued after the data it rests on expired (late solve, replayed batch): never fresh, never acted on.
        stale = _stale_reason(issued - _finite_or(verdict.anchor_s, issued), cfg, state.mode)
        fallback = stale
        conditions.append(_alarm_for(stale, AlarmType.STALE_DATA, stale.level, issued, seq))
    elif rescue:
        fallback = rescue_reason(cfg, state.latest_map_mmhg)
    elif not verdict.usable:
        fallback = Reason(
            ReasonCode.FLAGGED_INPUT, Level.WARNING, "newest reading flagged: not fed to the model"
        )
    elif outcome is None:
        if window is not None and window.reason is not None:
            fallback = window.reason
        else:
            fallback = Reason(ReasonCode.NO_CONTROLLER_RESULT, Level.WARNING, "the controller was not run")
    elif isinstance(outcome, BaseException):
        if isinstance(outcome, TimeoutError):
            fallback = Reason(
                ReasonCode.SOLVER_TIMEOUT, Level.WARNING, f"solver timed out: {outcome}".rstrip(": ")
            )
        else:
            fallback = Reason(
                ReasonCode.SOLVER_EXCEPTION,
                Level.WARNING,
                f"solver failed: {type(outcome).__name__}: {outcome}"[:300],
            )
    else:
        controller = str(getattr(outcome, "controller", "")) or None
        status = str(getattr(outcome, "solver_status", "")) or None
        fallback, suggested = _judge_result(outcome, cfg)

    if verdict.rescue or verdict.has(ReasonCode.PROFOUND_HYPOTENSION):
        profound = next(
            (f for f in verdict.flags if f.code == ReasonCode.PROFOUND_HYPOTENSION),
            Reason(
                ReasonCode.PROFOUND_HYPOTENSION,
                Level.URGENT,
                "profound hypotension episode still open: MAP back above 30 mmHg, window refilling",
            ),
        )
        conditions.append(_alarm_for(profound, AlarmType.PROFOUND_HYPOTENSION, Level.URGENT, issued, seq))

    if fallback is not None and fallback.code in SOLVER_FAILURE_CODES:
        conditions.append(_alarm_for(fallback, AlarmType.SOLVER_FALLBACK, Level.WARNING, issued, seq))

    volume = state.volume_in_period_ml(issued, cfg.caps.volume_period_min)
    if fallback is None and suggested is not None:
        ceiling = effective_ceiling_ml_min(cfg.caps, volume)
        breach = _predicted_breach(outcome, suggested, ceiling, cfg)
        if breach is not None:
            reasons.append(breach)
            conditions.append(_alarm_for(breach, AlarmType.PREDICTED_FLOOR_BREACH, Level.URGENT, issued, seq))
        capped = apply_caps(
            suggested,
            cfg.caps,
            last_enacted_ml_min=state.last_enacted_rate_ml_min,
            volume_in_period_ml=volume,
        )
    elif fallback is not None and fallback.code == ReasonCode.RESCUE_PROFOUND_HYPOTENSION:
        reasons.append(fallback)
        # An emergency, not a model move: u_max, the session max and the volume cap apply, the
        # per-step increase limit does not (in advisory mode it would pin the rescue at +25 ml/min).
        capped = apply_caps(
            rescue_rate(cfg, volume),
            cfg.caps,
            last_enacted_ml_min=state.last_enacted_rate_ml_min,
            volume_in_period_ml=volume,
            limit_step=False,
        )
    else:
        assert fallback is not None
        # A detected stuck run: the low MAP is the suspect data itself, so the go-back rule wins.
        known_map = state.latest_map_mmhg if verdict.suspect_since_s is None else None
        base, how = fallback_base(cfg, state, verdict.suspect_since_s, known_map)
        reasons.append(Reason(fallback.code, fallback.level, f"fallback: {fallback.detail}; {how}"))
        capped = apply_caps(
            base,
            cfg.caps,
            last_enacted_ml_min=state.last_enacted_rate_ml_min,
            volume_in_period_ml=volume,
            limit_step=False,
        )

    if verdict.usable and math.isfinite(verdict.map_mmhg) and verdict.map_mmhg < floor:
        below = Reason(
            ReasonCode.MEASURED_BELOW_FLOOR,
            Level.URGENT,
            f"measured MAP {verdict.map_mmhg:.1f} mmHg below the {floor:.0f} mmHg floor",
        )
        reasons.append(below)
        conditions.append(_alarm_for(below, AlarmType.MEASURED_BELOW_FLOOR, Level.URGENT, issued, seq))

    reasons.extend(Reason(b.code, Level.INFO, b.detail) for b in capped.bindings)
    alarms, cleared = _edge_trigger(
        state, conditions, now_s=issued, clear_after_s=cfg.fallback.alarm_clear_after_s
    )
    rate = _recommend(capped.rate_ml_min, cfg, state)
    return SafetyDecision(
        rate_ml_min=rate,
        suggested_rate_ml_min=suggested,
        fallback=fallback is not None,
        fallback_reason=fallback.code if fallback is not None else None,
        reasons=tuple(reasons),
        caps_bound=capped.bindings,
        alarms=alarms,
        cleared_alarm_keys=cleared,
        issued_s=issued,
        valid_until_s=until,
        fresh=not expired,
        mode=state.mode,
        based_on_seq=seq,
        controller=controller,
        solver_status=status,
    )


def stale_decision(
    cfg: SafetyConfig,
    state: SessionSafetyState,
    *,
    now_s: float,
    last_time_s: float | None,
    based_on_seq: int | None,
) -> SafetyDecision:
    """The watchdog's decision when no reading came for 2 sample intervals: hold, alarm, never fresh."""
    issued = _finite_or(now_s, 0.0)
    anchor = (
        last_time_s
        if last_time_s is not None and math.isfinite(last_time_s)
        else issued - cfg.quality.stale_after_s
    )
    until = min(valid_until(anchor, cfg.quality), issued)
    stale = _stale_reason(issued - anchor, cfg, state.mode)
    base, how = fallback_base(cfg, state, map_mmhg=state.latest_map_mmhg)
    capped = apply_caps(
        base,
        cfg.caps,
        last_enacted_ml_min=state.last_enacted_rate_ml_min,
        volume_in_period_ml=state.volume_in_period_ml(issued, cfg.caps.volume_period_min),
        limit_step=False,
    )
    reasons = [Reason(stale.code, stale.level, f"fallback: {stale.detail}; {how}")]
    reasons.extend(Reason(b.code, Level.INFO, b.detail) for b in capped.bindings)
    alarm = _alarm_for(stale, AlarmType.STALE_DATA, stale.level, issued, based_on_seq)
    # Other open conditions stay open: nothing new is known about them while the stream is silent.
    alarms, cleared = _edge_trigger(
        state,
        [alarm],
        now_s=issued,
        clear_after_s=cfg.fallback.alarm_clear_after_s,
        keep=set(state.active_alarm_keys),
    )
    rate = _recommend(capped.rate_ml_min, cfg, state)
    return SafetyDecision(
        rate_ml_min=rate,
        suggested_rate_ml_min=None,
        fallback=True,
        fallback_reason=ReasonCode.STALE_STREAM,
        reasons=tuple(reasons),
        caps_bound=capped.bindings,
        alarms=alarms,
        cleared_alarm_keys=cleared,
        issued_s=issued,
        valid_until_s=until,
        fresh=False,
        mode=state.mode,
        based_on_seq=based_on_seq,
    )


__all__ = ["stale_decision", "supervise"]
