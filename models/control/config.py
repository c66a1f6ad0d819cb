"""The controllers' shared settings and the plain result of one solve (docs/CONTRACTS.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

CONTROLLER_NAMES: dict[str, str] = {"srbf": "sRBF-MPC", "sq": "sQ-MPC", "q": "Q-MPC"}
COST_MODES = ("paper", "tracking")


@dataclass(frozen=True)
class ControllerConfig:
    """Paper section II-B / IV defaults; every limit is a parameter."""

    horizon: int = 20  # Nh steps of dt_min
    n_basis: int = 10  # Nb Gaussian RBFs (sRBF-MPC only)
    epsilon: float = 0.5  # RBF shape parameter
    q: float = 3.0  # weight on (mu_y - target)^2
    r: float = 0.1  # weight on u^2
    s: float = 0.01  # weight on (delta u)^2
    target_mmhg: float = 80.0
    floor_mmhg: float = 60.0
    confidence: float = 0.95  # P(y >= floor) required at every step
    u_max_ml_min: float = 100.0
    dt_min: float = 0.1
    max_iter: int = 60  # SLSQP iterations per solve
    slack_penalty: float = 1.0e3  # per mmHg of unmet margin (per step), in units of the normalised cost
    per_step_slack: bool = False  # one slack per step instead of one shared (see docs/control.md)
    ftol: float = 1.0e-6  # SLSQP accuracy on the normalised cost
    max_outer: int = 2  # re-linearisations of the uncertainty terms per solve
    outer_tol_ml_min: float = 1.0  # re-linearise when the plan moved further than this from the reference
    # "paper": Q, R, S exactly as the paper (R on the absolute rate); "tracking": offset-free (docs/control.md)
    cost_mode: str = "tracking"
    # tracking mode: R on the distance from the steady-state rate, S on rate changes, a terminal weight
    tracking_r: float = 0.02
    tracking_s: float = 0.02
    terminal_q: float = 30.0  # on the last step's error (approximates the cost beyond the horizon)
    steady_state_steps: int = 60  # the settling horizon of the steady-state target calculation (6 min)
    steady_state_every: int = 5  # recompute the steady-state rate every this many solves (it moves slowly)
    # tracking mode: the cost tracks a first-order path from the newest reading to the target with this
    # time constant (a reference trajectory) instead of a step; 0 tracks the step. Below the floor the
    # path starts at the floor, so a hypotensive patient is brought up at full speed.
    reference_tau_min: float = 0.0
    # tracking mode: the weight on predicted MAP *above* the target (or path), as a multiple of q. Fluid
    # cannot be taken back, so MAP above target decays only as fast as the patient loses it, while MAP
    # below target is corrected at once; a 2-min horizon does not see that persistence. 1 is symmetric;
    # 5 was chosen on tuning seeds 100-102 (docs/closed_loop.md, "Asymmetric tracking weight").
    above_target_weight: float = 5.0
    # None: by mode (tracking estimates the disturbance, paper predicts from the infusion only, d = 0)
    estimate_disturbance: bool | None = None

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.n_basis < 1:
            raise ValueError("horizon and n_basis must be >= 1")
        if not 0.5 <= self.confidence < 1.0:
            raise ValueError(f"confidence must be in [0.5, 1), got {self.confidence}")
        if not np.isfinite(self.u_max_ml_min) or self.u_max_ml_min <= 0.0:
            raise ValueError(f"u_max_ml_min must be positive and finite, got {self.u_max_ml_min}")
        if not (np.isfinite(self.target_mmhg) and np.isfinite(self.floor_mmhg)):
            raise ValueError("target and floor must be finite")
        if (
            min(self.q, self.r, self.s, self.tracking_r, self.tracking_s, self.terminal_q) < 0.0
            or self.q <= 0.0
        ):
            raise ValueError("cost weights must be non-negative and q > 0")
        if self.cost_mode not in COST_MODES:
            raise ValueError(f"cost_mode must be one of {COST_MODES}, got {self.cost_mode!r}")
        if not (np.isfinite(self.reference_tau_min) and self.reference_tau_min >= 0.0):
            raise ValueError(f"reference_tau_min must be finite and >= 0, got {self.reference_tau_min}")
        if not (np.isfinite(self.above_target_weight) and self.above_target_weight > 0.0):
            raise ValueError(f"above_target_weight must be finite and > 0, got {self.above_target_weight}")
        if self.epsilon <= 0.0 or self.max_iter < 1 or self.max_outer < 1:
            raise ValueError("epsilon, max_iter and max_outer must be positive")

    @property
    def uses_disturbance(self) -> bool:
        return (
            self.cost_mode == "tracking" if self.estimate_disturbance is None else self.estimate_disturbance
        )

    @property
    def z(self) -> float:
        """``Phi^-1(confidence)``: 1.645 for 95 %."""
        return NormalDist().inv_cdf(self.confidence)  # scipy's ppf costs ~1 ms per call


@dataclass
class ControlResult:
    """One recommendation; arrays cover the predictions ``y[k+1..k+Nh]`` under ``planned_ml_min``."""

    controller: str  # "sRBF-MPC" | "sQ-MPC" | "Q-MPC"
    rate_ml_min: float  # first move: finite, in [0, u_max]
    planned_ml_min: np.ndarray
    mean_mmhg: np.ndarray
    sigma_mmhg: np.ndarray
    lower_mmhg: np.ndarray  # mean - z sigma
    margin_mmhg: np.ndarray  # lower - floor
    min_margin_mmhg: float
    constraint_enforced: bool  # False for Q-MPC
    constraint_satisfied: bool  # min margin >= 0 at the returned plan (verified with the full propagation)
    solver_status: str  # "optimal" | "iteration_limit" | "constraint_unmet" | "solver_error" | "fallback"
    solver_message: str
    iterations: int
    solve_ms: float
    bound: list[str] = field(default_factory=list)  # "u_max" | "u_min" | "chance_constraint"
    cost_mode: str = "paper"
    disturbance_ml_min: float = 0.0  # the disturbance estimate the prediction used (blood loss > 0)
    disturbance_fitted: bool = False  # False: not enough history yet, the prior (0) was used
    disturbance_change_detected: bool = False  # the newest readings left the last estimate: refitted on them
    steady_state_rate_ml_min: float = float("nan")  # tracking mode: the rate holding the target

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy: lists instead of arrays, ``None`` where a prediction was impossible (NaN)."""
        out: dict[str, Any] = {}
        for key, value in self.__dict__.items():
            if isinstance(value, np.ndarray):
                out[key] = [float(v) if np.isfinite(v) else None for v in value]
            elif isinstance(value, float) and not np.isfinite(value):
                out[key] = None
            else:
                out[key] = value
        return out
