"""The garbage collector in a served process: its pauses measured, the startup heap frozen.

A full (generation 2) collection walks every tracked object. A worker holds ~350 000 of them once torch,
the model and the app are loaded, and ~1 700 more per cached session, so at a few hundred sessions a
full collection stops the worker (every thread: it holds the GIL) for a few hundred ms, and the readings
queued behind it wait as long. ``gc.freeze()`` after startup moves what is loaded by then to the
permanent generation, which collections never walk (those objects live as long as the process anyway).
Sessions built later are collected as usual.

Full collections also come too often under load: a young collection every 700 net allocations (Python's
default) promotes the objects of every request in flight, and once the promoted objects reach a quarter
of the old generation a full collection runs (measured at 1000 patients: one every 10-30 s per worker,
0.25-1 s each). The served process collects its young generation every ``RDSS_GC_YOUNG_THRESHOLD``
allocations instead (default 50 000) and runs a full collection after at most ``RDSS_GC_FULL_EVERY``
middle ones.
"""

from __future__ import annotations

import gc
import time
from typing import Any

from app.observability.metrics import GC_PAUSE_SECONDS

_started: list[float] = [0.0]


def _on_gc(phase: str, info: dict[str, Any]) -> None:
    if phase == "start":
        _started[0] = time.perf_counter()
    else:
        GC_PAUSE_SECONDS.labels(generation=str(info.get("generation", "?"))).observe(
            time.perf_counter() - _started[0]
        )


def watch_pauses() -> None:
    """Time every collection of this process into ``rdss_gc_pause_seconds`` (once per process)."""
    if _on_gc not in gc.callbacks:
        gc.callbacks.append(_on_gc)


def set_thresholds(young: int, full_every: int) -> None:
    """Young collections every ``young`` net allocations, a full one after at most ``full_every`` middle
    ones (the middle generation's own threshold, 10, is Python's)."""
    gc.set_threshold(young, 10, full_every)


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now to the permanent generation; returns their count."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
