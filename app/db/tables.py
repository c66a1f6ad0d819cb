"""Database tables (SQLAlchemy 2 declarative). The Alembic migrations in migrations/ create exactly these."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    DDL,
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    event,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class UTCDateTime(TypeDecorator[datetime]):
    """Stores naive UTC, returns timezone-aware UTC (SQLite has no time zones)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class ModelVersionRow(Base):
    __tablename__ = "model_versions"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str | None] = mapped_column(String(40), index=True)
    version: Mapped[str] = mapped_column(String(200), unique=True)
    parent_id: Mapped[str | None] = mapped_column(ForeignKey("model_versions.id"))
    source: Mapped[str] = mapped_column(String(20))  # shipped | fine_tune
    job_id: Mapped[str | None] = mapped_column(String(40))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    sha256: Mapped[str] = mapped_column(String(64))
    weights: Mapped[bytes | None] = mapped_column(LargeBinary)


class SessionRow(Base):
    __tablename__ = "sessions"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    patient_label: Mapped[str] = mapped_column(String(200))
    weight_kg: Mapped[float] = mapped_column(Float)
    controller: Mapped[str] = mapped_column(String(10))
    cost_mode: Mapped[str] = mapped_column(String(10), default="tracking", server_default="tracking")
    target_map_mmhg: Mapped[float] = mapped_column(Float)
    floor_map_mmhg: Mapped[float] = mapped_column(Float)
    confidence: Mapped[float] = mapped_column(Float)
    u_max_ml_min: Mapped[float] = mapped_column(Float)
    sample_interval_s: Mapped[float] = mapped_column(Float)
    mode: Mapped[str] = mapped_column(String(20))  # advisory | closed_loop
    status: Mapped[str] = mapped_column(String(10), index=True)  # open | closed
    fine_tune: Mapped[dict[str, Any]] = mapped_column(JSON)
    safety: Mapped[dict[str, Any]] = mapped_column(JSON)
    model_version_id: Mapped[str] = mapped_column(ForeignKey("model_versions.id"))
    last_seq: Mapped[int | None] = mapped_column(Integer)
    readings_count: Mapped[int] = mapped_column(Integer, default=0)
    # Bumped by every change a cached runtime holds besides the readings and the model version
    # (settings, mode, close, enacted infusion): instances compare it to see another's change (0005).
    revision: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    first_reading_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    created_by_token_id: Mapped[str | None] = mapped_column(String(40))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime())
    closed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class ReadingRow(Base):
    __tablename__ = "readings"
    __table_args__ = (UniqueConstraint("session_id", "seq"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    seq: Mapped[int] = mapped_column(Integer)
    time: Mapped[datetime] = mapped_column(UTCDateTime())
    map_mmhg: Mapped[float] = mapped_column(Float)
    delivered_rate_ml_min: Mapped[float | None] = mapped_column(Float)
    received_at: Mapped[datetime] = mapped_column(UTCDateTime())
    quality_flags: Mapped[list[str]] = mapped_column(JSON, default=list)
    used_by_model: Mapped[bool] = mapped_column(Boolean)


class RecommendationRow(Base):
    __tablename__ = "recommendations"
    __table_args__ = (UniqueConstraint("session_id", "after_seq"),)
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    after_seq: Mapped[int] = mapped_column(Integer)
    rate_ml_min: Mapped[float] = mapped_column(Float)
    controller_rate_ml_min: Mapped[float | None] = mapped_column(Float)
    controller: Mapped[str] = mapped_column(String(20))
    mode: Mapped[str] = mapped_column(String(20))
    model_version: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    reading_time: Mapped[datetime] = mapped_column(UTCDateTime())
    valid_until: Mapped[datetime] = mapped_column(UTCDateTime())
    fallback: Mapped[bool] = mapped_column(Boolean)
    fallback_reason: Mapped[str | None] = mapped_column(String(60))
    min_margin_mmhg: Mapped[float | None] = mapped_column(Float)
    constraint_enforced: Mapped[bool] = mapped_column(Boolean)
    constraint_satisfied: Mapped[bool | None] = mapped_column(Boolean)
    solver: Mapped[dict[str, Any]] = mapped_column(JSON)
    horizon: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    reasons: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    caps_bound: Mapped[list[str]] = mapped_column(JSON)
    quality_flags: Mapped[list[str]] = mapped_column(JSON)


class InfusionRow(Base):
    __tablename__ = "infusions"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    rate_ml_min: Mapped[float] = mapped_column(Float)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime())
    by: Mapped[str] = mapped_column(String(200))
    recommendation_id: Mapped[str | None] = mapped_column(ForeignKey("recommendations.id"))
    token_id: Mapped[str] = mapped_column(String(40))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())


