"""Alarms, audit entries and tokens."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import ConfigDict, Field

from app.schemas.base import Label, Out, Strict

Role = Literal["admin", "clinician", "device"]


class AlarmOut(Out):
    id: str
    session_id: str
    type: str
    level: str
    message: str
    after_seq: int | None
    created_at: datetime
    acknowledged_by: str | None
    acknowledged_at: datetime | None
    silenced_until: datetime | None
    active: bool

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "alm_0001",
                    "session_id": "ses_0001",
                    "type": "stale_data",
                    "level": "warning",
                    "message": "no reading for 12 s (2 sample intervals)",
                    "after_seq": 41,
                    "created_at": "2026-12-13T09:04:18Z",
                    "acknowledged_by": "dr. a",
                    "acknowledged_at": "2026-12-13T09:04:30Z",
                    "silenced_until": "2026-12-13T09:09:30Z",
                    "active": False,
                }
            ]
        }
    )


class AlarmPage(Out):
    items: list[AlarmOut]
    total: int
    limit: int
    offset: int


class AlarmAck(Strict):
    by: Label = Field(description="Who acknowledged.")
    silence_min: float = Field(
        default=0.0, ge=0, le=120, description="Do not push this alarm type again for this long."
    )

    model_config = ConfigDict(json_schema_extra={"examples": [{"by": "dr. a", "silence_min": 5}]})


class AuditOut(Out):
    id: int
    at: datetime
    actor: str
    action: str
    session_id: str | None
    model_version: str | None
    details: dict[str, Any]


class AuditPage(Out):
    items: list[AuditOut]
    next_before_id: int | None


class TokenCreate(Strict):
    role: Role
    label: Label = "unnamed"
    session_id: str | None = Field(
        default=None, max_length=40, description="Required for device tokens (their session)."
    )

    model_config = ConfigDict(json_schema_extra={"examples": [{"role": "clinician", "label": "ward 3"}]})


class TokenOut(Out):
    id: str
    role: Role
    label: str
    session_id: str | None
    created_at: datetime
    revoked_at: datetime | None


class TokenCreated(TokenOut):
    token: str = Field(description="The bearer token in plain text; shown once, stored only hashed.")


class TokenList(Out):
    items: list[TokenOut]


class GrantIn(Strict):
    token_id: str = Field(min_length=1, max_length=40)


class Health(Out):
    status: str
    database: str | None = None
    model_version: str | None = None
