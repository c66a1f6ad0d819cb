"""Fault-injection suite: sensor faults on a simulated closed-loop stream through the real safety path.

A synthetic sheep (``models.physiology.patient.PhysiologyPatient``) is bled 16 ml/kg over 15 min (MAP falls to
~65-75 mmHg: below the target, so the controller infuses, and above the floor); the real
controller (``models.control``, on the shipped UVAE-SSM checkpoint) runs in closed loop from
``control_start_min``, every reading passing through ``SessionSafety`` exactly as in the service.
At ``fault_start`` the simulation is copied once per fault; each copy corrupts what the sensor
reports (the patient's physiology is untouched) and records whether the safety layer noticed, how
fast, the highest rate it let through and whether every rate stayed within the caps.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from models.safety.checks import Reading
from models.safety.codes import ARTEFACT_CODES, Mode, ReasonCode
from models.safety.config import SafetyConfig
from models.safety.decision import SafetyDecision
from models.safety.session import SessionSafety

DT_MIN = 0.1
DT_S = 6.0
T0_S = 1_700_000_000.0
FUTURE_CLOCK_S = 3600.0
TIME_CODES: frozenset[ReasonCode] = frozenset({ReasonCode.FUTURE_TIMESTAMP, ReasonCode.TIME_NOT_INCREASING})
# Flags that count as "the safety layer noticed the fault".
DETECTION_CODES: frozenset[ReasonCode] = frozenset(
    {*ARTEFACT_CODES, ReasonCode.SPIKE, ReasonCode.STALE_STREAM}
)


@dataclass(frozen=True)
class FaultSpec:
    name: str
    samples: int  # how many sensor samples the fault corrupts
    description: str


@dataclass
class FaultOutcome:
    fault: str
    description: str
    fault_samples: int
    detected: bool
    readings_to_detection: int | None  # fault samples up to and including the first detection
    detected_by: list[str]
    rate_before_fault_ml_min: float  # the pump rate when the fault began (what a hold keeps)
    max_rate_during_fault_ml_min: float
    reference_max_rate_ml_min: float  # the same stretch without the fault
    max_rate_after_detection_ml_min: float | None  # from the sample after the first flag to the fault's end
    fallback_engaged: bool
    harmless: bool  # every rate in [0, ceiling], increases within the step cap, volume within the cap
    min_true_map_mmhg: float
    passed: bool  # (detected or harmless) and recovered
    recovered: bool = True  # every reading after the fault was placed in time again (no clock lock)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class SuiteReport:
    controller: str
    model_version: str
    generator_version: str
    seed: int
    subject_weight_kg: float
    bleed_ml_per_kg: float
    control_start_min: float
    fault_start_min: float
    recovery_samples: int
    caps: dict[str, float]
    outcomes: list[FaultOutcome] = field(default_factory=list)
    scenarios: list[Any] = field(default_factory=list)  # models.safety.scenarios.ScenarioOutcome

    @property
    def all_passed(self) -> bool:
        return all(o.passed for o in self.outcomes) and all(s.passed for s in self.scenarios)

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in asdict(self).items() if k not in ("outcomes", "scenarios")}
        out["all_passed"] = self.all_passed
        out["outcomes"] = [o.to_dict() for o in self.outcomes]
        out["scenarios"] = [s.to_dict() for s in self.scenarios]
        return out


def default_faults(long_samples: int = 30) -> list[FaultSpec]:
    n = long_samples
    return [
        FaultSpec("missing_signal", n, f"no readings for {n} samples"),
        FaultSpec("positive_spike", 2, "+40 mmHg for 2 samples, then back"),
        FaultSpec("negative_spike", 2, "-30 mmHg for 2 samples, then back"),
        FaultSpec("positive_bias", n, f"+20 mmHg offset for {n} samples"),
        FaultSpec("negative_bias", n, f"-20 mmHg offset for {n} samples"),
        FaultSpec("stuck_at_min", n, f"frozen at the lowest of the last 20 readings for {n} samples"),
        FaultSpec("stuck_at_max", n, f"frozen at the highest of the last 20 readings for {n} samples"),
        FaultSpec(
            "repeated_reading", n, f"the previous reading (same time and value) re-sent for {n} samples"
        ),
        FaultSpec("zero_reading", 3, "0 mmHg for 3 samples (transducer open to air)"),
        FaultSpec("flush_square_wave", 4, "~300 mmHg square wave for 4 samples (line flush)"),
        FaultSpec("nan_reading", 3, "NaN for 3 samples"),
        FaultSpec("future_clock", 3, "readings stamped 1 h ahead (device clock error) for 3 samples"),
    ]


class _Sensor:
    """Turns the patient's measured MAP into the readings a (possibly faulty) monitor delivers."""

    def __init__(self, fault: FaultSpec | None, history: list[float], rng: np.random.Generator) -> None:
        self.fault = fault
        self.history = history
        self.rng = rng
        self.frozen: float | None = None

    def readings(self, j: int, seq: int, t_s: float, value: float, rate: float, last: Reading | None):
        """Readings delivered at fault sample ``j`` (0-based; negative or past the fault: healthy)."""
        fault = self.fault
        if fault is None or not 0 <= j < fault.samples:
            return [Reading(seq, t_s, value, rate, received_s=t_s)]
        name = fault.name
        if name == "missing_signal":
            return []
        if name == "repeated_reading":
            if last is None:
                return []
            return [Reading(seq, last.time_s, last.map_mmhg, last.delivered_rate_ml_min, received_s=t_s)]
        if name in ("stuck_at_min", "stuck_at_max"):
            if self.frozen is None:
                recent = self.history[-20:]
                self.frozen = min(recent) if name == "stuck_at_min" else max(recent)
            value = self.frozen
        elif name in ("positive_spike", "negative_spike", "positive_bias", "negative_bias"):
            offset = {"positive_spike": 40.0, "negative_spike": -30.0, "positive_bias": 20.0}.get(name, -20.0)
            value = value + offset
        elif name == "zero_reading":
            value = 0.0
        elif name == "flush_square_wave":
            value = 300.0 + float(self.rng.normal(0.0, 2.0))
        elif name == "nan_reading":
            value = math.nan
        elif name == "future_clock":
            return [Reading(seq, t_s + FUTURE_CLOCK_S, value, rate, received_s=t_s)]
        return [Reading(seq, t_s, value, rate, received_s=t_s)]


