"""Recommendations as served: the suggested rate, its horizon, the solver and every reason."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from app.schemas import examples as ex
from app.schemas.base import Out, with_examples
from app.schemas.enums import Mode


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
    cost_mode: str | None = Field(None, description="tracking (offset-free, default) or paper")
    disturbance_ml_min: float | None = Field(
        None,
        description="the unmeasured disturbance (blood loss > 0) the prediction assumed, estimated online",
    )
    disturbance_fitted: bool | None = Field(
        None, description="false while the history is too short to fit it"
    )
    disturbance_change_detected: bool | None = Field(
        None,
        description=(
            "true when the newest 3 min left the last estimate (a bleed starting or stopping): "
            "the estimate was refitted on them alone"
        ),
    )
    steady_state_rate_ml_min: float | None = Field(
        None, description="tracking mode: the rate predicted to hold the target under that disturbance"
    )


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
    mode: Mode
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

    model_config = with_examples(ex.RECOMMENDATION)

    @classmethod
    def from_row(cls, row: Any, now: datetime) -> RecommendationOut:
        """Stale from ``now`` on (the session's clock) when the row's validity has run out."""
        return cls.of(row, stale=now >= row.valid_until)


class RecommendationPage(Out):
    items: list[RecommendationOut]
    next_since_seq: int | None

    model_config = with_examples({"items": [ex.RECOMMENDATION], "next_since_seq": 19})
