"""Bounded background worker for fine-tune jobs (a thread pool; never the event loop or BackgroundTasks)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from app.observability.metrics import JOB_SECONDS

log = logging.getLogger(__name__)


class JobRunner:
    def __init__(self, workers: int, queue_max: int) -> None:
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rdss-job")
        self._queue_max = queue_max
        self._lock = threading.Lock()
        self._stops: dict[str, threading.Event] = {}
        self._waiting = 0
        self._idle = threading.Condition(self._lock)

    def queued(self) -> int:
        with self._lock:
            return self._waiting

    def running(self) -> int:
        with self._lock:
            return len(self._stops) - self._waiting

    def has_room(self) -> bool:
        with self._lock:
            return self._waiting < self._queue_max

    def submit(self, job_id: str, work: Callable[[Callable[[], bool]], None]) -> bool:
        """Queue ``work(should_stop)``; False when the queue is full."""
        with self._lock:
            if self._waiting >= self._queue_max:
                return False
            self._waiting += 1
            stop = self._stops.setdefault(job_id, threading.Event())
        self._pool.submit(self._run, job_id, work, stop)
        return True

    def _run(self, job_id: str, work: Callable[[Callable[[], bool]], None], stop: threading.Event) -> None:
        with self._lock:
            self._waiting -= 1
        started, outcome = time.perf_counter(), "finished"
        try:
            work(stop.is_set)
        except Exception:  # the work records its own failure; this is the last line of defence
            outcome = "crashed"
            log.exception("job %s crashed", job_id)
        finally:
            JOB_SECONDS.labels("cancelled" if stop.is_set() and outcome == "finished" else outcome).observe(
                time.perf_counter() - started
            )
            with self._lock:
                self._stops.pop(job_id, None)
                self._idle.notify_all()

    def request_stop(self, job_id: str) -> None:
        with self._lock:
            event = self._stops.get(job_id)
        if event is not None:
            event.set()

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until no job is queued or running (tests, shutdown)."""
        with self._idle:
            return self._idle.wait_for(lambda: not self._stops, timeout=timeout_s)

    def shutdown(self) -> None:
        with self._lock:
            for event in self._stops.values():
                event.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
