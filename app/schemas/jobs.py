"""Fine-tune jobs, model versions and infusions."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import Field

from app.schemas import examples as ex
from app.schemas.base import JSON_INTEGER, AwareDatetime, Label, Out, Strict, with_examples
from app.schemas.enums import JobStatus, JobTrigger, ModelSource


class FineTuneRequest(Strict):
    # The bounds sit on the integer itself: on the union they would leave the JSON schema as "ge"/"le".
    epochs: Annotated[int, Field(ge=1, le=200), JSON_INTEGER] | None = Field(
        default=None, description="Default: the session's fine_tune.epochs."
    )
    window_min: float | None = Field(
        default=None, ge=2, le=600, description="Default: the session's fine_tune.window_min."
    )

    model_config = with_examples({}, {"epochs": 4, "window_min": 30.0})


class JobOut(Out):
    id: str
    session_id: str
    kind: Literal["fine_tune"]
    trigger: JobTrigger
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

    model_config = with_examples(ex.JOB_PENDING, ex.JOB_SUCCEEDED, ex.JOB_CANCELLED)


class JobList(Out):
    items: list[JobOut]

    model_config = with_examples({"items": [ex.JOB_SUCCEEDED]})


class ModelVersionOut(Out):
    id: str
    version: str
    parent_id: str | None
    source: ModelSource
    job_id: str | None
    created_at: datetime
    sha256: str
    metrics: dict[str, Any]

    model_config = with_examples(ex.MODEL_VERSION_SHIPPED, ex.MODEL_VERSION_FINE_TUNED)


class ModelVersionList(Out):
    items: list[ModelVersionOut]

    model_config = with_examples({"items": [ex.MODEL_VERSION_SHIPPED, ex.MODEL_VERSION_FINE_TUNED]})


class InfusionIn(Strict):
    rate_ml_min: float = Field(ge=0, le=1000)
    started_at: AwareDatetime | None = Field(default=None, description="Default: now (server clock).")
    by: Label = Field(description="Who started it: a clinician's name or the pump's id.")
    recommendation_id: str | None = Field(default=None, max_length=40)

    model_config = with_examples(ex.INFUSION_IN, {"rate_ml_min": 35.0, "by": "pump 2"})


class InfusionOut(Out):
    id: str
    session_id: str
    rate_ml_min: float
    started_at: datetime
    by: str
    recommendation_id: str | None
    token_id: str
    created_at: datetime

    model_config = with_examples(ex.INFUSION)


class InfusionPage(Out):
    items: list[InfusionOut]
    total: int
    limit: int
    offset: int

    model_config = with_examples({"items": [ex.INFUSION], "total": 1, "limit": 100, "offset": 0})
