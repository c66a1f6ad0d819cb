"""Job leases: while this instance has fine-tune jobs queued or running, renew their leases in the
database every third of ``RDSS_JOB_LEASE_S``. A job whose lease runs out belongs to a dead instance:
every instance's keeper looks for such jobs in the same period and runs them
(``app.services.finetune.adopt_orphans``), and start-up fails the ones it held itself."""

from __future__ import annotations

import asyncio
import logging
from typing import TYPE_CHECKING

from anyio import to_thread

from app.db import repositories as repo

if TYPE_CHECKING:
    from app.services.context import ServiceContext

log = logging.getLogger(__name__)


def renew_once(ctx: ServiceContext) -> int:
    """Renew every active job lease of this instance (one UPDATE); the number renewed."""
    with ctx.db.write() as db:
        return repo.renew_leases(db, ctx.settings.instance_id, repo.lease_now(), ctx.settings.job_lease_s)


async def keep_job_leases(ctx: ServiceContext) -> None:
    """Every third of the lease: renew this instance's leases, then adopt the jobs of dead instances."""
    from app.services.finetune import adopt_orphans

    period = ctx.settings.job_lease_s / 3.0
    while True:
        await asyncio.sleep(period)
        if ctx.jobs.queued() + ctx.jobs.running() > 0:  # nothing held: no write
            try:
                await to_thread.run_sync(renew_once, ctx)
            except Exception:  # the next period tries again; a lease is three periods long
                log.exception("renewing job leases failed")
        try:
            await to_thread.run_sync(adopt_orphans, ctx)
        except Exception:
            log.exception("adopting orphaned jobs failed")