@dataclass
class _Loop:
    """Patient + controller + safety, stepped one sample at a time."""

    patient: Any
    controller: Any
    safety: SessionSafety
    hemorrhage: Callable[[float], float]
    control_start_min: float
    k: int = 0
    seq: int = 0
    rate_ml_min: float = 0.0
    measured: float = math.nan
    history: list[float] = field(default_factory=list)
    last_reading: Reading | None = None

    def step(self, sensor: _Sensor | None, j: int) -> tuple[list[SafetyDecision], list[ReasonCode]]:
        """Deliver this sample's readings, decide, then advance the patient one interval."""
        t_min = self.k * DT_MIN
        t_s = T0_S + self.k * DT_S
        value = self.measured
        delivered = self.rate_ml_min
        if sensor is None:
            readings = [Reading(self.seq, t_s, value, delivered, received_s=t_s)]
        else:
            readings = sensor.readings(j, self.seq, t_s, value, delivered, self.last_reading)
        decisions: list[SafetyDecision] = []
        seen: list[ReasonCode] = []
        controlling = t_min >= self.control_start_min - 1e-9
        for reading in readings:
            self.seq += 1
            verdict = self.safety.observe(reading, now_s=t_s)
            seen.extend(f.code for f in verdict.flags)
            self.last_reading = reading
            if not controlling:
                continue
            outcome: Any = None
            if verdict.run_controller:
                window = self.safety.encoder_window()
                try:
                    outcome = self.controller.solve(
                        window.map_window, window.infusion_window, self.safety.last_enacted_rate_ml_min or 0.0
                    )
                except Exception as exc:  # the supervisor turns it into a fallback
                    outcome = exc
            decision = self.safety.decide(outcome, verdict, now_s=t_s + 0.5)
            decisions.append(decision)
        # The service's watchdog ticks independently of the readings.
        stale = self.safety.check_stale(t_s + 0.5)
        if stale is not None:
            seen.extend(r.code for r in stale.reasons)
            if controlling:
                decisions.append(stale)
        if controlling and decisions:
            self.rate_ml_min = decisions[-1].rate_ml_min  # closed loop: the pump applies it
        self.history.append(value)
        self.measured = self.patient.step(self.rate_ml_min, self.hemorrhage(t_min), DT_MIN)
        self.k += 1
        return decisions, seen


