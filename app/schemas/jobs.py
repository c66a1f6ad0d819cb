"""Fine-tune jobs, model versions and infusions."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import ConfigDict, Field

from app.schemas.base import AwareDatetime, Label, Out, Strict

JobStatus = Literal["PENDING", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED"]


class FineTuneRequest(Strict):
    epochs: int | None = Field(
        default=None, ge=1, le=200, description="Default: the session's fine_tune.epochs."
    )
    window_min: float | None = Field(
        default=None, ge=2, le=600, description="Default: the session's fine_tune.window_min."
    )

    model_config = ConfigDict(json_schema_extra={"examples": [{"epochs": 4, "window_min": 30.0}]})


class JobOut(Out):
    id: str
    session_id: str
    kind: Literal["fine_tune"]
    trigger: Literal["scheduled", "on_demand"]
    slot_min: float | None
    status: JobStatus
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    params: dict[str, Any]
    model_version_before: str
    model_version_after: str | None
    result: dict[str, Any] | None
    error: str | None

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "job_0001",
                    "session_id": "ses_0001",
                    "kind": "fine_tune",
                    "trigger": "scheduled",
                    "slot_min": 60.0,
                    "status": "SUCCEEDED",
                    "created_at": "2026-12-13T10:00:00Z",
                    "started_at": "2026-12-13T10:00:00Z",
                    "finished_at": "2026-12-13T10:00:09Z",
                    "params": {"epochs": 12, "window_min": 30.0, "trigger_seq": 600, "seed": 123},
                    "model_version_before": "uvae-ssm-1.0.0+8fabaa6a44de",
                    "model_version_after": "uvae-ssm-1.0.0+8fabaa6a44de/ses_0001/ft1",
                    "result": {"accepted": True, "rmse_before_mmhg": 3.1, "rmse_after_mmhg": 2.4},
                    "error": None,
                }
            ]
        }
    )


class JobList(Out):
    items: list[JobOut]


class ModelVersionOut(Out):
    id: str
    version: str
    parent_id: str | None
    source: Literal["shipped", "fine_tune"]
    job_id: str | None
    created_at: datetime
    sha256: str
    metrics: dict[str, Any]


class ModelVersionList(Out):
    items: list[ModelVersionOut]


class InfusionIn(Strict):
    rate_ml_min: float = Field(ge=0, le=1000)
    started_at: AwareDatetime | None = Field(default=None, description="Default: now (server clock).")
    by: Label = Field(description="Who started it: a clinician's name or the pump's id.")
    recommendation_id: str | None = Field(default=None, max_length=40)

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"rate_ml_min": 35.0, "by": "nurse b", "recommendation_id": None}]}
    )


class InfusionOut(Out):
    id: str
    session_id: str
    rate_ml_min: float
    started_at: datetime
    by: str
    recommendation_id: str | None
    token_id: str
    created_at: datetime


class InfusionPage(Out):
    items: list[InfusionOut]
    total: int
    limit: int
    offset: int
