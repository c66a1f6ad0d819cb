"""Prometheus metrics of the service, on a registry of their own (served at ``/metrics``).

No metric carries a patient label, a session id or a token: labels are only bounded enums (controller,
fallback reason, cap code, alarm type and level, route template, status), so the series count stays
small and a scrape reveals nothing about a patient. Gauges of live state (sessions, WebSockets, job
queue) are read from the running service contexts at scrape time.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from app.services.context import ServiceContext

_disable_created: Callable[[], None] = disable_created_metrics  # untyped upstream
_disable_created()  # the *_created series double the output and no dashboard reads them
REGISTRY = CollectorRegistry(auto_describe=True)
ProcessCollector(registry=REGISTRY)
PlatformCollector(registry=REGISTRY)

# Buckets: a solve is milliseconds to seconds (timeout 10 s); a request or an ingest adds a commit.
_FAST = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_JOBS = (0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)

READINGS = Counter("rdss_readings_ingested", "Readings stored (new seqs).", registry=REGISTRY)
DUPLICATES = Counter(
    "rdss_readings_duplicate",
    "Readings repeated with a stored seq (idempotent, not stored).",
    registry=REGISTRY,
)
RECOMMENDATIONS = Counter(
    "rdss_recommendations",
    "Recommendations stored, by controller and fallback reason ('none' when the controller's rate was used).",
    ["controller", "fallback_reason"],
    registry=REGISTRY,
)
GC_PAUSE_SECONDS = Histogram(
    "rdss_gc_pause_seconds",
    "Garbage-collector pauses of this process, by generation (2: a full collection, every thread waits).",
    ["generation"],
    buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
    registry=REGISTRY,
)
SOLVE_SECONDS = Histogram(
    "rdss_solve_seconds",
    "Controller solve time as the solver reports it.",
    ["controller"],
    buckets=_FAST,
    registry=REGISTRY,
)
INGEST_SECONDS = Histogram(
    "rdss_ingest_seconds",
    "End-to-end time of one ingested batch: validate, safety, solve, commit, publish (HTTP and WebSocket).",
    buckets=_FAST,
    registry=REGISTRY,
)
HTTP_SECONDS = Histogram(
    "rdss_http_request_duration_seconds",
    "HTTP request latency from first byte in to response sent, by method, route template and status.",
    ["method", "route", "status"],
    buckets=_FAST,
    registry=REGISTRY,
)
CAPS_BOUND = Counter(
    "rdss_caps_bound", "Safety caps that bound a recommended rate, by cap code.", ["cap"], registry=REGISTRY
)
ALARMS = Counter("rdss_alarms", "Alarms stored, by type and level.", ["type", "level"], registry=REGISTRY)
RUNTIME_LOADS = Counter(
    "rdss_runtime_loads",
    "Session runtimes built from the database after start-up: 'miss' (not in this instance's cache), "
    "'stale' (rebuilt: another instance took readings, swapped the model or changed settings) or "
    "'watchdog' (the watchdog's copy of a session another worker or instance serves).",
    ["reason"],
    registry=REGISTRY,
)
for _reason in ("miss", "stale", "watchdog"):
    RUNTIME_LOADS.labels(_reason)  # both series exist (at 0) from the start
FANOUT_DROPPED = Counter(
    "rdss_worker_fanout_dropped",
    "WebSocket frames a sibling worker did not take in time (serve --workers N); its sockets catch up "
    "from the database.",
    registry=REGISTRY,
)
JOB_SECONDS = Histogram(
    "rdss_job_duration_seconds",
    "Background job run time (fine-tunes), by outcome.",
    ["outcome"],
    buckets=_JOBS,
    registry=REGISTRY,
)
DB_COMMIT_SECONDS = Histogram(
    "rdss_db_commit_seconds",
    "Time of a writer transaction's commit (flush + COMMIT + fsync).",
    buckets=_FAST,
    registry=REGISTRY,
)
DB_GROUP_COMMIT_UNITS = Histogram(
    "rdss_db_group_commit_units",
    "Writers' units of work (ingested batches) committed together in one transaction.",
    buckets=(1, 2, 4, 8, 16, 32, 64),
    registry=REGISTRY,
)
DB_LOCK_WAIT_SECONDS = Histogram(
    "rdss_db_write_lock_wait_seconds",
    "Time a writer waited for the process's write lock.",
    buckets=_FAST,
    registry=REGISTRY,
)


def observe_recommendation(
    controller: str, fallback_reason: str | None, solve_ms: float | None, caps: Iterable[str]
) -> None:
    RECOMMENDATIONS.labels(controller, fallback_reason or "none").inc()
    if solve_ms is not None:
        SOLVE_SECONDS.labels(controller).observe(solve_ms / 1000.0)
    for cap in caps:
        CAPS_BOUND.labels(cap).inc()


def observe_alarms(alarms: Sequence[tuple[str, str]]) -> None:
    for alarm_type, level in alarms:
        ALARMS.labels(alarm_type, level).inc()


def observe_ingest(rec: Any, new: int, duplicates: int, started: float) -> None:
    """One committed batch (``rec`` its RecommendationRow or None); alarms are counted where published."""
    READINGS.inc(new)
    if duplicates:
        DUPLICATES.inc(duplicates)
    if rec is not None:
        solver = rec.solver or {}
        observe_recommendation(
            rec.controller, rec.fallback_reason, solver.get("solve_ms"), [c["code"] for c in rec.caps_bound]
        )
    INGEST_SECONDS.observe(time.perf_counter() - started)


@contextmanager
def timed(histogram: Histogram) -> Iterator[None]:
    started = time.perf_counter()
    try:
        yield
    finally:
        histogram.observe(time.perf_counter() - started)


class _LiveState(Collector):
    """Gauges read from every live service context when scraped (one per app in this process)."""

    def __init__(self) -> None:
        # Keyed by id (the context is an unhashable dataclass); the lifespan untracks it at shutdown.
        self._contexts: dict[int, ServiceContext] = {}
        self._lock = threading.Lock()

    def track(self, ctx: ServiceContext) -> None:
        with self._lock:
            self._contexts[id(ctx)] = ctx

    def untrack(self, ctx: ServiceContext) -> None:
        with self._lock:
            self._contexts.pop(id(ctx), None)

    def describe(self) -> Iterable[GaugeMetricFamily]:
        return self._families(0, 0, 0, 0)

    def collect(self) -> Iterable[GaugeMetricFamily]:
        with self._lock:
            contexts = list(self._contexts.values())
        sessions = sum(len(ctx.registry.all()) for ctx in contexts)
        sockets = sum(ctx.broker.subscriber_count() for ctx in contexts)
        queued = sum(ctx.jobs.queued() for ctx in contexts)
        running = sum(ctx.jobs.running() for ctx in contexts)
        return self._families(sessions, sockets, queued, running)

    @staticmethod
    def _families(sessions: int, sockets: int, queued: int, running: int) -> list[GaugeMetricFamily]:
        return [
            GaugeMetricFamily("rdss_sessions_active", "Open sessions held in memory.", value=sessions),
            GaugeMetricFamily("rdss_websockets_active", "Authenticated WebSocket streams.", value=sockets),
            GaugeMetricFamily("rdss_job_queue_depth", "Jobs queued and not yet running.", value=queued),
            GaugeMetricFamily("rdss_jobs_running", "Jobs running now.", value=running),
        ]


LIVE = _LiveState()
REGISTRY.register(LIVE)


def exposition() -> tuple[bytes, str]:
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST
