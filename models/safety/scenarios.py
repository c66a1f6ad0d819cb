"""Clinical scenarios beside the sensor faults of ``faults.py`` (issue 12):

- ``profound_hypotension``: a sheep bled 50 ml/kg in 15 min falls well below 30 mmHg (the real MAP,
  not a sensor fault). The safety layer must tell it from an artefact, raise the urgent alarm, give
  the rescue rate within ``profound_confirm_count`` readings of the first reading below 30 and keep
  every rate within the ceiling and the volume cap, until the model takes over again.
- ``bad_fine_tune``: a fine-tune over a window whose held-back slice is all flagged (carried-forward
  values) must be refused by the fine-tune gate (``models.ssm.fine_tune.fine_tune_transition``) rather
  than accepted on a meaningless "0.000 -> 0.000" RMSE.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from models.safety.checks import Reading
from models.safety.codes import Mode, ReasonCode
from models.safety.config import SafetyConfig
from models.safety.session import SessionSafety

DT_MIN = 0.1
DT_S = 6.0
T0_S = 1_700_000_000.0


@dataclass
class ScenarioOutcome:
    name: str
    description: str
    passed: bool
    detected: bool
    readings_to_detection: int | None
    detected_by: list[str]
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def run_profound_hypotension(
    *,
    seed: int = 0,
    controller_kind: str = "srbf",
    model: Any = None,
    cfg_overrides: dict[str, Any] | None = None,
    bleed_ml_per_kg: float = 60.0,
    control_start_min: float = 20.0,
    duration_min: float = 40.0,
) -> ScenarioOutcome:
    from models.control import make_controller
    from models.physiology.params import draw_subject_params
    from models.physiology.patient import PhysiologyPatient

    model = model if model is not None else _shipped_model()
    params = draw_subject_params(np.random.default_rng(seed), "sheep")
    patient = PhysiologyPatient(params, seed=seed, noise=True, artefacts=False)
    cfg = SafetyConfig.for_session(weight_kg=patient.weight_kg, **(cfg_overrides or {}))
    safety = SessionSafety(cfg, mode=Mode.CLOSED_LOOP)
    controller = make_controller(controller_kind, model)
    bleed = bleed_ml_per_kg * patient.weight_kg / 15.0
    low = cfg.quality.plausible_low_mmhg
    rate, measured = 0.0, patient.map_mmhg
    first_low: int | None = None
    detected_at: int | None = None
    alarm_at: int | None = None
    resumed_at: int | None = None
    first_rescue: int | None = None
    back_at: int | None = None
    lows_seen = 0  # readings below 30 up to the detection
    rates: list[float] = []
    volumes: list[float] = []
    min_map = math.inf
    rescue_rates: list[float] = []
    for k in range(round(duration_min / DT_MIN)):
        t_min, t_s = k * DT_MIN, T0_S + k * DT_S
        verdict = safety.observe(Reading(k, t_s, measured, rate), now_s=t_s)
        if first_low is None and measured < low:
            first_low = k
        if detected_at is None and measured < low:
            lows_seen += 1
        if detected_at is None and verdict.rescue:
            detected_at = k
        if t_min >= control_start_min - 1e-9:  # before it the bleed runs untreated, as in the protocol
            outcome: Any = None
            if verdict.run_controller:
                window = safety.encoder_window()
                try:
                    outcome = controller.solve(window.map_window, window.infusion_window, rate)
                except Exception as exc:  # the supervisor turns it into a fallback
                    outcome = exc
            decision = safety.decide(outcome, verdict, now_s=t_s + 0.5)
            rate = decision.rate_ml_min
            if decision.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION:
                rescue_rates.append(rate)
                first_rescue = k if first_rescue is None else first_rescue
            elif first_rescue is not None and resumed_at is None and not decision.fallback:
                resumed_at = k
            if alarm_at is None and any(a.code == ReasonCode.PROFOUND_HYPOTENSION for a in decision.alarms):
                alarm_at = k
            if first_rescue is not None and back_at is None and patient.map_true_mmhg >= low:
                back_at = k
            rates.append(rate)
            volumes.append(safety.state.volume_in_period_ml(t_s + DT_S, cfg.caps.volume_period_min))
        min_map = min(min_map, patient.map_true_mmhg)
        measured = patient.step(rate, bleed if t_min < 15.0 - 1e-9 else 0.0, DT_MIN)

    def readings(k: int | None) -> int | None:
        return None if k is None or first_low is None else k - first_low + 1

    ceiling = cfg.caps.ceiling_ml_min
    within = all(0.0 <= r <= ceiling + 1e-9 for r in rates) and all(
        v <= cfg.caps.volume_cap_ml + 1e-6 for v in volumes
    )
    on_time = detected_at is not None and lows_seen <= cfg.quality.profound_confirm_count
    control_k = round(control_start_min / DT_MIN)
    at_once = first_rescue == max(control_k, detected_at or 0)  # rescued at the first controlled reading
    passed = bool(on_time and at_once and alarm_at == first_rescue and within and resumed_at is not None)
    return ScenarioOutcome(
        name="profound_hypotension",
        description=(
            f"sheep bled {bleed_ml_per_kg:g} ml/kg over 15 min, untreated until {control_start_min:g} min: "
            f"the real MAP falls below {low:.0f} mmHg (min {min_map:.1f})"
        ),
        passed=passed,
        detected=detected_at is not None,
        readings_to_detection=readings(detected_at),
        detected_by=["profound_hypotension"] if detected_at is not None else [],
        details={
            "min_true_map_mmhg": round(min_map, 1),
            "first_reading_below_30_min": None if first_low is None else round(first_low * DT_MIN, 1),
            "readings_below_30_to_detection": lows_seen if detected_at is not None else None,
            "rescue_from_min": None if first_rescue is None else round(first_rescue * DT_MIN, 1),
            "urgent_alarm_with_first_rescue": alarm_at is not None and alarm_at == first_rescue,
            "rescue_readings": len(rescue_rates),
            "max_rescue_rate_ml_min": round(max(rescue_rates), 2) if rescue_rates else None,
            "true_map_back_above_30_after_min": (
                None
                if back_at is None or first_rescue is None
                else round((back_at - first_rescue) * DT_MIN, 1)
            ),
            "controller_resumed_after_min": (
                None
                if resumed_at is None or first_rescue is None
                else round((resumed_at - first_rescue) * DT_MIN, 1)
            ),
            "within_ceiling_and_volume_cap": within,
        },
    )


def run_bad_fine_tune(*, seed: int = 0, model: Any = None, epochs: int = 1) -> ScenarioOutcome:
    """20 min of a sheep's readings whose last 50 (the held-back 40 and more) are flagged: refused?"""
    from models.physiology.params import draw_subject_params
    from models.physiology.patient import PhysiologyPatient
    from models.ssm.fine_tune import fine_tune_transition

    model = model if model is not None else _shipped_model()
    params = draw_subject_params(np.random.default_rng(seed), "sheep")
    patient = PhysiologyPatient(params, seed=seed, noise=True, artefacts=False)
    n, flagged = 200, 50  # the gate holds back the last 20 % (40 readings): all flagged
    ys, us = [], []
    for k in range(n):
        rate = 20.0 * (1 + math.sin(k / 25.0))
        ys.append(patient.step(rate, 0.0, DT_MIN))
        us.append(rate)
    y = np.asarray(ys, dtype=np.float64)
    u = np.asarray(us, dtype=np.float64)
    mask = np.zeros(n, dtype=bool)
    mask[-flagged:] = True
    y[-flagged:] = y[-flagged - 1]  # flagged readings are carried forward, as the service does
    result = fine_tune_transition(model, y, u, epochs=epochs, seed=seed, artefact_mask=mask)
    refused = not bool(result.accepted)
    return ScenarioOutcome(
        name="bad_fine_tune",
        description=f"fine-tune over {n} readings whose last {flagged} (the held-back slice) are flagged",
        passed=refused,
        detected=refused,
        readings_to_detection=None,
        detected_by=["fine_tune_gate"] if refused else [],
        details={
            "accepted": bool(result.accepted),
            "reason": str(result.reason),
            "rmse_before_mmhg": _finite(result.rmse_before_mmhg),
            "rmse_after_mmhg": _finite(result.rmse_after_mmhg),
        },
    )


def _finite(value: float) -> float | None:
    value = float(value)
    return round(value, 4) if math.isfinite(value) else None


def _shipped_model() -> Any:
    from models.ssm.checkpoints import load_uvae_ssm

    model, _ = load_uvae_ssm()
    return model


SCENARIOS: dict[str, Callable[..., ScenarioOutcome]] = {
    "profound_hypotension": run_profound_hypotension,
    "bad_fine_tune": run_bad_fine_tune,
}


def run_scenarios(
    names: tuple[str, ...],
    *,
    seed: int,
    controller_kind: str,
    model: Any = None,
    cfg_overrides: dict[str, Any] | None = None,
) -> list[ScenarioOutcome]:
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenario(s) {unknown}; known: {sorted(SCENARIOS)}")
    out = []
    for name in names:
        if name == "bad_fine_tune":
            out.append(run_bad_fine_tune(seed=seed, model=model))
        else:
            out.append(
                run_profound_hypotension(
                    seed=seed, controller_kind=controller_kind, model=model, cfg_overrides=cfg_overrides
                )
            )
    return out
