"""The served process's garbage collector: pauses measured, the startup heap out of every collection."""

from __future__ import annotations

import gc
import subprocess
import sys


def test_collections_are_timed_into_the_pause_histogram() -> None:
    from app.observability.metrics import REGISTRY
    from app.runtime import heap

    heap.watch_pauses()
    heap.watch_pauses()  # once per process, however often it is asked
    assert sum(cb is heap._on_gc for cb in gc.callbacks) == 1
    before = REGISTRY.get_sample_value("rdss_gc_pause_seconds_count", {"generation": "2"}) or 0.0
    gc.collect()
    after = REGISTRY.get_sample_value("rdss_gc_pause_seconds_count", {"generation": "2"})
    assert after == before + 1


def test_a_frozen_startup_heap_makes_a_full_collection_walk_only_what_came_later() -> None:
    """In a child process (a freeze is for the life of the process): after the freeze, a full collection
    still frees new cyclic garbage but no longer walks the objects that were alive at startup."""
    code = """
import gc, time
from app.runtime import heap
ballast = [[i] for i in range(300_000)]  # the startup heap: long-lived objects
gc.collect()
t = time.perf_counter(); gc.collect(); walked = time.perf_counter() - t
frozen = heap.freeze_startup_heap()
t = time.perf_counter(); gc.collect(); after = time.perf_counter() - t
class Node: pass
a, b = Node(), Node(); a.other, b.other = b, a; del a, b  # new cyclic garbage
print(frozen >= 300_000, after < walked / 5, gc.collect() >= 2)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["True", "True", "True"], out.stdout + out.stderr


def test_a_served_app_tunes_its_process_and_a_test_app_does_not(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`serve` builds its app with ``served=True``: the lifespan sets the GIL switch interval and the
    collector's thresholds from the settings and freezes the startup heap. In a child process, since
    all three are the process's; an app built as the tests build it leaves the process alone."""
    code = f"""
import gc, sys
from pathlib import Path
from fastapi.testclient import TestClient
from app.main import create_app
from app.settings import Settings

def state():
    return sys.getswitchinterval(), gc.get_threshold(), gc.get_freeze_count()

before = state()
settings = Settings(data_dir=Path({str(tmp_path / "plain")!r}))
with TestClient(create_app(settings)):
    plain = state()
settings = Settings(data_dir=Path({str(tmp_path / "served")!r}), gil_switch_interval_ms=2.0,
                    gc_young_threshold=40000, gc_full_every=50)
with TestClient(create_app(settings, served=True)):
    served = state()
print(plain == before, served[0] == 0.002, served[1] == (40000, 10, 50), served[2] > 100000)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split()[-4:] == ["True", "True", "True", "True"], out.stdout + out.stderr[-2000:]
