"""Tokens: create (shown once, stored hashed), list, revoke, grant a clinician a session, the first
admin token of a fresh database, and the audited use of a token."""

from __future__ import annotations

import os
import secrets
from datetime import datetime
from pathlib import Path

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.engine import Database
from app.db.tables import TokenRow
from app.errors import Invalid, NotFound
from app.ids import new_id
from app.schemas.admin import TokenCreate, TokenCreated, TokenList, TokenOut
from app.schemas.enums import ROLES, Role
from app.services import audit
from app.services.auth import Principal, authenticate_cached, hash_token, require_role, require_session_access
from app.services.context import ServiceContext
from app.settings import Settings

TOKENS_REVOKED = "tokens.revoked"  # the signal to sibling workers: clear the token cache


def principal_from_token(ctx: ServiceContext, raw: str | None) -> Principal:
    """The token's principal (401 if unknown, revoked or expired); its first use is audited."""
    principal = authenticate_cached(ctx.tokens, ctx.db.read, raw, ctx.clock.now())
    if ctx.tokens.first_use(principal.token_id):  # once per token per process: not every request
        with ctx.db.write() as db:
            audit.record(db, principal, "token.use", at=ctx.clock.now(), session_id=principal.session_id)
    return principal


def create_token(
    db: Session,
    *,
    role: Role,
    label: str,
    session_id: str | None,
    now: datetime,
    expires_at: datetime | None = None,
) -> tuple[TokenRow, str]:
    if role not in ROLES:
        raise Invalid(f"role must be one of {', '.join(ROLES)}", field="role")
    if expires_at is not None and expires_at <= now:
        raise Invalid("expires_at must be in the future", field="expires_at")
    if role == "device":
        if not session_id:
            raise Invalid("a device token needs the session it is bound to", field="session_id")
        if repo.get_session(db, session_id) is None:
            raise NotFound(f"session {session_id!r} not found", field="session_id")
    elif session_id is not None and role == "admin":
        raise Invalid("admin tokens are not bound to a session", field="session_id")
    raw = secrets.token_urlsafe(32)
    row = TokenRow(
        id=new_id("tok"),
        token_hash=hash_token(raw),
        role=role,
        label=label,
        session_id=session_id if role == "device" else None,
        created_at=now,
        expires_at=expires_at,
    )
    db.add(row)
    db.flush()
    if role == "clinician" and session_id is not None:
        if repo.get_session(db, session_id) is None:
            raise NotFound(f"session {session_id!r} not found", field="session_id")
        repo.add_grant(db, row.id, session_id)
    return row, raw


def create(ctx: ServiceContext, principal: Principal | None, body: TokenCreate) -> TokenCreated:
    """``principal`` None: the service itself (the bootstrap admin token)."""
    if principal is not None:
        require_role(principal, "admin")
    return _create_in(ctx.db, principal, body, ctx.clock.now())


def _create_in(
    database: Database, principal: Principal | None, body: TokenCreate, now: datetime
) -> TokenCreated:
    with database.write() as db:
        row, raw = create_token(
            db,
            role=body.role,
            label=body.label,
            session_id=body.session_id,
            now=now,
            expires_at=body.expires_at,
        )
        audit.record(
            db,
            principal,
            "token.create",
            at=now,
            session_id=row.session_id or body.session_id,
            details={
                "token_id": row.id,
                "role": row.role,
                "label": row.label,
                "expires_at": TokenOut.model_validate(row).model_dump(mode="json")["expires_at"],
            },
        )
        return TokenCreated.of(row, token=raw)


def list_all(ctx: ServiceContext, principal: Principal) -> TokenList:
    require_role(principal, "admin")
    with ctx.db.read() as db:
        return TokenList(items=[TokenOut.model_validate(r) for r in repo.list_tokens(db)])


def revoke(ctx: ServiceContext, principal: Principal, token_id: str) -> None:
    require_role(principal, "admin")
    now = ctx.clock.now()
    with ctx.db.write() as db:
        row = repo.token_by_id(db, token_id)
        if row is None:
            raise NotFound(f"token {token_id!r} not found", field="token_id")
        if row.revoked_at is None:
            row.revoked_at = now
            audit.record(db, principal, "token.revoke", at=now, details={"token_id": token_id})
    # Committed: from now on the token must be looked up again (and is refused), by the sibling workers too.
    ctx.tokens.clear()
    ctx.broker.signal_siblings(TOKENS_REVOKED)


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


def bootstrap_admin(ctx: ServiceContext) -> Path | None:
    return bootstrap_admin_in(ctx.db, ctx.settings, ctx.clock.now())


def bootstrap_admin_in(database: Database, settings: Settings, now: datetime) -> Path | None:
    """First start of a fresh database: create an admin token, write it 0600 into the data dir; return its path.

    Only when no admin token ever existed: revoking every admin token is a decision that a restart must
    not undo (the revoked rows stay in the table and record that the bootstrap happened). Runs once per
    start, before `serve`'s workers (app.main.prepare)."""
    with database.read() as db:
        if repo.admin_token_ever_existed(db):
            return None
    created = _create_in(database, None, TokenCreate(role="admin", label="bootstrap admin"), now)
    path = settings.admin_token_file
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(created.token + "\n")
    os.chmod(path, 0o600)
    return path
