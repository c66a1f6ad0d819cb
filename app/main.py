"""create_app(settings): the FastAPI application with a lifespan that builds engine, registry, job runner."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from anyio import to_thread
from fastapi import FastAPI

from app.api import alarms, audit, dashboard, fhir, health, jobs, openapi, readings, sessions, stream, tokens
from app.api import errors as api_errors
from app.api import metrics as metrics_api
from app.db.engine import Database, make_engine
from app.db.migrate import upgrade
from app.observability import metrics
from app.observability.logs import RequestLog
from app.runtime.broker import EventBroker
from app.runtime.clock import Clock, SystemClock
from app.runtime.jobs import JobRunner
from app.runtime.leases import keep_job_leases
from app.runtime.limits import Admission
from app.runtime.offload import ComputePool
from app.runtime.registry import Registry
from app.services import finetune, ingest
from app.services import sessions as session_service
from app.services import tokens as token_service
from app.services.context import ServiceContext
from app.settings import Settings

log = logging.getLogger("app")

DESCRIPTION = """Decision support for closed-loop fluid resuscitation: stream MAP readings, receive a
recommended infusion rate from a chance-constrained sRBF-MPC on a per-patient UVAE-SSM, with the
uncertainty margin, the reasons and the safety layer's caps and alarms. See docs/API.md."""


def build_context(settings: Settings, clock: Clock, *, migrate: bool = True) -> ServiceContext:
    """``migrate``: bring the database to head first (embedded use and tests; `serve` has done it)."""
    import torch

    from models.ssm.checkpoints import load_uvae_ssm

    torch.set_num_threads(settings.torch_threads)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    url = settings.resolved_database_url()
    if migrate:
        upgrade(url)
    db = Database(
        make_engine(
            url,
            busy_timeout_ms=settings.sqlite_busy_timeout_ms,
            pool_size=settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
        )
    )
    model, card = load_uvae_ssm(settings.checkpoint_path)
    registry = Registry(
        model,
        card.version,
        absolute_u_max_ml_min=settings.absolute_max_rate_ml_min,
        future_tolerance_s=settings.future_tolerance_s,
    )
    return ServiceContext(
        settings=settings,
        db=db,
        registry=registry,
        compute=ComputePool(settings.compute_workers, settings.torch_threads),
        jobs=JobRunner(settings.job_workers, settings.job_queue_max),
        broker=_broker(settings, url),
        clock=clock,
        admission=Admission(settings),
    )


def _broker(settings: Settings, url: str) -> EventBroker:
    if settings.ws_fanout == "local":
        return EventBroker()
    from app.runtime.pg_broker import PostgresBroker  # RDSS_WS_FANOUT=postgres: frames cross instances

    broker = PostgresBroker(url)
    broker.start()
    return broker


def start(ctx: ServiceContext) -> None:
    """Recover after a restart: fail interrupted jobs, restore open sessions, bootstrap the admin token."""
    failed = finetune.fail_interrupted(ctx)
    if failed:
        log.warning("marked %d interrupted job(s) FAILED: %s", len(failed), ", ".join(failed))
    session_service.ensure_base_version(ctx)
    restored = session_service.restore_all(ctx)
    log.info("serving %s; %d open session(s) restored", ctx.registry.base_version, restored)
    if ctx.settings.bootstrap_admin_token:
        path = token_service.bootstrap_admin(ctx)
        if path:
            log.warning("created the first admin token; it is in %s (mode 0600)", path)


def watch_once(ctx: ServiceContext) -> None:
    """One watchdog pass: the stale-data alarm for every stopped stream, due escalations."""
    for runtime in ctx.registry.all():
        try:
            ingest.stale_check(ctx, runtime)
        except Exception:
            log.exception("stale check failed for %s", runtime.session_id)


async def _watchdog(ctx: ServiceContext) -> None:
    """``watch_once`` every RDSS_WATCHDOG_PERIOD_S (real time), off the event loop."""
    while True:
        await asyncio.sleep(ctx.settings.watchdog_period_s)
        await to_thread.run_sync(watch_once, ctx)


def create_app(
    settings: Settings | None = None, *, clock: Clock | None = None, migrate: bool = True
) -> FastAPI:
    """``migrate=False``: the caller has brought the database to head (``python -m app serve``)."""
    settings = settings or Settings()
    clock = clock or SystemClock()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx = await to_thread.run_sync(lambda: build_context(settings, clock, migrate=migrate))
        await to_thread.run_sync(start, ctx)
        app.state.ctx = ctx  # read through app.api.deps.service_context (typed)
        metrics.LIVE.track(ctx)
        watchdog = asyncio.create_task(_watchdog(ctx))
        leases = asyncio.create_task(keep_job_leases(ctx))
        try:
            yield
        finally:
            for task in (watchdog, leases):
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            metrics.LIVE.untrack(ctx)
            await to_thread.run_sync(_stop, ctx)

    app = FastAPI(
        title="Resuscitation decision-support service",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        default_response_class=api_errors.SafeJSONResponse,
    )
    app.state.settings = settings
    api_errors.install(app)
    app.add_middleware(api_errors.BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestLog)  # outermost: times and logs everything, 413s included
    for router in (
        health.router,
        sessions.router,
        readings.router,
        jobs.router,
        alarms.router,
        audit.router,
        tokens.router,
        stream.router,
        metrics_api.router,
        fhir.router,
    ):
        app.include_router(router)
    dashboard.install(app)
    openapi.install(app)
    return app


def _stop(ctx: ServiceContext) -> None:
    close_broker = getattr(ctx.broker, "close", None)
    if close_broker is not None:
        close_broker()
    ctx.jobs.shutdown()
    ctx.compute.shutdown()
    ctx.db.dispose()
