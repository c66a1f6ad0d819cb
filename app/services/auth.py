"""Authentication (bearer tokens stored as SHA-256, compared in constant time, cached) and object-level
access. Creating, listing and revoking tokens: ``app.services.tokens``."""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol, TypeVar, cast

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.errors import Forbidden, NotFound, Unauthorized
from app.schemas.enums import Role


@dataclass(frozen=True)
class Principal:
    token_id: str
    role: Role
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
        token_id=row.id,
        role=cast(Role, row.role),  # create_token stores only ROLES
        label=row.label,
        session_id=row.session_id,
        expires_at=row.expires_at,
    )
    if now is not None and principal.expired(now):
        raise Unauthorized("token expired")
    return principal


class TokenCache:
    """Valid tokens already authenticated by this process: digest -> Principal.

    Saves a database read per request. The process that revokes a token (POST .../revoke) clears its
    cache after the revocation commits and tells its sibling workers, which clear theirs
    (``EventBroker.signal_siblings``); an entry is also read again after ``MAX_AGE_S``, so a revocation
    on another instance of the database (or a lost signal) holds within that time. Unknown or revoked
    tokens are never cached. It also remembers which tokens this process has seen in use (their first
    use is audited, not every one).
    """

    MAX_ENTRIES = 10_000
    MAX_AGE_S = 30.0

    def __init__(self) -> None:
        self._by_digest: dict[str, tuple[Principal, float]] = {}
        self._used: set[str] = set()
        self._lock = threading.Lock()

    def get(self, digest: str) -> Principal | None:
        with self._lock:
            entry = self._by_digest.get(digest)
        if entry is None or time.monotonic() - entry[1] > self.MAX_AGE_S:
            return None
        return entry[0]

    def put(self, digest: str, principal: Principal) -> None:
        with self._lock:
            if len(self._by_digest) >= self.MAX_ENTRIES:
                self._by_digest.clear()
            self._by_digest[digest] = (principal, time.monotonic())

    def clear(self) -> None:
        """Forget the authenticated tokens (after a revocation); their first use stays recorded."""
        with self._lock:
            self._by_digest.clear()

    def first_use(self, token_id: str) -> bool:
        """True the first time this process sees ``token_id`` in use."""
        with self._lock:
            if token_id in self._used:
                return False
            self._used.add(token_id)
            return True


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


def require_role(principal: Principal, *roles: Role) -> None:
    if principal.role not in roles:
        raise Forbidden(f"role {principal.role!r} may not do this (needs {' or '.join(roles)})")


def can_see(db: Session, principal: Principal, session_id: str) -> bool:
    if principal.role == "admin":
        return True
    if principal.role == "device":
        return principal.session_id == session_id
    return repo.is_granted(db, principal.token_id, session_id)


class _OfSession(Protocol):
    @property
    def session_id(self) -> str: ...


Row = TypeVar("Row", bound=_OfSession)


def visible(db: Session, principal: Principal, row: Row | None, kind: str, object_id: str) -> Row:
    """``row`` (a job, an alarm) if the token may see its session; else 404, as for a missing one."""
    if row is None or not can_see(db, principal, row.session_id):
        raise NotFound(f"{kind} {object_id!r} not found", field=f"{kind}_id")
    return row


def visible_session_ids(db: Session, principal: Principal) -> set[str] | None:
    """None = all sessions (admin)."""
    if principal.role == "admin":
        return None
    if principal.role == "device":
        return {principal.session_id} if principal.session_id else set()
    return repo.granted_session_ids(db, principal.token_id)


def require_session_access(db: Session, principal: Principal, session_id: str, *roles: Role) -> None:
    """404 for a session the token cannot see (existence is not leaked), then 403 for a role not allowed."""
    if repo.get_session(db, session_id) is None or not can_see(db, principal, session_id):
        raise NotFound(f"session {session_id!r} not found", field="session_id")
    if roles:
        require_role(principal, *roles)
