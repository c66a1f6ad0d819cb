"""One patient's in-process state: its own UVAE-SSM copy, controller, safety supervisor and lock.

One lock per concern: ``lock`` orders ingest, settings changes and the model swap (held for the whole
ingest of a batch). The controller guards itself (each controller's methods hold its own lock,
docs/CONTRACTS.md): a solve abandoned after its timeout keeps that lock until it finishes, so no later
solve or weight update runs on the same warm start concurrently, and a rebuilt controller is a new object.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field, fields
from datetime import datetime
from typing import Any

import numpy as np
from pydantic import ConfigDict

from app.schemas.sessions import SessionSettings
from models.control import Controller, ControllerConfig, ControlResult, make_controller
from models.safety import Mode, SafetyConfig, SessionSafety
from models.ssm.uvae_ssm import UVAESSM

DISTURBANCE_HISTORY = 1200  # solves: the longest fine-tune window at one reading per 6 s (2 h)


class PatientSettings(SessionSettings):
    """The session's settings as the runtime runs them (rebuilt from the row on every change): the
    fields of ``SessionSettings``, typed, and what the controller and the safety layer are built from."""

    model_config = ConfigDict(frozen=True, from_attributes=True)

    def controller_config(self) -> ControllerConfig:
        return ControllerConfig(
            cost_mode=self.cost_mode,
            target_mmhg=self.target_map_mmhg,
            floor_mmhg=self.floor_map_mmhg,
            confidence=self.confidence,
            u_max_ml_min=self.u_max_ml_min,
        )

    def safety_config(self, absolute_u_max_ml_min: float, future_tolerance_s: float) -> SafetyConfig:
        s = self.safety
        session_max = min(self.u_max_ml_min, s.max_rate_ml_min or self.u_max_ml_min)
        # "off" for the optional caps = a limit that can never bind.
        step = s.max_step_increase_ml_min or 10 * absolute_u_max_ml_min
        volume = s.volume_cap_ml_kg or 1e9
        return SafetyConfig.for_session(
            weight_kg=self.weight_kg,
            u_max_ml_min=session_max,
            sample_interval_s=self.sample_interval_s,
            floor_mmhg=self.floor_map_mmhg,
            absolute_u_max_ml_min=min(absolute_u_max_ml_min, self.u_max_ml_min),
            future_tolerance_s=future_tolerance_s,
            max_step_increase_ml_min=step,
            volume_cap_ml_per_kg=volume,
            volume_period_min=s.volume_period_min,
            policy=s.fallback,
            safe_rate_ml_min=s.safe_rate_ml_min,
            rescue_rate_ml_min=s.rescue_rate_ml_min,
        )

    @property
    def readings_clock(self) -> bool:
        """The session's clock is its readings' own times (replay, simulators), not the server's."""
        return self.safety.clock == "readings"


@dataclass
class PatientRuntime:
    session_id: str
    settings: PatientSettings
    model: UVAESSM
    model_version: str
    model_version_id: str
    controller: Controller
    safety: SessionSafety
    last_seq: int | None = None
    last_time: datetime | None = None
    first_reading_time: datetime | None = None
    last_delivered_rate_ml_min: float | None = None
    # readings clock: (newest placed reading time, server time it arrived), Unix seconds
    clock_anchor: tuple[float, float] | None = None
    # after_seq of the session's newest stored recommendation: live frames carry it as the previous
    # one's, so a WebSocket on another worker sees a gap and fills it from the database (app/api/stream.py)
    last_recommendation_seq: int | None = None
    urgent_open: bool = True
    # server time (Unix s) before which no stored urgent alarm of the session is due for escalation
    next_escalation_check_s: float = 0.0
    # server time until which the stored stream is known fresh while this copy is behind (watchdog)
    fresh_elsewhere_until_s: float = 0.0  # may have unacknowledged urgent alarms (checked by the watchdog)
    open: bool = True
    # (seq, the controller's disturbance estimate) per solve, newest last: the fine-tune gate refuses
    # windows in which it moved (a bleed starting or stopping); lost at a restart, then not checked
    disturbance_history: deque[tuple[int, float]] = field(
        default_factory=lambda: deque(maxlen=DISTURBANCE_HISTORY)
    )
    # the session row's revision this runtime reflects (settings, mode, infusions; app/services/cache.py)
    revision: int = 0
    lock: threading.RLock = field(default_factory=threading.RLock)

    def adopt(self, fresh: PatientRuntime) -> None:
        """Take over the state of ``fresh`` (rebuilt from the database), keeping this object and its lock,
        so threads queued on the lock find the current state (caller holds ``lock``). The disturbance
        history (keyed by seq) stays."""
        if fresh.session_id != self.session_id:
            raise ValueError(f"cannot adopt session {fresh.session_id} into {self.session_id}")
        keep = {"session_id", "lock", "disturbance_history"}
        for f in fields(self):
            if f.name not in keep:
                setattr(self, f.name, getattr(fresh, f.name))
        self.urgent_open = True  # the watchdog re-checks the stored alarms

    @property
    def mode(self) -> Mode:
        return self.safety.mode

    def session_now_s(self, server_now_s: float) -> float:
        """Now on the session's clock. Readings clock: the newest reading's time, advancing in real
        time since it arrived (so a stopped replay still goes stale)."""
        if not self.settings.readings_clock or self.clock_anchor is None:
            return server_now_s
        reading_s, arrived_s = self.clock_anchor
        return reading_s + max(0.0, server_now_s - arrived_s)

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult:
        return self.controller.solve(map_window, infusion_window, previous_rate_ml_min)

    def record_disturbance(self, seq: int, result: Any) -> None:
        """Keep the disturbance estimate a solve at reading ``seq`` used (for the fine-tune gate)."""
        value = getattr(result, "disturbance_ml_min", None)
        if isinstance(value, float | int) and np.isfinite(value):
            self.disturbance_history.append((int(seq), float(value)))

    def disturbance_for(self, seqs: list[int]) -> np.ndarray | None:
        """The controller's disturbance estimate at each of ``seqs``; None unless it solved at every one."""
        known = dict(self.disturbance_history)
        if not seqs or any(s not in known for s in seqs):
            return None
        return np.array([known[s] for s in seqs], dtype=np.float64)

    def swap_model(self, model: UVAESSM, version: str, version_id: str) -> None:
        """Install a validated fine-tuned model (caller holds ``lock``)."""
        self.controller.update_model(model)  # waits for a solve still running on the old weights
        self.model = model
        self.model_version = version
        self.model_version_id = version_id

    def rebuild_controller(self) -> None:
        """New targets/limits: a fresh controller on the same model (caller holds ``lock``)."""
        self.controller = make_controller(
            self.settings.controller, self.model, self.settings.controller_config()
        )
