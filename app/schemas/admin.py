"""Alarms, audit entries and tokens."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from app.schemas import examples as ex
from app.schemas.base import AwareDatetime, Label, Out, Strict, with_examples
from app.schemas.enums import Role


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

    model_config = with_examples(ex.ALARM, ex.ALARM_ACKNOWLEDGED)

    @classmethod
    def from_row(cls, row: Any) -> AlarmOut:
        """Active until acknowledged."""
        return cls.of(row, active=row.acknowledged_at is None)


class AlarmPage(Out):
    items: list[AlarmOut]
    total: int
    limit: int
    offset: int

    model_config = with_examples({"items": [ex.ALARM], "total": 1, "limit": 100, "offset": 0})


class AlarmAck(Strict):
    by: Label = Field(description="Who acknowledged.")
    silence_min: float = Field(
        default=0.0, ge=0, le=120, description="Do not push this alarm type again for this long."
    )

    model_config = with_examples({"by": "dr. a", "silence_min": 5.0})


class AuditOut(Out):
    id: int
    at: datetime
    actor: str
    action: str
    session_id: str | None
    model_version: str | None
    details: dict[str, Any]

    model_config = with_examples(ex.AUDIT_ENTRY)


class AuditPage(Out):
    items: list[AuditOut]
    next_before_id: int | None

    model_config = with_examples({"items": [ex.AUDIT_ENTRY], "next_before_id": 4})


class TokenCreate(Strict):
    role: Role
    label: Label = "unnamed"
    session_id: str | None = Field(
        default=None, max_length=40, description="Required for device tokens (their session)."
    )
    expires_at: AwareDatetime | None = Field(
        default=None,
        description="After this time the token is refused (401; open WebSockets close 1008). Null: never.",
    )

    model_config = with_examples(
        {"role": "clinician", "label": "ward 3"},
        ex.TOKEN_CREATE_DEVICE,
        {"role": "clinician", "label": "night shift", "expires_at": "2030-01-01T08:00:00Z"},
    )


class TokenOut(Out):
    id: str
    role: Role
    label: str
    session_id: str | None
    created_at: datetime
    revoked_at: datetime | None
    expires_at: datetime | None

    model_config = with_examples(ex.TOKEN_DEVICE)


class TokenCreated(TokenOut):
    token: str = Field(description="The bearer token in plain text; shown once, stored only hashed.")

    model_config = with_examples(ex.TOKEN_CREATED)


class TokenList(Out):
    items: list[TokenOut]

    model_config = with_examples({"items": [ex.TOKEN_ADMIN, ex.TOKEN_DEVICE]})


class GrantIn(Strict):
    token_id: str = Field(min_length=1, max_length=40)

    model_config = with_examples({"token_id": "tok_066280e04b8a31f0d27c15"})


class DashboardMe(Out):
    """What the dashboard may offer this token (GET /dashboard/api/me, not in the OpenAPI document)."""

    role: Role
    session_id: str | None
    may_acknowledge: bool
    may_read_history: bool


class Health(Out):
    status: str
    database: str | None = None
    model_version: str | None = None

    model_config = with_examples(
        {"status": "ready", "database": "ok", "model_version": ex.MODEL_VERSION},
        {"status": "ok", "database": None, "model_version": None},
    )
