"""JSON that never carries NaN or infinity: non-finite floats become null, everywhere (storage and wire).

``json.dumps(allow_nan=False)`` raises on them, which used to turn one bad value (a fine-tune's RMSE on
too little data) into a 500 on every later read and a WebSocket dropped without a close frame.

orjson writes non-finite floats as null itself, in one C call: on the ingest path (a recommendation's JSON
columns, its frame) the recursive ``finite`` walk plus ``json.dumps`` cost more than the commit's SQL.
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from typing import Any

import orjson

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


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


def dumps(value: Any) -> str:
    return orjson.dumps(value, option=_OPTIONS).decode()


def loads(text: str | bytes) -> Any:
    try:
        return orjson.loads(text)  # strict JSON: never yields NaN
    except orjson.JSONDecodeError:
        # Rows written before this module existed may hold NaN literals; they come back as null.
        return finite(json.loads(text))


def rfc3339(moment: datetime | None) -> str | None:
    """A time as on the wire (UTC with a trailing Z), for JSON that no schema serialises (audit details)."""
    return None if moment is None else moment.isoformat().replace("+00:00", "Z")
