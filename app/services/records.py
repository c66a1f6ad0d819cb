"""Read paths and small writes: readings/recommendations pages, infusions, history export, audit, tokens."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

from app.db import repositories as repo
from app.db.tables import InfusionRow
from app.errors import Invalid, NotFound
from app.services import audit, serialize
from app.services.auth import (
    Principal,
    create_token,
    require_role,
    require_session_access,
    visible_session_ids,
)
from app.services.context import ServiceContext, new_id
from app.services.session_clock import session_now


def readings_page(
    ctx: ServiceContext, principal: Principal, session_id: str, since_seq: int, limit: int
) -> dict[str, Any]:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        rows = repo.readings_page(db, session_id, since_seq, limit)
    audit_read(ctx, principal, "readings.read", session_id, {"since_seq": since_seq, "count": len(rows)})
    items = [serialize.reading(r) for r in rows]
    return {"items": items, "next_since_seq": rows[-1].seq if len(rows) == limit else None}


def latest_recommendation(ctx: ServiceContext, principal: Principal, session_id: str) -> dict[str, Any]:
    from app.services.ingest import stale_check

    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
    runtime = ctx.registry.get(session_id)
    if runtime is not None:
        stale_check(ctx, runtime)  # serving an expired recommendation raises the stale alarm
    with ctx.db.read() as db:
        row = repo.latest_recommendation(db, session_id)
        if row is None:
            raise NotFound("no recommendation yet (warming up)")
        return serialize.recommendation(row, session_now(ctx, runtime))


def recommendations_page(
    ctx: ServiceContext, principal: Principal, session_id: str, since_seq: int, limit: int
) -> dict[str, Any]:
    now = session_now(ctx, ctx.registry.get(session_id))
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        rows = repo.recommendations_page(db, session_id, since_seq, limit)
    audit_read(
        ctx, principal, "recommendations.read", session_id, {"since_seq": since_seq, "count": len(rows)}
    )
    return {
        "items": [serialize.recommendation(r, now) for r in rows],
        "next_since_seq": rows[-1].after_seq if len(rows) == limit else None,
    }


def create_infusion(
    ctx: ServiceContext, principal: Principal, session_id: str, body: dict[str, Any]
) -> dict[str, Any]:
    from app.services.sessions import open_runtime_checked

    runtime = open_runtime_checked(ctx, principal, session_id, "admin", "clinician", "device")
    now = ctx.clock.now()
    started = body.get("started_at") or now
    if body["rate_ml_min"] > runtime.settings.u_max_ml_min:
        raise Invalid("rate_ml_min is above the session's u_max_ml_min", field="rate_ml_min")
    with runtime.lock, ctx.db.write() as db:
        rec_id = body.get("recommendation_id")
        if rec_id is not None:
            rec = repo.get_recommendation(db, rec_id)
            if rec is None or rec.session_id != session_id:
                raise NotFound(
                    f"recommendation {rec_id!r} not found in this session", field="recommendation_id"
                )
        row = InfusionRow(
            id=new_id("inf"),
            session_id=session_id,
            rate_ml_min=body["rate_ml_min"],
            started_at=started,
            by=body["by"],
            recommendation_id=rec_id,
            token_id=principal.token_id,
            created_at=now,
        )
        db.add(row)
        audit.record(
            db,
            principal,
            "infusion.create",
            at=now,
            session_id=session_id,
            model_version=runtime.model_version,
            details={
                "infusion_id": row.id,
                "rate_ml_min": row.rate_ml_min,
                "by": row.by,
                "recommendation_id": rec_id,
                "mode": runtime.mode.value,
            },
        )
        runtime.safety.record_enacted(row.rate_ml_min, started.timestamp())
        return serialize.infusion(row)


def audit_read(
    ctx: ServiceContext, principal: Principal, action: str, session_id: str, details: dict[str, Any]
) -> None:
    """Reads of patient data are audited too (who looked at which patient's record, and when)."""
    with ctx.db.write() as db:
        audit.record(db, principal, action, at=ctx.clock.now(), session_id=session_id, details=details)


def infusions_page(
    ctx: ServiceContext, principal: Principal, session_id: str, limit: int, offset: int
) -> dict[str, Any]:
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id)
        rows, total = repo.infusions_page(db, session_id, limit, offset)
        return {
            "items": [serialize.infusion(r) for r in rows],
            "total": total,
            "limit": limit,
            "offset": offset,
        }


def history(ctx: ServiceContext, principal: Principal, session_id: str) -> dict[str, Any]:
    from app.services import sessions

    now = session_now(ctx, ctx.registry.get(session_id))
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id, "admin", "clinician")
        data = repo.all_for_session(db, session_id)
        row = repo.get_session(db, session_id)
        assert row is not None
        versions = repo.session_model_versions(db, session_id, row.model_version_id)
    audit_read(ctx, principal, "history.read", session_id, {"readings": len(data["readings"])})
    return {
        "session": sessions.get(ctx, principal, session_id),
        "readings": [serialize.reading(r) for r in data["readings"]],
        "recommendations": [serialize.recommendation(r, now) for r in data["recommendations"]],
        "infusions": [serialize.infusion(r) for r in data["infusions"]],
        "jobs": [serialize.job(r) for r in data["jobs"]],
        "model_versions": [serialize.model_version(r) for r in versions],
        "alarms": [serialize.alarm(r) for r in data["alarms"]],
    }


