"""Recommendations as served: the suggested rate, its horizon, the solver and every reason."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import ConfigDict

from app.schemas.base import Out


class HorizonStep(Out):
    step: int
    time_offset_min: float
    planned_rate_ml_min: float
    predicted_map_mean_mmhg: float
    predicted_map_sigma_mmhg: float
    lower_bound_mmhg: float
    margin_mmhg: float


class SolverInfo(Out):
    status: str | None
    message: str | None
    iterations: int | None
    solve_ms: float | None


class ReasonOut(Out):
    code: str
    level: str
    message: str


class CapOut(Out):
    code: str
    limit_ml_min: float
    before_ml_min: float
    after_ml_min: float
    message: str


class RecommendationOut(Out):
    id: str
    session_id: str
    after_seq: int
    rate_ml_min: float
    controller_rate_ml_min: float | None
    controller: str
    mode: Literal["advisory", "closed_loop"]
    model_version: str
    created_at: datetime
    reading_time: datetime
    valid_until: datetime
    stale: bool
    fallback: bool
    fallback_reason: str | None
    min_margin_mmhg: float | None
    constraint_enforced: bool
    constraint_satisfied: bool | None
    solver: SolverInfo
    horizon: list[HorizonStep]
    reasons: list[ReasonOut]
    caps_bound: list[CapOut]
    quality_flags: list[str]

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "rec_0001",
                    "session_id": "ses_0001",
                    "after_seq": 319,
                    "rate_ml_min": 25.0,
                    "controller_rate_ml_min": 61.3,
                    "controller": "sRBF-MPC",
                    "mode": "advisory",
                    "model_version": "uvae-ssm-1.0.0+8fabaa6a44de",
                    "created_at": "2026-12-13T09:31:54Z",
                    "reading_time": "2026-12-13T09:31:54Z",
                    "valid_until": "2026-12-13T09:32:06Z",
                    "stale": False,
                    "fallback": False,
                    "fallback_reason": None,
                    "min_margin_mmhg": 1.9,
                    "constraint_enforced": True,
                    "constraint_satisfied": True,
                    "solver": {
                        "status": "optimal",
                        "message": "converged",
                        "iterations": 7,
                        "solve_ms": 14.2,
                    },
                    "horizon": [
                        {
                            "step": 1,
                            "time_offset_min": 0.1,
                            "planned_rate_ml_min": 61.3,
                            "predicted_map_mean_mmhg": 66.0,
                            "predicted_map_sigma_mmhg": 1.9,
                            "lower_bound_mmhg": 62.9,
                            "margin_mmhg": 2.9,
                        }
                    ],
                    "reasons": [
                        {
                            "code": "cap_step_change",
                            "level": "info",
                            "message": "step increase capped at 25 ml/min",
                        }
                    ],
                    "caps_bound": [
                        {
                            "code": "cap_step_change",
                            "limit_ml_min": 25.0,
                            "before_ml_min": 61.3,
                            "after_ml_min": 25.0,
                            "message": "step increase capped at 25 ml/min",
                        }
                    ],
                    "quality_flags": [],
                }
            ]
        }
    )


class RecommendationPage(Out):
    items: list[RecommendationOut]
    next_since_seq: int | None
