"""Every database query of the service. Functions take an ORM session opened by app.db.engine.Database."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Connection, Insert, Table, Update, bindparam, func, insert, or_, select, update
from sqlalchemy.orm import Session

from app.db.tables import (
    AlarmRow,
    AuditRow,
    InfusionRow,
    JobRow,
    LeaseRow,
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


def get_session(db: Session, session_id: str, *, for_update: bool = False) -> SessionRow | None:
    """``for_update``: lock the row until the transaction ends (a writer that reads, then changes it)."""
    return db.get(SessionRow, session_id, with_for_update=for_update or None, populate_existing=for_update)


_SESSIONS = SessionRow.metadata.tables[SessionRow.__tablename__]


def insert_rows(db: Session, rows: Sequence[Any]) -> None:
    """Insert ORM rows of one table in one Core executemany, without the unit of work's flush.

    For the ingest path's rows (readings, a recommendation), written once and never changed in the same
    transaction: the ORM's identity map and flush bookkeeping cost more than the INSERT itself. The rows
    stay transient objects (their attributes readable, e.g. for the frame); autoincrement ids stay unset.
    """
    if not rows:
        return
    table = type(rows[0]).__table__
    # An unset autoincrement key is left to the database; every other column is written as it is.
    keys = [c.key for c in table.columns if not (c.primary_key and getattr(rows[0], c.key) is None)]
    # On the transaction's connection, not through Session.execute (whose ORM layer cost several times
    # the statement); the unit of work holds nothing unflushed here (the ingest writes Core first).
    db.connection().execute(_insert_of(table), [{k: getattr(row, k) for k in keys} for row in rows])


@functools.cache
def _insert_of(table: Table) -> Insert:
    """One INSERT object per table: SQLAlchemy compiles and caches it once instead of per call."""
    return insert(table)


@functools.cache
def _advance_if_current(with_revision: bool, with_model_version: bool) -> Update:
    """The ingest's conditional advance of the session row, built once per guard shape (bound values
    only), so the hot path neither rebuilds the expression nor its cache key for every batch."""
    c = _SESSIONS.c
    guard = [
        c.id == bindparam("b_id"),
        c.status == "open",
        c.last_seq.is_not_distinct_from(bindparam("b_last")),
    ]
    if with_revision:
        guard.append(c.revision == bindparam("b_revision"))
    if with_model_version:
        guard.append(c.model_version_id == bindparam("b_model_version_id"))
    return (
        _SESSIONS.update()
        .where(*guard)
        .values(
            last_seq=bindparam("b_new_last"),
            readings_count=c.readings_count + bindparam("b_added"),
            first_reading_time=func.coalesce(
                c.first_reading_time, bindparam("b_first_time", type_=c.first_reading_time.type)
            ),
            updated_at=bindparam("b_now", type_=c.updated_at.type),
        )
    )


_STAMP = select(
    _SESSIONS.c.status, _SESSIONS.c.last_seq, _SESSIONS.c.model_version_id, _SESSIONS.c.revision
).where(_SESSIONS.c.id == bindparam("b_id"))


@dataclass(frozen=True)
class SessionStamp:
    """What a cached runtime must agree with to be current: the session's open/closed status, its last
    stored seq, its current model version and its revision (settings, mode, infusions)."""

    status: str
    last_seq: int | None
    model_version_id: str
    revision: int


def session_stamp(db: Session | Connection, session_id: str) -> SessionStamp | None:
    """The session's stamp (one primary-key read of four columns), or None if there is no such session."""
    row = db.execute(_STAMP, {"b_id": session_id}).first()
    return None if row is None else SessionStamp(str(row[0]), row[1], str(row[2]), int(row[3]))


def bump_revision(db: Session, session_id: str) -> int:
    """Count one change of the session's cached state (settings, mode, close, infusion); the new revision.

    One UPDATE ... RETURNING: it takes the row lock, so the value returned is exactly this change's."""
    result = db.execute(
        update(SessionRow)
        .where(SessionRow.id == session_id)
        .values(revision=SessionRow.revision + 1)
        .returning(SessionRow.revision),
        execution_options={"synchronize_session": False},
    )
    return int(result.scalar_one())