CSV_SECTIONS = (
    ("reading", "readings"),
    ("recommendation", "recommendations"),
    ("infusion", "infusions"),
    ("job", "jobs"),
    ("model_version", "model_versions"),
    ("alarm", "alarms"),
)


def history_csv(export: dict[str, Any]) -> str:
    """One table: record_type + the union of every record's fields; nested values as JSON, floats by repr."""
    columns: list[str] = []
    for _, key in CSV_SECTIONS:
        for record in export[key]:
            for name in record:
                if name not in columns:
                    columns.append(name)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["record_type", *columns])
    for record_type, key in CSV_SECTIONS:
        for record in export[key]:
            writer.writerow([record_type, *(_cell(record.get(c), c in record) for c in columns)])
    return out.getvalue()


def _cell(value: Any, present: bool) -> str:
    if not present or value is None:
        return ""
    value = serialize.jsonable(value)
    if value is None:  # a non-finite float: written as null, like every other missing value
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"), allow_nan=False)
    if isinstance(value, str):
        return neutralise_formula(value)
    return str(value)


# A spreadsheet runs a cell starting with one of these as a formula (a device-supplied `by` could be
# "=HYPERLINK(...)"); text cells get a leading apostrophe, numbers (written above) stay numbers.
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def neutralise_formula(text: str) -> str:
    return "'" + text if text.startswith(_FORMULA_START) else text


def audit_page(
    ctx: ServiceContext, principal: Principal, session_id: str | None, before_id: int | None, limit: int
) -> dict[str, Any]:
    require_role(principal, "admin", "clinician")
    with ctx.db.read() as db:
        if session_id is not None:
            require_session_access(db, principal, session_id)
            scope: set[str] | None = {session_id}
        else:
            scope = visible_session_ids(db, principal)  # clinicians: their sessions only
        rows = repo.audit_page(db, session_ids=scope, before_id=before_id, limit=limit)
        items = [
            {
                "id": r.id,
                "at": r.at,
                "actor": r.actor,
                "action": r.action,
                "session_id": r.session_id,
                "model_version": r.model_version,
                "details": dict(r.details),
            }
            for r in rows
        ]
    return {"items": items, "next_before_id": items[-1]["id"] if len(items) == limit else None}


def token_create(ctx: ServiceContext, principal: Principal | None, body: dict[str, Any]) -> dict[str, Any]:
    if principal is not None:
        require_role(principal, "admin")
    now = ctx.clock.now()
    with ctx.db.write() as db:
        row, raw = create_token(
            db,
            role=body["role"],
            label=body.get("label", "unnamed"),
            session_id=body.get("session_id"),
            now=now,
            expires_at=body.get("expires_at"),
        )
        audit.record(
            db,
            principal,
            "token.create",
            at=now,
            session_id=row.session_id or body.get("session_id"),
            details={
                "token_id": row.id,
                "role": row.role,
                "label": row.label,
                "expires_at": serialize.jsonable(row.expires_at),
            },
        )
        return {**serialize.token(row), "token": raw}


def token_list(ctx: ServiceContext, principal: Principal) -> dict[str, Any]:
    require_role(principal, "admin")
    with ctx.db.read() as db:
        return {"items": [serialize.token(r) for r in repo.list_tokens(db)]}


def token_revoke(ctx: ServiceContext, principal: Principal, token_id: str) -> None:
    require_role(principal, "admin")
    now = ctx.clock.now()
    with ctx.db.write() as db:
        row = repo.token_by_id(db, token_id)
        if row is None:
            raise NotFound(f"token {token_id!r} not found", field="token_id")
        if row.revoked_at is None:
            row.revoked_at = now
            audit.record(db, principal, "token.revoke", at=now, details={"token_id": token_id})
    # Committed: from now on the token must be looked up again (and is refused).
    ctx.tokens.clear()


def grant(ctx: ServiceContext, principal: Principal, session_id: str, token_id: str) -> None:
    require_role(principal, "admin")
    now = ctx.clock.now()
    with ctx.db.write() as db:
        require_session_access(db, principal, session_id)
        row = repo.token_by_id(db, token_id)
        if row is None or row.revoked_at is not None:
            raise NotFound(f"token {token_id!r} not found", field="token_id")
        if row.role != "clinician":
            raise Invalid("only clinician tokens are granted sessions", field="token_id")
        repo.add_grant(db, token_id, session_id)
        audit.record(
            db, principal, "token.grant", at=now, session_id=session_id, details={"token_id": token_id}
        )


def bootstrap_admin(ctx: ServiceContext) -> str | None:
    """First start of a fresh database: create an admin token, write it 0600 into the data dir; return its path.

    Only when no admin token ever existed: revoking every admin token is a decision that a restart must
    not undo (the revoked rows stay in the table and record that the bootstrap happened)."""
    import os

    with ctx.db.read() as db:
        if repo.admin_token_ever_existed(db):
            return None
    created = token_create(ctx, None, {"role": "admin", "label": "bootstrap admin"})
    path = ctx.settings.admin_token_file
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(created["token"] + "\n")
    os.chmod(path, 0o600)
    return str(path)
