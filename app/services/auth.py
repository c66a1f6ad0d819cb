"""Bearer tokens: generated at random, stored as SHA-256, compared in constant time; object-level access."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.tables import TokenRow
from app.errors import Forbidden, Invalid, NotFound, Unauthorized
from app.services.context import new_id

ROLES = ("admin", "clinician", "device")


@dataclass(frozen=True)
class Principal:
    token_id: str
    role: str
    label: str
    session_id: str | None  # the device's bound session
    expires_at: datetime | None = None

    def expired(self, now: datetime) -> bool:
        return self.expires_at is not None and now >= self.expires_at

    @property
    def actor(self) -> str:
        return f"token:{self.token_id} ({self.role}, {self.label})"

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"


def hash_token(raw: str) -> str:
    return hashlib.sha256(raw.encode("utf-8")).hexdigest()


def authenticate(db: Session, raw: str | None, now: datetime | None = None) -> Principal:
    if not raw:
        raise Unauthorized("missing bearer token")
    digest = hash_token(raw)
    row = repo.token_by_hash(db, digest)
    # The lookup is by digest; the final comparison is constant-time on the stored digest.
    if row is None or not hmac.compare_digest(row.token_hash, digest) or row.revoked_at is not None:
        raise Unauthorized("invalid or revoked token")
    principal = Principal(
        token_id=row.id, role=row.role, label=row.label, session_id=row.session_id, expires_at=row.expires_at
    )
    if now is not None and principal.expired(now):
        raise Unauthorized("token expired")
    return principal


class TokenCache:
    """Valid tokens already authenticated by this process: digest -> Principal.

    Saves a database read per request. Only this process revokes tokens (POST .../revoke), and it
    clears the cache after the revocation commits; unknown or revoked tokens are never cached.
    """

    MAX_ENTRIES = 10_000

    def __init__(self) -> None:
        self._by_digest: dict[str, Principal] = {}
        self._lock = threading.Lock()

    def get(self, digest: str) -> Principal | None:
        with self._lock:
            return self._by_digest.get(digest)

    def put(self, digest: str, principal: Principal) -> None:
        with self._lock:
            if len(self._by_digest) >= self.MAX_ENTRIES:
                self._by_digest.clear()
            self._by_digest[digest] = principal

    def clear(self) -> None:
        with self._lock:
            self._by_digest.clear()


def authenticate_cached(
    cache: TokenCache, db_read: Any, raw: str | None, now: datetime | None = None
) -> Principal:
    """``authenticate`` with the cache in front; ``db_read`` opens a read transaction on a miss.

    Expiry is checked on every call (a cached principal carries its expiry), not only on a miss."""
    if not raw:
        raise Unauthorized("missing bearer token")
    digest = hash_token(raw)
    principal = cache.get(digest)
    if principal is None:
        with db_read() as db:
            principal = authenticate(db, raw)
        cache.put(digest, principal)
    if now is not None and principal.expired(now):
        raise Unauthorized("token expired")
    return principal


def require_role(principal: Principal, *roles: str) -> None:
    if principal.role not in roles:
        raise Forbidden(f"role {principal.role!r} may not do this (needs {' or '.join(roles)})")


def can_see(db: Session, principal: Principal, session_id: str) -> bool:
    if principal.role == "admin":
        return True
    if principal.role == "device":
        return principal.session_id == session_id
    return repo.is_granted(db, principal.token_id, session_id)


def visible_session_ids(db: Session, principal: Principal) -> set[str] | None:
    """None = all sessions (admin)."""
    if principal.role == "admin":
        return None
    if principal.role == "device":
        return {principal.session_id} if principal.session_id else set()
    return repo.granted_session_ids(db, principal.token_id)


def require_session_access(db: Session, principal: Principal, session_id: str, *roles: str) -> None:
    """404 for a session the token cannot see (existence is not leaked), then 403 for a role not allowed."""
    if repo.get_session(db, session_id) is None or not can_see(db, principal, session_id):
        raise NotFound(f"session {session_id!r} not found", field="session_id")
    if roles:
        require_role(principal, *roles)


def create_token(
    db: Session,
    *,
    role: str,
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