def append_readings(
    db: Session,
    session_id: str,
    expected_last_seq: int | None,
    rows: Sequence[ReadingRow],
    first_time: datetime | None,
    now: datetime,
    *,
    expected_revision: int | None = None,
    expected_model_version_id: str | None = None,
) -> bool:
    """Store ``rows`` (ascending seq, all after ``expected_last_seq``) and advance the session, only if the
    session is open and its stored ``last_seq`` is still ``expected_last_seq`` (and, when given, its
    revision and model version are the expected ones); False (nothing written) if not.

    The conditional UPDATE comes first: it takes the session row's lock, so a second writer of the same
    session (another thread or another service instance, on PostgreSQL) waits for the first to commit,
    then finds last_seq moved and writes nothing instead of failing on the readings' unique key. Readings
    of a session are thereby stored strictly in order and exactly once. (On SQLite writers are already
    serialised by BEGIN IMMEDIATE; the check is the same.)
    """
    if not rows:
        return True
    # A Core UPDATE on the table, built once (the ORM's bulk-update path, and rebuilding the statement
    # per batch, cost several times the statement itself).
    result = db.connection().execute(
        _advance_if_current(expected_revision is not None, expected_model_version_id is not None),
        {
            "b_id": session_id,
            "b_last": expected_last_seq,
            "b_revision": expected_revision,
            "b_model_version_id": expected_model_version_id,
            "b_new_last": rows[-1].seq,
            "b_added": len(rows),
            "b_first_time": first_time,
            "b_now": now,
        },
    )
    if getattr(result, "rowcount", 0) != 1:
        return False
    insert_rows(db, rows)
    return True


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


def open_session_ids(db: Session) -> list[str]:
    return list(db.scalars(select(SessionRow.id).where(SessionRow.status == "open")).all())


def open_sessions(db: Session) -> Sequence[SessionRow]:
    return db.scalars(
        select(SessionRow).where(SessionRow.status == "open").order_by(SessionRow.created_at)
    ).all()


def get_model_version(db: Session, version_id: str) -> ModelVersionRow | None:
    return db.get(ModelVersionRow, version_id)


def model_version_by_name(db: Session, version: str) -> ModelVersionRow | None:
    return db.scalar(select(ModelVersionRow).where(ModelVersionRow.version == version))


def add_model_version_once(db: Session, row: ModelVersionRow) -> ModelVersionRow:
    """Store ``row`` unless a version of that name exists; the stored row either way. Instances starting
    together on one database may both try to store the shipped version: the loser's INSERT does nothing
    (ON CONFLICT DO NOTHING, on PostgreSQL and SQLite alike) instead of failing the start-up."""
    dialect = db.get_bind().dialect.name
    insert: Any
    if dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    values = {c.key: getattr(row, c.key) for c in ModelVersionRow.__mapper__.column_attrs}
    db.execute(insert(ModelVersionRow).values(**values).on_conflict_do_nothing(index_elements=["version"]))
    stored = model_version_by_name(db, row.version)
    assert stored is not None
    return stored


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


def newest_reading_times(conn: Connection, session_id: str) -> tuple[int, datetime, datetime] | None:
    """(seq, time, received_at) of the session's newest stored reading (Core: the watchdog's check)."""
    query = (
        select(ReadingRow.seq, ReadingRow.time, ReadingRow.received_at)
        .where(ReadingRow.session_id == session_id)
        .order_by(ReadingRow.seq.desc())
        .limit(1)
    )
    row = conn.execute(query).first()
    return None if row is None else (int(row[0]), row[1], row[2])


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


def get_job(db: Session, job_id: str, *, for_update: bool = False) -> JobRow | None:
    """``for_update``: lock the row until the transaction ends (writers that read, then change a job,
    so a cancel and a claim on another thread or instance never overwrite each other)."""
    return db.get(JobRow, job_id, with_for_update=for_update or None, populate_existing=for_update)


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


