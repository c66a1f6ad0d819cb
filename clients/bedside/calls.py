"""Each API route once, as a ``Call``: what to send and how to read the answer.

``BedsideClient`` (sync) and ``AsyncBedsideClient`` both run these, so the two can never drift apart.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Generic, TypeVar

import httpx

from clients.bedside import types as wire
from clients.bedside.errors import ProtocolError, error_from_response

T = TypeVar("T")

SESSION_OPTIONS = frozenset(
    {
        "controller",
        "target_map_mmhg",
        "floor_map_mmhg",
        "confidence",
        "u_max_ml_min",
        "sample_interval_s",
        "mode",
        "fine_tune",
        "safety",
    }
)
PATCHABLE = frozenset(
    {
        "patient_label",
        "target_map_mmhg",
        "floor_map_mmhg",
        "confidence",
        "u_max_ml_min",
        "fine_tune",
        "safety",
    }
)


@dataclass(frozen=True)
class Call(Generic[T]):
    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    json: Any = None
    params: dict[str, Any] = field(default_factory=dict)
    retry_safe: bool = False  # a write the service makes idempotent (clients.bedside.retry)


def check(response: httpx.Response) -> None:
    """Raise the matching ``ServiceError`` for an error status; do nothing for a success."""
    if response.status_code < 400:
        return
    try:
        body: Any = response.json()
    except ValueError:
        body = response.text
    raise error_from_response(response.status_code, body, response.headers.get("retry-after"))


def _json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        raise ProtocolError(
            f"{response.request.method} {response.request.url.path}: answer is not JSON "
            f"(status {response.status_code}, {response.headers.get('content-type', 'no content type')})"
        ) from None


def _as(parser: Callable[[Any], T]) -> Callable[[httpx.Response], T]:
    return lambda response: parser(_json(response))


def _text(response: httpx.Response) -> str:
    return response.text


def _nothing(response: httpx.Response) -> None:
    return None


def _params(**values: Any) -> dict[str, Any]:
    """Query parameters without the ones left at None (so the service applies its defaults)."""
    return {k: (str(v).lower() if isinstance(v, bool) else v) for k, v in values.items() if v is not None}


# --- health ---------------------------------------------------------------------------------------


def health() -> Call[dict[str, Any]]:
    return Call("GET", "/healthz", _as(dict))


def ready() -> Call[dict[str, Any]]:
    return Call("GET", "/readyz", _as(dict))


# --- sessions -------------------------------------------------------------------------------------


def create_session(patient_label: str, weight_kg: float, options: dict[str, Any]) -> Call[wire.Session]:
    unknown = set(options) - SESSION_OPTIONS
    if unknown:
        raise TypeError(f"unknown session options: {', '.join(sorted(unknown))}")
    body = {"patient_label": patient_label, "weight_kg": weight_kg}
    body.update({k: v for k, v in options.items() if v is not None})
    return Call("POST", "/v1/sessions", _as(wire.Session.from_json), json=body)


def get_session(session_id: str) -> Call[wire.Session]:
    return Call("GET", f"/v1/sessions/{session_id}", _as(wire.Session.from_json))


def list_sessions(limit: int | None, offset: int | None, status: str | None) -> Call[wire.Page[wire.Session]]:
    return Call(
        "GET",
        "/v1/sessions",
        _as(wire.Page[wire.Session].from_json),
        params=_params(limit=limit, offset=offset, status=status),
    )


def update_session(session_id: str, changes: dict[str, Any]) -> Call[wire.Session]:
    unknown = set(changes) - PATCHABLE
    if unknown:
        raise TypeError(f"these session fields cannot be changed: {', '.join(sorted(unknown))}")
    return Call("PATCH", f"/v1/sessions/{session_id}", _as(wire.Session.from_json), json=changes)


def set_mode(session_id: str, mode: str, by: str, reason: str | None) -> Call[wire.Session]:
    body: dict[str, Any] = {"mode": mode, "by": by}
    if reason is not None:
        body["reason"] = reason
    return Call("PUT", f"/v1/sessions/{session_id}/mode", _as(wire.Session.from_json), json=body)


def close_session(session_id: str) -> Call[wire.Session]:
    return Call("POST", f"/v1/sessions/{session_id}/close", _as(wire.Session.from_json))


# --- readings and recommendations -----------------------------------------------------------------


def post_readings(session_id: str, readings: Iterable[wire.ReadingIn]) -> Call[wire.IngestResult]:
    body = {"readings": [r.to_json() for r in readings]}
    if not body["readings"]:
        raise ValueError("post_readings needs at least one reading")
    # Idempotent by (session, seq): a repeated batch is answered with the original result.
    return Call(
        "POST",
        f"/v1/sessions/{session_id}/readings",
        _as(wire.IngestResult.from_json),
        json=body,
        retry_safe=True,
    )


def list_readings(
    session_id: str, since_seq: int | None, limit: int | None
) -> Call[wire.SeqPage[wire.Reading]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/readings",
        _as(wire.SeqPage[wire.Reading].from_json),
        params=_params(since_seq=since_seq, limit=limit),
    )


def latest_recommendation(session_id: str) -> Call[wire.Recommendation]:
    return Call(
        "GET", f"/v1/sessions/{session_id}/recommendations/latest", _as(wire.Recommendation.from_json)
    )


def list_recommendations(
    session_id: str, since_seq: int | None, limit: int | None
) -> Call[wire.SeqPage[wire.Recommendation]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/recommendations",
        _as(wire.SeqPage[wire.Recommendation].from_json),
        params=_params(since_seq=since_seq, limit=limit),
    )


# --- infusions ------------------------------------------------------------------------------------


def record_infusion(
    session_id: str,
    rate_ml_min: float,
    by: str | None,
    recommendation_id: str | None,
    started_at: datetime | None,
) -> Call[wire.Infusion]:
    body: dict[str, Any] = {"rate_ml_min": float(rate_ml_min), "recommendation_id": recommendation_id}
    if by is not None:
        body["by"] = by
    if started_at is not None:
        body["started_at"] = wire.format_time(started_at)
    return Call("POST", f"/v1/sessions/{session_id}/infusions", _as(wire.Infusion.from_json), json=body)


def list_infusions(session_id: str, limit: int | None, offset: int | None) -> Call[wire.Page[wire.Infusion]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/infusions",
        _as(wire.Page[wire.Infusion].from_json),
        params=_params(limit=limit, offset=offset),
    )


# --- jobs -----------------------------------------------------------------------------------------


def request_fine_tune(session_id: str, epochs: int | None, window_min: float | None) -> Call[wire.Job]:
    body = {k: v for k, v in {"epochs": epochs, "window_min": window_min}.items() if v is not None}
    return Call("POST", f"/v1/sessions/{session_id}/fine-tunes", _as(wire.Job.from_json), json=body)


def get_job(job_id: str) -> Call[wire.Job]:
    return Call("GET", f"/v1/jobs/{job_id}", _as(wire.Job.from_json))


def cancel_job(job_id: str) -> Call[wire.Job]:
    return Call("POST", f"/v1/jobs/{job_id}/cancel", _as(wire.Job.from_json))


def list_jobs(session_id: str) -> Call[list[wire.Job]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/jobs",
        _as(lambda d: wire.ItemList[wire.Job].from_json(d).items),
    )


def model_versions(session_id: str) -> Call[list[wire.ModelVersion]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/model-versions",
        _as(lambda d: wire.ItemList[wire.ModelVersion].from_json(d).items),
    )


# --- alarms, history, audit, tokens ---------------------------------------------------------------


def list_alarms(
    session_id: str, active_only: bool, limit: int | None, offset: int | None
) -> Call[wire.Page[wire.Alarm]]:
    return Call(
        "GET",
        f"/v1/sessions/{session_id}/alarms",
        _as(wire.Page[wire.Alarm].from_json),
        params=_params(active_only=active_only, limit=limit, offset=offset),
    )


def acknowledge_alarm(alarm_id: str, by: str, silence_min: float | None) -> Call[wire.Alarm]:
    body: dict[str, Any] = {"by": by}
    if silence_min is not None:
        body["silence_min"] = silence_min
    return Call("POST", f"/v1/alarms/{alarm_id}/ack", _as(wire.Alarm.from_json), json=body)


def history_json(session_id: str) -> Call[wire.History]:
    return Call(
        "GET", f"/v1/sessions/{session_id}/history", _as(wire.History.from_json), params={"format": "json"}
    )


def history_raw(session_id: str, fmt: str) -> Call[str]:
    if fmt not in ("json", "csv"):
        raise ValueError(f"history format must be 'json' or 'csv', got {fmt!r}")
    return Call("GET", f"/v1/sessions/{session_id}/history", _text, params={"format": fmt})


def audit(session_id: str | None, limit: int | None, before_id: int | None) -> Call[wire.AuditPage]:
    return Call(
        "GET",
        "/v1/audit",
        _as(wire.AuditPage.from_json),
        params=_params(session_id=session_id, limit=limit, before_id=before_id),
    )


def create_token(role: str, label: str | None, session_id: str | None) -> Call[wire.CreatedToken]:
    body = {"role": role, "label": label, "session_id": session_id}
    return Call("POST", "/v1/tokens", _as(wire.CreatedToken.from_json), json=body)


def grant_session(session_id: str, token_id: str) -> Call[None]:
    return Call(
        "POST",
        f"/v1/sessions/{session_id}/grants",
        _nothing,
        json={"token_id": token_id},
    )
