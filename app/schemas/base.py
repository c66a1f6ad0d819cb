"""Shared schema base classes and the error body."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field


class Strict(BaseModel):
    """Request bodies: unknown fields are an error, floats must be finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Out(BaseModel):
    """Response bodies (also forbid extras so the OpenAPI schema is closed)."""

    model_config = ConfigDict(extra="forbid", from_attributes=True)


def _aware(value: datetime) -> datetime:
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError("timestamp must carry a time zone (e.g. a trailing Z)")
    return value


AwareDatetime = Annotated[datetime, AfterValidator(_aware)]
Label = Annotated[str, Field(min_length=1, max_length=200)]


def with_examples(*examples: dict[str, Any]) -> ConfigDict:
    """A model config carrying OpenAPI examples (the config merges with the base class's)."""
    return ConfigDict(json_schema_extra={"examples": list(examples)})


class ErrorBody(Out):
    error: str = Field(description="Stable machine-readable code, e.g. validation_error, seq_conflict.")
    detail: str = Field(description="Human-readable explanation.")
    field: str | None = Field(description="Dotted path of the offending field, or null.")

    model_config = with_examples(
        {
            "error": "validation_error",
            "detail": "readings.0.map_mmhg: Input should be a finite number",
            "field": "readings.0.map_mmhg",
        }
    )