class JobRow(Base):
    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    kind: Mapped[str] = mapped_column(String(20))
    trigger: Mapped[str] = mapped_column(String(20))  # scheduled | on_demand
    slot_min: Mapped[float | None] = mapped_column(Float)  # scheduled session minute
    status: Mapped[str] = mapped_column(String(12), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    model_version_before: Mapped[str] = mapped_column(String(200))
    model_version_after: Mapped[str | None] = mapped_column(String(200))
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    # Which service instance holds the job (RDSS_INSTANCE_ID) and until when; a lease that ran out
    # means the holder died and another instance may claim the job (app.db.repositories.claim_job).
    claimed_by: Mapped[str | None] = mapped_column(String(120))
    lease_until: Mapped[datetime | None] = mapped_column(UTCDateTime())


class TokenRow(Base):
    __tablename__ = "tokens"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(12))
    label: Mapped[str] = mapped_column(String(200))
    session_id: Mapped[str | None] = mapped_column(ForeignKey("sessions.id"))  # device binding
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())  # null: never expires


class TokenGrantRow(Base):
    __tablename__ = "token_grants"
    token_id: Mapped[str] = mapped_column(ForeignKey("tokens.id"), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), primary_key=True)


class AlarmRow(Base):
    __tablename__ = "alarms"
    __table_args__ = (Index("ix_alarms_session_id_created_at", "session_id", "created_at"),)
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    type: Mapped[str] = mapped_column(String(40))
    level: Mapped[str] = mapped_column(String(10))
    message: Mapped[str] = mapped_column(Text)
    after_seq: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    acknowledged_by: Mapped[str | None] = mapped_column(String(200))
    acknowledged_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    silenced_until: Mapped[datetime | None] = mapped_column(UTCDateTime())
    # re-notifications of this (urgent, unacknowledged) alarm sent so far: stored, so each goes out once
    escalations: Mapped[int] = mapped_column(Integer, default=0, server_default="0")


class LeaseRow(Base):
    """A named lease one process holds at a time (the watchdog: migration 0006)."""

    __tablename__ = "leases"
    name: Mapped[str] = mapped_column(String(40), primary_key=True)
    holder: Mapped[str | None] = mapped_column(String(160))
    expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class AuditRow(Base):
    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime())
    actor: Mapped[str] = mapped_column(String(200))
    token_id: Mapped[str | None] = mapped_column(String(40))
    action: Mapped[str] = mapped_column(String(40))
    session_id: Mapped[str | None] = mapped_column(String(40), index=True)
    model_version: Mapped[str | None] = mapped_column(String(200))
    details: Mapped[dict[str, Any]] = mapped_column(JSON)


# The audit log is append-only at the storage level too (the migration creates the same triggers).
AUDIT_TRIGGERS = (
    "CREATE TRIGGER audit_log_no_update BEFORE UPDATE ON audit_log "
    "BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END",
    "CREATE TRIGGER audit_log_no_delete BEFORE DELETE ON audit_log "
    "BEGIN SELECT RAISE(ABORT, 'audit_log is append-only'); END",
)
# SQLAlchemy's DDL constructor carries no annotations; one typed alias keeps `mypy --strict app/` clean.
_ddl: Callable[[str], DDL] = DDL
for _sql in AUDIT_TRIGGERS:
    event.listen(AuditRow.__table__, "after_create", _ddl(_sql).execute_if(dialect="sqlite"))
# PostgreSQL has no RAISE in a trigger body: one plpgsql function, one statement-level trigger (migration 0004).
PG_AUDIT_TRIGGERS = (
    "CREATE FUNCTION audit_log_append_only() RETURNS trigger LANGUAGE plpgsql AS "
    "$$ BEGIN RAISE EXCEPTION 'audit_log is append-only'; END $$",
    "CREATE TRIGGER audit_log_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON audit_log "
    "FOR EACH STATEMENT EXECUTE FUNCTION audit_log_append_only()",
)
for _sql in PG_AUDIT_TRIGGERS:
    event.listen(AuditRow.__table__, "after_create", _ddl(_sql).execute_if(dialect="postgresql"))