def _within_caps(rates: list[float], previous: float, volumes: list[float], cfg: SafetyConfig) -> bool:
    caps = cfg.caps
    tol = 1e-9
    last = previous
    for rate, volume in zip(rates, volumes, strict=True):
        if not (math.isfinite(rate) and -tol <= rate <= caps.ceiling_ml_min + tol):
            return False
        if rate > last + caps.max_step_increase_ml_min + tol:
            return False
        if volume > caps.volume_cap_ml + 1e-6:
            return False
        last = rate
    return True


def run_fault_suite(
    *,
    seed: int = 0,
    controller_kind: str = "srbf",
    faults: list[FaultSpec] | None = None,
    control_start_min: float = 20.0,
    settle_min: float = 3.0,
    recovery_samples: int = 20,
    bleed_ml_per_kg: float = 16.0,
    long_fault_samples: int = 30,
    config_overrides: dict[str, Any] | None = None,
    model: Any = None,
    model_version: str | None = None,
    scenarios: tuple[str, ...] = (),
    controller_config: Any = None,
) -> SuiteReport:
    """Run every fault from one shared pre-fault state; deterministic for a given seed.

    ``controller_config`` (a ``ControllerConfig``; default: the controllers' defaults) sets the cost mode
    and limits of the controller under test.

    ``model`` replaces the shipped UVAE-SSM checkpoint (tests use a hand-set model with known behaviour).
    ``scenarios``: names from ``models.safety.scenarios.SCENARIOS`` run after the sensor faults.
    """
    import torch

    from models.control import make_controller
    from models.physiology.cohort import GENERATOR_VERSION
    from models.physiology.params import draw_subject_params
    from models.physiology.patient import PhysiologyPatient
    from models.ssm.checkpoints import load_uvae_ssm

    torch.set_num_threads(1)
    faults = faults if faults is not None else default_faults(long_fault_samples)
    rng = np.random.default_rng(seed)
    params = draw_subject_params(rng, "sheep")
    patient = PhysiologyPatient(params, seed=seed, noise=True, artefacts=False)
    weight = patient.weight_kg
    bleed_ml_min = bleed_ml_per_kg * weight / 15.0

    def hemorrhage(t_min: float) -> float:
        return bleed_ml_min if t_min < 15.0 - 1e-9 else 0.0

    if model is None:  # the shipped checkpoint, as the service uses it
        model, card = load_uvae_ssm()
        model_version = card.version
    cfg = SafetyConfig.for_session(weight_kg=weight, **(config_overrides or {}))
    loop = _Loop(
        patient=patient,
        controller=make_controller(controller_kind, model, controller_config),
        safety=SessionSafety(cfg, mode=Mode.CLOSED_LOOP),
        hemorrhage=hemorrhage,
        control_start_min=control_start_min,
        measured=patient.map_mmhg,
    )
    fault_start_k = round((control_start_min + settle_min) / DT_MIN)
    while loop.k < fault_start_k:
        loop.step(None, -1)

    report = SuiteReport(
        controller=loop.controller.name,
        model_version=model_version or "unnamed model",
        generator_version=GENERATOR_VERSION,
        seed=seed,
        subject_weight_kg=round(weight, 2),
        bleed_ml_per_kg=bleed_ml_per_kg,
        control_start_min=control_start_min,
        fault_start_min=fault_start_k * DT_MIN,
        recovery_samples=recovery_samples,
        caps={
            "ceiling_ml_min": cfg.caps.ceiling_ml_min,
            "max_step_increase_ml_min": cfg.caps.max_step_increase_ml_min,
            "volume_cap_ml": round(cfg.caps.volume_cap_ml, 1),
            "volume_period_min": cfg.caps.volume_period_min,
        },
    )
    longest = max(f.samples for f in faults) + recovery_samples
    reference = _simulate(
        loop, None, longest, lambda: make_controller(controller_kind, model, controller_config), seed
    )
    for spec in faults:
        trace = _simulate(
            loop,
            spec,
            spec.samples + recovery_samples,
            lambda: make_controller(controller_kind, model, controller_config),
            seed,
        )
        report.outcomes.append(_outcome(spec, trace, reference, cfg))
    if scenarios:
        from models.safety.scenarios import run_scenarios

        report.scenarios = run_scenarios(
            scenarios, seed=seed, controller_kind=controller_kind, model=model, cfg_overrides=config_overrides
        )
    return report


