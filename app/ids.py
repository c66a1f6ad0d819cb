"""Server-assigned ids: sortable (microseconds since the epoch, strictly increasing in this process) plus
randomness, e.g. ``ses_0644f1c2a3b4c5d6e7f8a9b0``."""

from __future__ import annotations

import threading
import time
import uuid

_lock = threading.Lock()
_last_us = 0


def new_id(prefix: str) -> str:
    global _last_us
    with _lock:
        _last_us = max(_last_us + 1, time.time_ns() // 1000)
        stamp = _last_us
    return f"{prefix}_{stamp:014x}{uuid.uuid4().hex[:8]}"
