"""Every database query of the service. Functions take an ORM session opened by app.db.engine.Database."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import bindparam, func, select, update
from sqlalchemy.orm import Session

from app.db.tables import (
    AlarmRow,
    AuditRow,
    InfusionRow,
    JobRow,
    ModelVersionRow,
    ReadingRow,
    RecommendationRow,
    SessionRow,
    TokenGrantRow,
    TokenRow,
)

ACTIVE_JOB_STATES = ("PENDING", "RUNNING")


# --- tokens -------------------------------------------------------------------------------------


def token_by_hash(db: Session, token_hash: str) -> TokenRow | None:
    return db.scalar(select(TokenRow).where(TokenRow.token_hash == token_hash))


def token_by_id(db: Session, token_id: str) -> TokenRow | None:
    return db.get(TokenRow, token_id)


def list_tokens(db: Session) -> Sequence[TokenRow]:
    return db.scalars(select(TokenRow).order_by(TokenRow.created_at)).all()


def admin_token_ever_existed(db: Session) -> bool:
    """Any admin token row, revoked or not: the database is not fresh (the bootstrap happened)."""
    query = select(func.count()).select_from(TokenRow).where(TokenRow.role == "admin")
    return (db.scalar(query) or 0) > 0




def granted_session_ids(db: Session, token_id: str) -> set[str]:
    return set(db.scalars(select(TokenGrantRow.session_id).where(TokenGrantRow.token_id == token_id)).all())


def is_granted(db: Session, token_id: str, session_id: str) -> bool:
    return db.get(TokenGrantRow, (token_id, session_id)) is not None


def add_grant(db: Session, token_id: str, session_id: str) -> None:
    if not is_granted(db, token_id, session_id):
        db.add(TokenGrantRow(token_id=token_id, session_id=session_id))


# --- sessions and model versions -----------------------------------------------------------------


def get_session(db: Session, session_id: str) -> SessionRow | None:
    return db.get(SessionRow, session_id)


def advance_session(
    db: Session, session_id: str, last_seq: int, added: int, first_time: datetime | None, now: datetime
) -> None:
    """After new readings: last seq, count, first reading time (kept once set), updated_at; one UPDATE."""
    first_reading_time = SessionRow.__table__.c.first_reading_time
    db.execute(
        update(SessionRow)
        .where(SessionRow.id == session_id)
        .values(
            last_seq=last_seq,
            readings_count=SessionRow.readings_count + added,
            first_reading_time=func.coalesce(
                first_reading_time, bindparam("first_time", first_time, type_=first_reading_time.type)
            ),
            updated_at=now,
        ),
        execution_options={"synchronize_session": False},
    )


def list_sessions(
    db: Session, *, status: str | None, visible_ids: set[str] | None, limit: int, offset: int
) -> tuple[Sequence[SessionRow], int]:
    query = select(SessionRow)
    if status is not None:
        query = query.where(SessionRow.status == status)
    if visible_ids is not None:
        query = query.where(SessionRow.id.in_(visible_ids))
    total = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = db.scalars(query.order_by(SessionRow.created_at, SessionRow.id).limit(limit).offset(offset)).all()
    return rows, total


def open_sessions(db: Session) -> Sequence[SessionRow]:
    return db.scalars(
        select(SessionRow).where(SessionRow.status == "open").order_by(SessionRow.created_at)
    ).all()


def get_model_version(db: Session, version_id: str) -> ModelVersionRow | None:
    return db.get(ModelVersionRow, version_id)


def model_version_by_name(db: Session, version: str) -> ModelVersionRow | None:
    return db.scalar(select(ModelVersionRow).where(ModelVersionRow.version == version))


def session_model_versions(db: Session, session_id: str, current_id: str) -> list[ModelVersionRow]:
    """The session's lineage, oldest first: walk parent links from the current version."""
    chain: list[ModelVersionRow] = []
    row = db.get(ModelVersionRow, current_id)
    while row is not None:
        chain.append(row)
        row = db.get(ModelVersionRow, row.parent_id) if row.parent_id else None
    own = db.scalars(select(ModelVersionRow).where(ModelVersionRow.session_id == session_id)).all()
    seen = {r.id for r in chain}
    chain.extend(r for r in own if r.id not in seen)  # rejected or superseded branches, if any
    return sorted(chain, key=lambda r: (r.created_at, r.id))


def count_fine_tuned_versions(db: Session, session_id: str) -> int:
    query = select(func.count()).select_from(ModelVersionRow).where(ModelVersionRow.session_id == session_id)
    return db.scalar(query) or 0


# --- readings ---------------------------------------------------------------------------------------


def readings_by_seq(db: Session, session_id: str, seqs: Sequence[int]) -> dict[int, ReadingRow]:
    rows = db.scalars(
        select(ReadingRow).where(ReadingRow.session_id == session_id, ReadingRow.seq.in_(seqs))
    ).all()
    return {r.seq: r for r in rows}




def recent_readings(db: Session, session_id: str, count: int) -> list[ReadingRow]:
    query = (
        select(ReadingRow)
        .where(ReadingRow.session_id == session_id)
        .order_by(ReadingRow.seq.desc())
        .limit(count)
    )
    return list(reversed(db.scalars(query).all()))




def readings_page(db: Session, session_id: str, since_seq: int, limit: int) -> Sequence[ReadingRow]:
    query = (
        select(ReadingRow)
        .where(ReadingRow.session_id == session_id, ReadingRow.seq > since_seq)
        .order_by(ReadingRow.seq)
        .limit(limit)
    )
    return db.scalars(query).all()


# --- recommendations --------------------------------------------------------------------------------


def latest_recommendation(db: Session, session_id: str) -> RecommendationRow | None:
    query = (
        select(RecommendationRow)
        .where(RecommendationRow.session_id == session_id)
        .order_by(RecommendationRow.after_seq.desc())
        .limit(1)
    )
    return db.scalar(query)


def recommendation_after_seq(db: Session, session_id: str, seq: int) -> RecommendationRow | None:
    query = select(RecommendationRow).where(
        RecommendationRow.session_id == session_id, RecommendationRow.after_seq == seq
    )
    return db.scalar(query)


def recommendations_page(
    db: Session, session_id: str, since_seq: int, limit: int
) -> Sequence[RecommendationRow]:
    query = (
        select(RecommendationRow)
        .where(RecommendationRow.session_id == session_id, RecommendationRow.after_seq > since_seq)
        .order_by(RecommendationRow.after_seq)
        .limit(limit)
    )
    return db.scalars(query).all()


def get_recommendation(db: Session, rec_id: str) -> RecommendationRow | None:
    return db.get(RecommendationRow, rec_id)


# --- infusions -------------------------------------------------------------------------------------


def infusions_page(
    db: Session, session_id: str, limit: int, offset: int
) -> tuple[Sequence[InfusionRow], int]:
    base = select(InfusionRow).where(InfusionRow.session_id == session_id)
    total = db.scalar(select(func.count()).select_from(base.subquery())) or 0
    rows = db.scalars(base.order_by(InfusionRow.started_at, InfusionRow.id).limit(limit).offset(offset)).all()
    return rows, total


def last_infusion(db: Session, session_id: str) -> InfusionRow | None:
    query = (
        select(InfusionRow)
        .where(InfusionRow.session_id == session_id)
        .order_by(InfusionRow.started_at.desc(), InfusionRow.created_at.desc())
        .limit(1)
    )
    return db.scalar(query)


# --- jobs ------------------------------------------------------------------------------------------


def get_job(db: Session, job_id: str) -> JobRow | None:
    return db.get(JobRow, job_id)


def session_jobs(db: Session, session_id: str) -> Sequence[JobRow]:
    return db.scalars(select(JobRow).where(JobRow.session_id == session_id).order_by(JobRow.created_at)).all()


def active_job(db: Session, session_id: str) -> JobRow | None:
    query = (
        select(JobRow).where(JobRow.session_id == session_id, JobRow.status.in_(ACTIVE_JOB_STATES)).limit(1)
    )
    return db.scalar(query)


def scheduled_slots(db: Session, session_id: str) -> set[float]:
    query = select(JobRow.slot_min).where(JobRow.session_id == session_id, JobRow.slot_min.is_not(None))
    return {float(v) for v in db.scalars(query).all() if v is not None}




def fail_interrupted_jobs(db: Session, now: datetime, reason: str) -> list[str]:
    """Jobs PENDING or RUNNING when the process died: mark FAILED (their thread is gone)."""
    ids = list(db.scalars(select(JobRow.id).where(JobRow.status.in_(ACTIVE_JOB_STATES))).all())
    if ids:
        db.execute(
            update(JobRow).where(JobRow.id.in_(ids)).values(status="FAILED", finished_at=now, error=reason)
        )
    return ids


# --- alarms ----------------------------------------------------------------------------------------


def get_alarm(db: Session, alarm_id: str) -> AlarmRow | None:
    return db.get(AlarmRow, alarm_id)


