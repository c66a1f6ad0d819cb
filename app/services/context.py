"""Everything a service function needs, built once by the app's lifespan."""

from __future__ import annotations

from dataclasses import dataclass, field

from app.db.engine import Database
from app.runtime.broker import EventBroker
from app.runtime.clock import Clock
from app.runtime.jobs import JobRunner
from app.runtime.limits import Admission
from app.runtime.offload import ComputePool
from app.runtime.patient import PatientRuntime
from app.runtime.registry import Registry
from app.services.auth import TokenCache
from app.settings import Settings


@dataclass
class ServiceContext:
    settings: Settings
    db: Database
    registry: Registry
    compute: ComputePool
    jobs: JobRunner
    broker: EventBroker
    clock: Clock
    tokens: TokenCache = field(default_factory=TokenCache)
    admission: Admission | None = None  # None: no admission limits (service code used without the app)
    # this process holds the database's watchdog lease (app/services/watchdog.py)
    watchdog_owner: bool = False
    # the watchdog's copies of open sessions this process does not serve (not in the registry)
    watch_only: dict[str, PatientRuntime] = field(default_factory=dict)
