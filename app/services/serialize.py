"""Rows -> plain dicts in the wire shapes of app/schemas (also used by the WebSocket and the history export)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any

from app.db.tables import (
    AlarmRow,
    InfusionRow,
    JobRow,
    ModelVersionRow,
    ReadingRow,
    RecommendationRow,
    SessionRow,
    TokenRow,
)


def session(row: SessionRow, model_version: str) -> dict[str, Any]:
    return {
        "id": row.id,
        "patient_label": row.patient_label,
        "weight_kg": row.weight_kg,
        "controller": row.controller,
        "cost_mode": row.cost_mode,
        "target_map_mmhg": row.target_map_mmhg,
        "floor_map_mmhg": row.floor_map_mmhg,
        "confidence": row.confidence,
        "u_max_ml_min": row.u_max_ml_min,
        "sample_interval_s": row.sample_interval_s,
        "mode": row.mode,
        "status": row.status,
        "fine_tune": dict(row.fine_tune),
        "safety": dict(row.safety),
        "model_version": model_version,
        "last_seq": row.last_seq,
        "readings_count": row.readings_count,
        "first_reading_time": row.first_reading_time,
        "created_at": row.created_at,
        "updated_at": row.updated_at,
        "closed_at": row.closed_at,
    }


def reading(row: ReadingRow) -> dict[str, Any]:
    return {
        "seq": row.seq,
        "time": row.time,
        "map_mmhg": row.map_mmhg,
        "delivered_rate_ml_min": row.delivered_rate_ml_min,
        "received_at": row.received_at,
        "quality_flags": list(row.quality_flags),
        "used_by_model": row.used_by_model,
    }


def recommendation(row: RecommendationRow, now: datetime) -> dict[str, Any]:
    return {
        "id": row.id,
        "session_id": row.session_id,
        "after_seq": row.after_seq,
        "rate_ml_min": row.rate_ml_min,
        "controller_rate_ml_min": row.controller_rate_ml_min,
        "controller": row.controller,
        "mode": row.mode,
        "model_version": row.model_version,
        "created_at": row.created_at,
        "reading_time": row.reading_time,
        "valid_until": row.valid_until,
        "stale": now >= row.valid_until,
        "fallback": row.fallback,
        "fallback_reason": row.fallback_reason,
        "min_margin_mmhg": row.min_margin_mmhg,
        "constraint_enforced": row.constraint_enforced,
        "constraint_satisfied": row.constraint_satisfied,
        "solver": dict(row.solver),
        "horizon": list(row.horizon),
        "reasons": list(row.reasons),
        "caps_bound": list(row.caps_bound),
        "quality_flags": list(row.quality_flags),
    }


def infusion(row: InfusionRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "session_id": row.session_id,
        "rate_ml_min": row.rate_ml_min,
        "started_at": row.started_at,
        "by": row.by,
        "recommendation_id": row.recommendation_id,
        "token_id": row.token_id,
        "created_at": row.created_at,
    }


def job(row: JobRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "session_id": row.session_id,
        "kind": row.kind,
        "trigger": row.trigger,
        "slot_min": row.slot_min,
        "status": row.status,
        "created_at": row.created_at,
        "started_at": row.started_at,
        "finished_at": row.finished_at,
        "params": dict(row.params),
        "model_version_before": row.model_version_before,
        "model_version_after": row.model_version_after,
        "result": dict(row.result) if row.result is not None else None,
        "error": row.error,
    }


def model_version(row: ModelVersionRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "version": row.version,
        "parent_id": row.parent_id,
        "source": row.source,
        "job_id": row.job_id,
        "created_at": row.created_at,
        "sha256": row.sha256,
        "metrics": dict(row.metrics),
    }


def alarm(row: AlarmRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "session_id": row.session_id,
        "type": row.type,
        "level": row.level,
        "message": row.message,
        "after_seq": row.after_seq,
        "created_at": row.created_at,
        "acknowledged_by": row.acknowledged_by,
        "acknowledged_at": row.acknowledged_at,
        "silenced_until": row.silenced_until,
        "active": row.acknowledged_at is None,
    }


def token(row: TokenRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "role": row.role,
        "label": row.label,
        "session_id": row.session_id,
        "created_at": row.created_at,
        "revoked_at": row.revoked_at,
        "expires_at": row.expires_at,
    }


def jsonable(value: Any) -> Any:
    """Datetimes -> RFC 3339 strings, non-finite floats -> None, recursively (WebSocket frames, JSON export)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, datetime):
        return value.isoformat().replace("+00:00", "Z")
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value
