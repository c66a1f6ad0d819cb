"""Everything a service function needs, built once by the app's lifespan."""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from app.db.engine import Database
from app.runtime.broker import EventBroker
from app.runtime.clock import Clock
from app.runtime.jobs import JobRunner
from app.runtime.limits import Admission
from app.runtime.offload import ComputePool
from app.runtime.registry import Registry
from app.settings import Settings

if TYPE_CHECKING:
    from app.services.auth import TokenCache


def _token_cache() -> TokenCache:
    from app.services.auth import TokenCache  # auth imports this module (new_id)

    return TokenCache()


@dataclass
class ServiceContext:
    settings: Settings
    db: Database
    registry: Registry
    compute: ComputePool
    jobs: JobRunner
    broker: EventBroker
    clock: Clock
    tokens: TokenCache = field(default_factory=_token_cache)
    admission: Admission | None = None  # None: no admission limits (service code used without the app)


_id_lock = threading.Lock()
_last_us = 0


def new_id(prefix: str) -> str:
    """Sortable ids: microseconds since the epoch (strictly increasing in this process) + randomness."""
    global _last_us
    with _id_lock:
        _last_us = max(_last_us + 1, time.time_ns() // 1000)
        stamp = _last_us
    return f"{prefix}_{stamp:014x}{uuid.uuid4().hex[:8]}"
