"""Alarms: store the safety layer's AlarmSpecs, push them (unless silenced), acknowledge with who and silence."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.tables import AlarmRow
from app.ids import new_id
from app.observability import metrics
from app.runtime.patient import PatientRuntime
from app.schemas.admin import AlarmAck, AlarmOut, AlarmPage
from app.schemas.stream import Escalation, StaleFallback
from app.services import audit, frames
from app.services.auth import Principal, require_role, require_session_access, visible
from app.services.context import ServiceContext
from models.safety.codes import EPISODE_ALARM_TYPES

# Events are stored every time; signal conditions (stale data, artefacts, ...) are stored once until a
# clinician acknowledges them, so a flickering signal does not bury the bedside in copies. Patient
# alarms (low MAP, predicted breach, profound hypotension) come from the safety layer once per episode
# (it keeps an episode open while MAP hovers at the floor and closes it after a clear period), so every
# one is a new episode and is stored and notified even while an older one is unacknowledged.
EVENT_ALARM_TYPES = frozenset({"fine_tune_rejected"})
EPISODE_TYPES = frozenset(t.value for t in EPISODE_ALARM_TYPES)
LEVEL_RANK = {"info": 0, "warning": 1, "urgent": 2}


def _value(field: Any) -> str:
    return str(field.value if hasattr(field, "value") else field)


def already_raised(db: Session, session_id: str, alarm_type: str, level: str) -> bool:
    """True while an unacknowledged alarm of this condition type, at this level or higher, is open."""
    if alarm_type in EVENT_ALARM_TYPES or alarm_type in EPISODE_TYPES:
        return False
    open_levels = repo.unacknowledged_alarm_levels(db, session_id, alarm_type)
    return any(LEVEL_RANK.get(lvl, 0) >= LEVEL_RANK.get(level, 0) for lvl in open_levels)


def store_specs(db: Session, session_id: str, specs: Any, now: datetime) -> list[tuple[AlarmRow, bool]]:
    """Insert one row per new AlarmSpec; returns (row, push?) with push False while the type is silenced.

    A condition already raised and not yet acknowledged is not stored again (see EVENT_ALARM_TYPES).
    """
    stored = []
    for spec in specs:
        alarm_type, level = _value(spec.type), _value(spec.level)
        if already_raised(db, session_id, alarm_type, level):
            continue
        row = AlarmRow(
            id=new_id("alm"),
            session_id=session_id,
            type=alarm_type,
            level=level,
            message=spec.message,
            after_seq=spec.seq,
            created_at=now,
        )
        db.add(row)
        db.flush()  # visible to already_raised for the next spec of this batch
        push = repo.silenced_until(db, session_id, row.type, now) is None
        stored.append((row, push))
    return stored


def publish(
    ctx: ServiceContext, stored: list[tuple[AlarmRow, bool]], fallback: StaleFallback | None = None
) -> None:
    metrics.observe_alarms([(row.type, row.level) for row, _ in stored])  # stored = committed by now
    for row, push in stored:
        if push:
            ctx.broker.publish(row.session_id, frames.alarm(row, fallback=fallback))


def note_stored(runtime: PatientRuntime, stored: list[tuple[AlarmRow, bool]]) -> None:
    """Remember that the watchdog has urgent alarms to escalate (saves it a query per second)."""
    if any(row.level == "urgent" for row, _ in stored):
        runtime.urgent_open = True
        runtime.next_escalation_check_s = 0.0


def escalate_due(ctx: ServiceContext, runtime: PatientRuntime, now: datetime) -> None:
    """Re-notify each unacknowledged urgent alarm after every ``safety.escalate_after_min`` (session
    setting): an audit entry ``alarm.escalate`` and an alarm frame with ``escalation`` on the stream.

    Runs on the server clock (people answer alarms in real time, whatever clock the readings run on).
    Silenced types are escalated in the audit log but not pushed, like any alarm.
    """
    if not runtime.urgent_open or now.timestamp() < runtime.next_escalation_check_s:
        return
    interval_s = 60.0 * runtime.settings.safety.escalate_after_min
    with ctx.db.read() as db:
        rows = repo.unacknowledged_alarms(db, runtime.session_id, "urgent")
    if not rows:
        runtime.urgent_open = False
        return
    due = []
    until_next_s = math.inf
    for row in rows:
        waited_s = (now - row.created_at).total_seconds()
        count = math.floor(waited_s / interval_s) if interval_s > 0 else 0
        if count > row.escalations:
            due.append((row, count, waited_s))
        if interval_s > 0:
            until_next_s = min(until_next_s, (max(count, row.escalations) + 1) * interval_s - waited_s)
    # No query until the first of these alarms is next due (the watchdog ticks every second, for every
    # session). An alarm raised later, here or elsewhere, is first due one interval after it was
    # raised, never before this (every known one is due again within one interval): nothing is late.
    runtime.next_escalation_check_s = now.timestamp() + until_next_s
    if not due:
        return

    def escalate(db: Session) -> list[tuple[AlarmRow, bool, Escalation]]:
        pushes = []
        for row, count, waited_s in due:
            # The count is stored with the alarm: another worker or instance (or this watchdog's previous
            # owner) that sent this escalation already makes this a no-op, so each goes out once.
            if not repo.mark_escalated(db, row.id, count):
                continue
            escalation = Escalation(count=count, unacknowledged_s=round(waited_s, 1))
            details = {
                "alarm_id": row.id,
                "type": row.type,
                "escalation": count,
                "unacknowledged_s": escalation.unacknowledged_s,
            }
            audit.record(
                db,
                None,
                "alarm.escalate",
                at=now,
                session_id=row.session_id,
                model_version=runtime.model_version,
                details=details,
            )
            push = repo.silenced_until(db, row.session_id, row.type, now) is None
            pushes.append((row, push, escalation))
        return pushes

    # Grouped with the ingest's commits: a ward whose alarms came due together (a mass-casualty
    # simulation) shares their fsyncs instead of queueing a transaction per session ahead of them.
    pushes = ctx.db.write_grouped(escalate)
    for row, push, escalation in pushes:
        if push:
            ctx.broker.publish(row.session_id, frames.alarm(row, escalation=escalation))


def list_page(
    ctx: ServiceContext, principal: Principal, session_id: str, *, active_only: bool, limit: int, offset: int
) -> AlarmPage:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        rows, total = repo.alarms_page(db, session_id, active_only=active_only, limit=limit, offset=offset)
        return AlarmPage(items=[AlarmOut.from_row(r) for r in rows], total=total, limit=limit, offset=offset)


def acknowledge(ctx: ServiceContext, principal: Principal, alarm_id: str, body: AlarmAck) -> AlarmOut:
    now = ctx.clock.now()
    with ctx.db.write() as db:
        row = visible(db, principal, repo.get_alarm(db, alarm_id), "alarm", alarm_id)
        require_role(principal, "admin", "clinician")
        row.acknowledged_by = body.by
        row.acknowledged_at = now
        silence = float(body.silence_min)
        row.silenced_until = now + timedelta(minutes=silence) if silence > 0 else None
        runtime = ctx.registry.get(row.session_id)
        audit.record(
            db,
            principal,
            "alarm.ack",
            at=now,
            session_id=row.session_id,
            model_version=runtime.model_version if runtime else None,
            details={"alarm_id": row.id, "type": row.type, "by": body.by, "silence_min": silence},
        )
        return AlarmOut.from_row(row)


def utc_from_s(seconds: float) -> datetime:
    return datetime.fromtimestamp(seconds, tz=UTC)