def alarms_page(
    db: Session, session_id: str, *, active_only: bool, limit: int, offset: int
) -> tuple[Sequence[AlarmRow], int]:
    base = select(AlarmRow).where(AlarmRow.session_id == session_id)
    if active_only:
        base = base.where(AlarmRow.acknowledged_at.is_(None))
    total = db.scalar(select(func.count()).select_from(base.subquery())) or 0
    rows = db.scalars(base.order_by(AlarmRow.created_at, AlarmRow.id).limit(limit).offset(offset)).all()
    return rows, total


def alarms_after_seq(
    db: Session, session_id: str, since_seq: int, up_to_seq: int | None = None
) -> Sequence[AlarmRow]:
    """Alarms with since_seq < after_seq (<= up_to_seq when given: one replay page)."""
    query = select(AlarmRow).where(AlarmRow.session_id == session_id, AlarmRow.after_seq > since_seq)
    if up_to_seq is not None:
        query = query.where(AlarmRow.after_seq <= up_to_seq)
    return db.scalars(query.order_by(AlarmRow.after_seq, AlarmRow.created_at)).all()


def unacknowledged_alarm_levels(db: Session, session_id: str, alarm_type: str) -> set[str]:
    """Levels of this session's alarms of ``alarm_type`` that nobody has acknowledged yet."""
    query = select(AlarmRow.level).where(
        AlarmRow.session_id == session_id, AlarmRow.type == alarm_type, AlarmRow.acknowledged_at.is_(None)
    )
    return set(db.scalars(query).all())


def unacknowledged_alarms(db: Session, session_id: str, level: str) -> Sequence[AlarmRow]:
    """This session's alarms at ``level`` that nobody has acknowledged yet (oldest first)."""
    query = (
        select(AlarmRow)
        .where(AlarmRow.session_id == session_id, AlarmRow.level == level, AlarmRow.acknowledged_at.is_(None))
        .order_by(AlarmRow.created_at, AlarmRow.id)
    )
    return db.scalars(query).all()


def silenced_until(db: Session, session_id: str, alarm_type: str, now: datetime) -> datetime | None:
    query = select(func.max(AlarmRow.silenced_until)).where(
        AlarmRow.session_id == session_id, AlarmRow.type == alarm_type, AlarmRow.silenced_until > now
    )
    return db.scalar(query)


# --- audit -----------------------------------------------------------------------------------------


def append_audit(
    db: Session,
    *,
    at: datetime,
    actor: str,
    token_id: str | None,
    action: str,
    session_id: str | None,
    model_version: str | None,
    details: dict[str, Any],
) -> None:
    db.add(
        AuditRow(
            at=at,
            actor=actor,
            token_id=token_id,
            action=action,
            session_id=session_id,
            model_version=model_version,
            details=details,
        )
    )


def audit_page(
    db: Session, *, session_ids: set[str] | None, before_id: int | None, limit: int
) -> Sequence[AuditRow]:
    query = select(AuditRow)
    if session_ids is not None:
        query = query.where(AuditRow.session_id.in_(session_ids))
    if before_id is not None:
        query = query.where(AuditRow.id < before_id)
    return db.scalars(query.order_by(AuditRow.id.desc()).limit(limit)).all()


# --- history ---------------------------------------------------------------------------------------


def all_for_session(db: Session, session_id: str) -> dict[str, Sequence[Any]]:
    def rows(table: Any, order: Any) -> Sequence[Any]:
        return db.scalars(select(table).where(table.session_id == session_id).order_by(order)).all()

    return {
        "readings": rows(ReadingRow, ReadingRow.seq),
        "recommendations": rows(RecommendationRow, RecommendationRow.after_seq),
        "infusions": rows(InfusionRow, InfusionRow.started_at),
        "jobs": rows(JobRow, JobRow.created_at),
        "alarms": rows(AlarmRow, AlarmRow.created_at),
    }


def recent_readings_upto(db: Session, session_id: str, upto_seq: int, count: int) -> list[ReadingRow]:
    query = (
        select(ReadingRow)
        .where(ReadingRow.session_id == session_id, ReadingRow.seq <= upto_seq)
        .order_by(ReadingRow.seq.desc())
        .limit(count)
    )
    return list(reversed(db.scalars(query).all()))


def open_sessions_created_by(db: Session, token_id: str) -> int:
    query = (
        select(func.count())
        .select_from(SessionRow)
        .where(SessionRow.created_by_token_id == token_id, SessionRow.status == "open")
    )
    return int(db.scalar(query) or 0)
