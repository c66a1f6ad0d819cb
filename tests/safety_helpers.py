"""Shared builders for the safety tests (a ControlResult with the contract's fields, a warm session)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.safety import Reading, SafetyConfig, SessionSafety

DT_S = 6.0
T0 = 1_700_000_000.0  # a Unix time, as the app passes


@dataclass
class FakeControlResult:
    """The fields of models.control.ControlResult (docs/CONTRACTS.md) the supervisor reads."""

    rate_ml_min: float = 30.0
    lower_mmhg: np.ndarray = field(default_factory=lambda: np.full(20, 70.0))
    mean_mmhg: np.ndarray = field(default_factory=lambda: np.full(20, 78.0))
    solver_status: str = "optimal"
    controller: str = "sRBF-MPC"
    solver_message: str = ""


def config(**overrides) -> SafetyConfig:
    return SafetyConfig.for_session(weight_kg=40.0, **overrides)


def warm_session(
    cfg: SafetyConfig | None = None, *, n: int = 20, level: float = 72.0, rate: float = 20.0, **kw
):
    """A session whose encoder window is ready; returns (safety, last verdict, time of last reading)."""
    safety = SessionSafety(cfg or config(), **kw)
    rng = np.random.default_rng(0)
    verdict = None
    for i in range(n):
        t = T0 + i * DT_S
        verdict = safety.observe(Reading(i, t, level + rng.normal(0, 1.0), rate), now_s=t)
    assert verdict is not None and verdict.run_controller
    return safety, verdict, T0 + (n - 1) * DT_S
