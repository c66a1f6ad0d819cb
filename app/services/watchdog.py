"""One watchdog per database: the process holding the ``watchdog`` lease row runs the stale-stream and
escalation pass, whatever the number of workers (`serve --workers N`) and instances on the database.

Every process tries each tick (one conditional UPDATE, ``repositories.take_named_lease``); the holder
renews, the others find it held. A holder that dies is replaced once its lease ran out (a few ticks); one
that stops releases it. The escalation count is stored per alarm besides (``repositories.mark_escalated``),
so even two passes at a hand-over send each re-notification once.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

from app.db import repositories as repo
from app.errors import NotReady
from app.observability import metrics
from app.runtime.patient import PatientRuntime
from app.services import cache
from app.services.context import ServiceContext

log = logging.getLogger(__name__)

LEASE = "watchdog"
MIN_LEASE_S = 5.0


def lease_s(ctx: ServiceContext) -> float:
    """Three ticks, at least 5 s: a slow tick does not hand the watchdog over."""
    return max(MIN_LEASE_S, 3.0 * ctx.settings.watchdog_period_s)


def hold(ctx: ServiceContext) -> bool:
    """Take or renew the watchdog lease for this process; whether it holds it now."""
    with ctx.db.write() as db:
        held = repo.take_named_lease(db, LEASE, ctx.settings.instance_id, repo.lease_now(), lease_s(ctx))
    if held and not ctx.watchdog_owner:
        log.info("%s runs the watchdog of this database", ctx.settings.instance_id)
    ctx.watchdog_owner = held
    return held


def release(ctx: ServiceContext) -> None:
    with ctx.db.write() as db:
        repo.release_named_lease(db, LEASE, ctx.settings.instance_id)
    ctx.watchdog_owner = False


def watched(ctx: ServiceContext) -> Iterator[tuple[PatientRuntime, bool]]:
    """Every open session of the database as a runtime of this process, with whether it has
    unacknowledged urgent alarms. A session this process does not serve (its readings arrive through
    another worker or instance) is watched on a private copy, kept out of the request path's cache."""
    with ctx.db.read() as db:
        open_ids = repo.open_session_ids(db)
        urgent = repo.sessions_with_unacknowledged(db, "urgent")
    for gone in set(ctx.watch_only) - set(open_ids):
        del ctx.watch_only[gone]
    for session_id in open_ids:
        runtime = ctx.registry.get(session_id)
        if runtime is not None:
            ctx.watch_only.pop(session_id, None)
        else:
            runtime = ctx.watch_only.get(session_id) or _load_private(ctx, session_id)
        if runtime is not None:
            yield runtime, session_id in urgent


def _load_private(ctx: ServiceContext, session_id: str) -> PatientRuntime | None:
    if session_id in ctx.registry.quarantined:
        return None
    try:
        with ctx.db.read() as db:
            row = repo.get_session(db, session_id)
            if row is None or row.status != "open":
                return None
            snap = cache.snapshot(db, row)
        runtime = cache.make(ctx, snap)
    except NotReady:
        return None  # quarantined (logged and audited by make)
    except Exception:
        log.exception("watchdog could not load session %s", session_id)
        return None
    ctx.watch_only[session_id] = runtime
    metrics.RUNTIME_LOADS.labels("watchdog").inc()
    return runtime