def fail_interrupted_jobs(
    db: Session, now: datetime, reason: str, *, owner: str | None = None, lease_now: datetime | None = None
) -> list[str]:
    """Jobs PENDING or RUNNING when their process died: mark FAILED (their thread is gone).

    Without ``owner``: every active job (one instance). With ``owner``: the active jobs this instance held
    before its restart, those nobody holds, and those whose lease ran out before ``lease_now``; a job
    another live instance holds is left alone. Locked rows (being claimed right now) are skipped."""
    query = select(JobRow.id).where(JobRow.status.in_(ACTIVE_JOB_STATES))
    if owner is not None:
        query = query.where(
            or_(
                JobRow.claimed_by.is_(None),
                JobRow.claimed_by == owner,
                JobRow.lease_until.is_(None),
                JobRow.lease_until < (lease_now or now),
            )
        )
    ids = list(db.scalars(query.with_for_update(skip_locked=True)).all())
    if ids:
        db.execute(
            update(JobRow).where(JobRow.id.in_(ids)).values(status="FAILED", finished_at=now, error=reason)
        )
    return ids


def lease_now() -> datetime:
    """The lease clock: wall time (UTC), never a session's or a test's manual clock. Instances sharing a
    database need clocks in step (NTP) to well within a lease."""
    return datetime.now(UTC)


def lease_deadline(lease_s: float, now: datetime | None = None) -> datetime:
    return (now or lease_now()) + timedelta(seconds=lease_s)


def _claimable(owner: str, now: datetime) -> Any:
    """PENDING and reserved for ``owner`` or for nobody, or any active job whose lease ran out."""
    return or_(
        (JobRow.status == "PENDING") & (JobRow.claimed_by.is_(None) | (JobRow.claimed_by == owner)),
        JobRow.status.in_(ACTIVE_JOB_STATES) & JobRow.lease_until.is_not(None) & (JobRow.lease_until < now),
    )


def _take(row: JobRow, owner: str, now: datetime, lease_s: float, started_at: datetime | None) -> JobRow:
    row.status = "RUNNING"
    row.started_at = started_at or now
    row.claimed_by = owner
    row.lease_until = now + timedelta(seconds=lease_s)
    return row


def claim_job(
    db: Session,
    job_id: str,
    owner: str,
    now: datetime,
    lease_s: float,
    *,
    started_at: datetime | None = None,
) -> JobRow | None:
    """Claim one job for ``owner`` (PENDING -> RUNNING with a lease): the job row, or None if it is not
    claimable (cancelled, finished, or held by a live lease) or another transaction is claiming it now
    (``FOR UPDATE SKIP LOCKED``). ``now`` is the lease clock (wall time); ``started_at`` the job's."""
    query = select(JobRow).where(JobRow.id == job_id, _claimable(owner, now))
    row = db.scalar(query.with_for_update(skip_locked=True))
    return None if row is None else _take(row, owner, now, lease_s, started_at)


def claim_orphaned_job(
    db: Session, owner: str, now: datetime, lease_s: float, *, kind: str
) -> tuple[JobRow, str | None] | None:
    """The oldest active job whose holder's lease ran out before ``now`` (its instance died), claimed for
    ``owner``, with its previous holder; None if there is none. Jobs with a live lease, and rows another
    instance is claiming right now (``SKIP LOCKED``), are left alone."""
    query = (
        select(JobRow)
        .where(
            JobRow.kind == kind,
            JobRow.status.in_(ACTIVE_JOB_STATES),
            JobRow.lease_until.is_not(None),
            JobRow.lease_until < now,
        )
        .order_by(JobRow.created_at, JobRow.id)
        .limit(1)
        .with_for_update(skip_locked=True)
    )
    row = db.scalar(query)
    if row is None:
        return None
    previous = row.claimed_by
    return _take(row, owner, now, lease_s, None), previous


