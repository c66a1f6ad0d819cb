"""Now on a session's clock: the server's, or for a readings-clock session its readings' own times."""

from __future__ import annotations

from datetime import UTC, datetime

from app.runtime.patient import PatientRuntime
from app.services.context import ServiceContext


def session_now(ctx: ServiceContext, runtime: PatientRuntime | None) -> datetime:
    server_now = ctx.clock.now()
    if runtime is None or not runtime.settings.readings_clock:
        return server_now
    return datetime.fromtimestamp(runtime.session_now_s(server_now.timestamp()), tz=UTC)
