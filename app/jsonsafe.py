"""JSON that never carries NaN or infinity: non-finite floats become null, everywhere (storage and wire).

``json.dumps(allow_nan=False)`` raises on them, which used to turn one bad value (a fine-tune's RMSE on
too little data) into a 500 on every later read and a WebSocket dropped without a close frame.
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from typing import Any


def finite(value: Any) -> Any:
    """``value`` with every non-finite float (at any depth) replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def finite_or_none(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def dumps(value: Any, **kwargs: Any) -> str:
    return json.dumps(finite(value), allow_nan=False, **kwargs)


def loads(text: str | bytes) -> Any:
    # Rows written before this module existed may hold NaN literals; they come back as null.
    return finite(json.loads(text))


def rfc3339(moment: datetime | None) -> str | None:
    """A time as on the wire (UTC with a trailing Z), for JSON that no schema serialises (audit details)."""
    return None if moment is None else moment.isoformat().replace("+00:00", "Z")