def claim_next_job(
    db: Session, owner: str, now: datetime, lease_s: float, *, kind: str | None = None
) -> JobRow | None:
    """The oldest claimable job, claimed for ``owner``; rows other instances are claiming are skipped,
    so concurrent claimers never wait for each other and never get the same job."""
    query = select(JobRow).where(_claimable(owner, now))
    if kind is not None:
        query = query.where(JobRow.kind == kind)
    query = query.order_by(JobRow.created_at, JobRow.id).limit(1).with_for_update(skip_locked=True)
    row = db.scalar(query)
    return None if row is None else _take(row, owner, now, lease_s, None)


def renew_leases(db: Session, owner: str, now: datetime, lease_s: float) -> int:
    """Extend the lease of every active job ``owner`` holds; the number renewed."""
    result = db.execute(
        update(JobRow)
        .where(JobRow.claimed_by == owner, JobRow.status.in_(ACTIVE_JOB_STATES))
        .values(lease_until=now + timedelta(seconds=lease_s)),
        execution_options={"synchronize_session": False},
    )
    return int(getattr(result, "rowcount", 0))


def renew_lease(db: Session, job_id: str, owner: str, now: datetime, lease_s: float) -> bool:
    """Extend one job's lease; False if ``owner`` no longer holds it (it ran out and was re-claimed)."""
    result = db.execute(
        update(JobRow)
        .where(JobRow.id == job_id, JobRow.claimed_by == owner, JobRow.status.in_(ACTIVE_JOB_STATES))
        .values(lease_until=now + timedelta(seconds=lease_s)),
        execution_options={"synchronize_session": False},
    )
    return int(getattr(result, "rowcount", 0)) == 1


def take_named_lease(db: Session, name: str, holder: str, now: datetime, lease_s: float) -> bool:
    """Hold (or renew) the lease ``name`` until now + lease_s if it is free, expired or already
    ``holder``'s; False while another holder's lease runs. One conditional UPDATE: the row's write lock
    orders concurrent takers, so at most one holds it at any time."""
    values = {"holder": holder, "expires_at": now + timedelta(seconds=lease_s)}
    result = db.execute(
        update(LeaseRow)
        .where(
            LeaseRow.name == name,
            or_(LeaseRow.holder == holder, LeaseRow.expires_at.is_(None), LeaseRow.expires_at < now),
        )
        .values(**values),
        execution_options={"synchronize_session": False},
    )
    if int(getattr(result, "rowcount", 0)) == 1:
        return True
    if db.get(LeaseRow, name) is not None:
        return False
    with db.begin_nested():  # first use of this lease name: whoever inserts first holds it
        db.add(LeaseRow(name=name, **values))
    return True


def release_named_lease(db: Session, name: str, holder: str) -> None:
    db.execute(
        update(LeaseRow)
        .where(LeaseRow.name == name, LeaseRow.holder == holder)
        .values(holder=None, expires_at=None),
        execution_options={"synchronize_session": False},
    )


# --- alarms ----------------------------------------------------------------------------------------


def sessions_with_unacknowledged(db: Session, level: str) -> set[str]:
    """Open sessions that have an unacknowledged alarm at ``level`` (the watchdog's escalation list)."""
    query = (
        select(AlarmRow.session_id)
        .join(SessionRow, SessionRow.id == AlarmRow.session_id)
        .where(AlarmRow.level == level, AlarmRow.acknowledged_at.is_(None), SessionRow.status == "open")
        .distinct()
    )
    return set(db.scalars(query).all())


def mark_escalated(db: Session, alarm_id: str, count: int) -> bool:
    """Record the ``count``-th re-notification of an alarm; False if it was recorded already (by another
    worker or instance, or before a hand-over of the watchdog): then it must not be sent again."""
    result = db.execute(
        update(AlarmRow)
        .where(AlarmRow.id == alarm_id, AlarmRow.escalations < count, AlarmRow.acknowledged_at.is_(None))
        .values(escalations=count),
        execution_options={"synchronize_session": False},
    )
    return int(getattr(result, "rowcount", 0)) == 1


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
