"""create_app(settings): the FastAPI application with a lifespan that builds engine, registry, job runner."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
from collections.abc import AsyncIterator
from pathlib import Path

from anyio import to_thread
from fastapi import FastAPI

from app.api import alarms, audit, dashboard, fhir, health, jobs, openapi, readings, sessions, stream, tokens
from app.api import errors as api_errors
from app.api import metrics as metrics_api
from app.db.engine import Database, make_engine
from app.db.migrate import upgrade
from app.observability import metrics
from app.observability.logs import RequestLog
from app.runtime import heap
from app.runtime.broker import EventBroker
from app.runtime.clock import Clock, SystemClock
from app.runtime.jobs import JobRunner
from app.runtime.leases import keep_job_leases
from app.runtime.limits import Admission
from app.runtime.offload import ComputePool
from app.runtime.registry import Registry
from app.runtime.workers import WORKER_DIR_ENV, die_with_parent
from app.services import finetune, ingest, watchdog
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
    ctx = ServiceContext(
        settings=settings,
        db=db,
        registry=registry,
        compute=ComputePool(settings.compute_workers, settings.torch_threads),
        jobs=JobRunner(settings.job_workers, settings.job_queue_max),
        broker=_broker(settings, url),
        clock=clock,
        admission=Admission(settings),
    )
    ctx.broker.on_signal(token_service.TOKENS_REVOKED, ctx.tokens.clear)  # revoked on a sibling worker
    return ctx


def _broker(settings: Settings, url: str) -> EventBroker:
    worker_dir = os.environ.get(WORKER_DIR_ENV)
    if settings.ws_fanout == "local" and worker_dir:
        from app.runtime.siblings import SiblingBroker  # serve --workers N: frames cross the workers

        siblings = SiblingBroker(Path(worker_dir))
        siblings.start()
        return siblings
    if settings.ws_fanout == "local":
        return EventBroker()
    from app.runtime.pg_broker import PostgresBroker  # RDSS_WS_FANOUT=postgres: frames cross instances

    broker = PostgresBroker(url)
    broker.start()
    return broker


def prepare(db: Database, settings: Settings, clock: Clock) -> None:
    """The start-up steps that run once per start (in `serve`'s parent before its workers, or in the one
    process): fail the jobs a previous run left active, bootstrap the admin token."""
    failed = finetune.fail_interrupted_in(
        db, clock.now(), None if db.backend == "sqlite" else settings.instance_id
    )
    if failed:
        log.warning("marked %d interrupted job(s) FAILED: %s", len(failed), ", ".join(failed))
    if settings.bootstrap_admin_token:
        path = token_service.bootstrap_admin_in(db, settings, clock.now())
        if path:
            log.warning("created the first admin token; it is in %s (mode 0600)", path)


def start(ctx: ServiceContext, *, worker: bool = False) -> None:
    """Recover after a restart: fail interrupted jobs, restore open sessions, bootstrap the admin token.

    ``worker``: one of several worker processes. The parent ran ``prepare``, and sessions load on first
    use (each worker keeps its own cache); failing "interrupted" jobs here would fail a sibling's."""
    if not worker:
        prepare(ctx.db, ctx.settings, ctx.clock)
    session_service.ensure_base_version(ctx)
    if worker:
        log.info("worker %d serving %s", os.getpid(), ctx.registry.base_version)
        return
    restored = session_service.restore_all(ctx)
    log.info("serving %s; %d open session(s) restored", ctx.registry.base_version, restored)


def watch_once(ctx: ServiceContext) -> None:
    """One watchdog pass over every open session of the database (loaded when not cached here): the
    stale-data alarm for every stopped stream, due escalations of unacknowledged urgent alarms."""
    for runtime, urgent in watchdog.watched(ctx):
        if urgent:
            runtime.urgent_open = True  # stored by another worker or instance: this one escalates it
        try:
            ingest.stale_check(ctx, runtime)
        except Exception:
            log.exception("stale check failed for %s", runtime.session_id)


async def _watchdog(ctx: ServiceContext) -> None:
    """``watch_once`` every RDSS_WATCHDOG_PERIOD_S (real time), off the event loop, while this process
    holds the database's watchdog lease (one watchdog per database, whatever the workers and instances)."""
    while True:
        await asyncio.sleep(ctx.settings.watchdog_period_s)
        try:
            owner = await to_thread.run_sync(watchdog.hold, ctx)
        except Exception:  # the database is busy or gone: the next tick tries again
            log.exception("taking the watchdog lease failed")
            continue
        if owner:
            await to_thread.run_sync(watch_once, ctx)


def create_app(
    settings: Settings | None = None,
    *,
    clock: Clock | None = None,
    migrate: bool = True,
    worker: bool = False,
    served: bool = False,
) -> FastAPI:
    """``migrate=False``: the caller has brought the database to head (``python -m app serve``).
    ``worker``: one of `serve --workers N`'s processes (``worker_app``). ``served``: the process exists
    to serve this app (`serve`), so it may freeze its startup heap (app/runtime/heap.py); tests that
    build many apps in one process leave it off."""
    settings = settings or Settings()
    clock = clock or SystemClock()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx = await to_thread.run_sync(lambda: build_context(settings, clock, migrate=migrate))
        await to_thread.run_sync(lambda: start(ctx, worker=worker))
        if served:
            # a thread waiting for the GIL (a commit between two statements, under the write lock) waits
            # at most this long behind a CPU-bound one (a solve)
            sys.setswitchinterval(settings.gil_switch_interval_ms / 1000.0)
            heap.watch_pauses()
            heap.set_thresholds(settings.gc_young_threshold, settings.gc_full_every)
            frozen = heap.freeze_startup_heap()
            log.info("startup heap frozen: %d objects out of every garbage collection", frozen)
        app.state.ctx = ctx  # read through app.api.deps.service_context (typed)
        metrics.LIVE.track(ctx)
        watching = asyncio.create_task(_watchdog(ctx))
        leases = asyncio.create_task(keep_job_leases(ctx))
        try:
            yield
        finally:
            for task in (watching, leases):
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
    with contextlib.suppress(Exception):  # a sibling takes the watchdog over at once, not after the lease
        watchdog.release(ctx)
    close_broker = getattr(ctx.broker, "close", None)
    if close_broker is not None:
        close_broker()
    ctx.jobs.shutdown()
    ctx.compute.shutdown()
    ctx.db.dispose()


def worker_settings(settings: Settings, pid: int) -> Settings:
    """A worker's settings: its own instance id (job and watchdog leases name the process) and the stamp
    check on, since its siblings write the same database (what orders each session's readings)."""
    if settings.shared_database is False:
        raise ValueError("RDSS_WORKERS > 1 needs RDSS_SHARED_DATABASE on (the workers share the database)")
    return settings.model_copy(
        update={"instance_id": f"{settings.instance_id[:100]}/{pid}", "shared_database": True}
    )


def worker_app() -> FastAPI:
    """The app factory of each `serve --workers N` process (uvicorn imports it by name): settings from the
    environment as the parent saw them; the parent migrated and ran ``prepare``."""
    from app.observability.logs import configure as configure_json_logs

    die_with_parent()
    settings = worker_settings(Settings(), os.getpid())
    configure_json_logs(settings.log_level)
    # uvicorn's access log stays off (the app logs one event per request); configure() re-enabled it
    logging.getLogger("uvicorn.access").propagate = False
    return create_app(settings, migrate=False, worker=True, served=True)
