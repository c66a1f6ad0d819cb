"""Everything a service function needs, built once by the app's lifespan."""

from __future__ import annotations

import uuid
from dataclasses import dataclass

from app.db.engine import Database
from app.runtime.broker import EventBroker
from app.runtime.clock import Clock
from app.runtime.jobs import JobRunner
from app.runtime.offload import ComputePool
from app.runtime.registry import Registry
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


def new_id(prefix: str) -> str:
    return f"{prefix}_{uuid.uuid4().hex[:20]}"
