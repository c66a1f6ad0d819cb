"""Shared schema base classes and the error body."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any, Self

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field


class Strict(BaseModel):
    """Request bodies: unknown fields are an error, floats must be finite, JSON types are not coerced
    (strict: "0" is no seq, true is no MAP; a JSON integer still is a number)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class Out(BaseModel):
    """Response bodies (also forbid extras so the OpenAPI schema is closed)."""

    model_config = ConfigDict(extra="forbid", from_attributes=True)

    @classmethod
    def of(cls, row: object, **computed: Any) -> Self:
        """``cls.model_validate(row)`` (a table row: its attributes are the fields), with ``computed``
        supplying the fields the row does not hold (a session's model version, a recommendation's
        staleness)."""
        return cls.model_validate(_Computed(row, computed) if computed else row)


class _Computed:
    """A row seen with extra attributes (what ``from_attributes`` validation reads)."""

    __slots__ = ("_row", "_values")

    def __init__(self, row: object, values: dict[str, Any]) -> None:
        self._row = row
        self._values = values

    def __getattr__(self, name: str) -> Any:
        if name in self._values:
            return self._values[name]
        return getattr(self._row, name)


_RFC3339_START = re.compile(r"^\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}")


def _iso_string(value: Any) -> Any:
    # On the wire a time is an RFC 3339 string; a number (1970 + seconds) is a type error, not a time.
    if isinstance(value, datetime):
        return value  # Python callers
    if not isinstance(value, str) or not _RFC3339_START.match(value):
        raise ValueError("timestamp must be an RFC 3339 string such as 2026-12-13T09:00:00Z")
    return value


def _json_integer(value: Any) -> Any:
    # JSON Schema (and the OpenAPI document) counts 96.0 as an integer; strict int would refuse it.
    # A string or a boolean stays a type error.
    if isinstance(value, float) and not isinstance(value, bool) and value.is_integer():
        return int(value)
    return value


JSON_INTEGER = BeforeValidator(_json_integer)
# For a nullable bounded field write Annotated[int, Field(ge=..), JSON_INTEGER] | None: bounds placed
# after the validator on a union would reach the JSON schema as raw "ge"/"le", not minimum/maximum.
JsonInt = Annotated[int, JSON_INTEGER]


def _aware(value: datetime) -> datetime:
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError("timestamp must carry a time zone (e.g. a trailing Z)")
    try:
        value.astimezone(UTC)  # 9999-12-31T23:59:59-01:00 is year 10000 in UTC: not storable
    except OverflowError:
        raise ValueError("timestamp is outside years 1-9999 in UTC") from None
    return value


# strict=False here only lets the string be parsed; _iso_string has already refused anything else.
AwareDatetime = Annotated[datetime, BeforeValidator(_iso_string), AfterValidator(_aware), Field(strict=False)]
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