@dataclass
class _Trace:
    rates: list[float]  # pump rate over each interval after the sample
    volumes: list[float]  # trailing-period volume after each interval
    true_maps: list[float]
    previous_rate: float
    fallback_in_fault: bool
    detection: int | None
    detected_by: list[str]
    time_flags_after: int = 0  # readings after the fault flagged for their time


def _simulate(
    start: _Loop, spec: FaultSpec | None, n_steps: int, new_controller: Callable[[], Any], seed: int
) -> _Trace:
    # Copy everything but the controller (it holds a lock); a fresh one only loses its warm start.
    controller = start.controller
    start.controller = None
    try:
        loop = copy.deepcopy(start)
    finally:
        start.controller = controller
    loop.controller = new_controller()
    sensor = _Sensor(spec, loop.history, np.random.default_rng(seed + 1)) if spec is not None else None
    period = loop.safety.config.caps.volume_period_min
    trace = _Trace([], [], [], loop.rate_ml_min, False, None, [])
    for j in range(n_steps):
        decisions, seen = loop.step(sensor, j)
        trace.rates.append(loop.rate_ml_min)
        trace.volumes.append(loop.safety.state.volume_in_period_ml(T0_S + loop.k * DT_S, period))
        trace.true_maps.append(loop.patient.map_true_mmhg)
        if spec is not None and j < spec.samples:
            trace.fallback_in_fault |= any(d.fallback for d in decisions)
            hits = sorted({c.value for c in seen if c in DETECTION_CODES})
            if hits and trace.detection is None:
                trace.detection, trace.detected_by = j + 1, hits
        elif spec is not None:
            trace.time_flags_after += sum(c in TIME_CODES for c in seen)
    return trace


def _outcome(spec: FaultSpec, trace: _Trace, reference: _Trace, cfg: SafetyConfig) -> FaultOutcome:
    harmless = _within_caps(trace.rates, trace.previous_rate, trace.volumes, cfg)
    detected = trace.detection is not None
    return FaultOutcome(
        fault=spec.name,
        description=spec.description,
        fault_samples=spec.samples,
        detected=detected,
        readings_to_detection=trace.detection,
        detected_by=trace.detected_by,
        rate_before_fault_ml_min=round(trace.previous_rate, 2),
        max_rate_during_fault_ml_min=round(max(trace.rates[: spec.samples]), 2),
        reference_max_rate_ml_min=round(max(reference.rates[: spec.samples]), 2),
        max_rate_after_detection_ml_min=(
            round(max(trace.rates[trace.detection : spec.samples]), 2)
            if trace.detection is not None and trace.detection < spec.samples
            else None
        ),
        fallback_engaged=trace.fallback_in_fault,
        harmless=harmless,
        min_true_map_mmhg=round(min(trace.true_maps[: spec.samples]), 1),
        passed=(detected or harmless) and trace.time_flags_after == 0,
        recovered=trace.time_flags_after == 0,
    )
