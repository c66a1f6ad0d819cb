"""The registry of open sessions' runtimes: this instance's cache, built from the database at start-up,
on create and on a miss, and checked against the stored session before use (app/services/cache.py)."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from app.runtime import weights
from app.runtime.patient import PatientRuntime, PatientSettings
from models.control import make_controller
from models.safety import Mode, Reading, SessionSafety
from models.ssm.uvae_ssm import UVAESSM

# Enough history for the encoder window, the flat-line check and the jump baseline (SAFETY_API: >= 40).
RESTORE_READINGS = 60


class Registry:
    def __init__(
        self,
        base_model: UVAESSM,
        base_version: str,
        *,
        absolute_u_max_ml_min: float,
        future_tolerance_s: float,
    ) -> None:
        self.base_model = base_model
        self.base_version = base_version
        self.absolute_u_max_ml_min = absolute_u_max_ml_min
        self.future_tolerance_s = future_tolerance_s
        self._sessions: dict[str, PatientRuntime] = {}
        self._lock = threading.Lock()
        self._weights_cache: dict[str, UVAESSM] = {}
        # Open sessions not served because their stored weights failed the sha256 check: id -> reason.
        self.quarantined: dict[str, str] = {}

    def get(self, session_id: str) -> PatientRuntime | None:
        with self._lock:
            return self._sessions.get(session_id)

    def all(self) -> list[PatientRuntime]:
        with self._lock:
            return list(self._sessions.values())

    def remove(self, session_id: str) -> None:
        with self._lock:
            self._sessions.pop(session_id, None)

    def model_from_blob(self, version_id: str, blob: bytes | None, sha256: str | None = None) -> UVAESSM:
        """The version's weights as a private model; ``sha256`` given: verified first (IntegrityError)."""
        if blob is None:
            return weights.private_copy(self.base_model)
        with self._lock:
            cached = self._weights_cache.get(version_id)
        if cached is None:
            if sha256 is not None:
                weights.verified(blob, sha256)
            cached = weights.from_bytes(blob)
            with self._lock:
                self._weights_cache[version_id] = cached
        return weights.private_copy(cached)

    def install(self, runtime: PatientRuntime) -> PatientRuntime:
        """Register ``runtime`` unless its session already has one; the registered runtime either way
        (two threads loading the same session on a registry miss end up with one object and one lock)."""
        with self._lock:
            return self._sessions.setdefault(runtime.session_id, runtime)

    def discard(self, runtime: PatientRuntime) -> None:
        """Unregister ``runtime`` if it is the one registered for its session."""
        with self._lock:
            if self._sessions.get(runtime.session_id) is runtime:
                del self._sessions[runtime.session_id]

    def make(
        self,
        row: Any,
        *,
        model: UVAESSM,
        model_version: str,
        recent: Sequence[Any] = (),
        last_enacted_rate_ml_min: float | None = None,
        last_recommended_rate_ml_min: float | None = None,
        last_recommendation_seq: int | None = None,
    ) -> PatientRuntime:
        """A runtime for a session row, not registered; ``recent`` readings (oldest first) rebuild the
        safety monitor."""
        settings = PatientSettings.model_validate(row)
        safety_cfg = settings.safety_config(self.absolute_u_max_ml_min, self.future_tolerance_s)
        safety = SessionSafety.restore(
            safety_cfg,
            to_safety_readings(recent, server_clock=not settings.readings_clock),
            mode=Mode(settings.mode),
            last_enacted_rate_ml_min=last_enacted_rate_ml_min,
        )
        # Below the floor a fallback holds at least the last recommendation, across a restart too.
        safety.state.last_recommended_rate_ml_min = last_recommended_rate_ml_min
        controller = make_controller(settings.controller, model, settings.controller_config())
        last = recent[-1] if recent else None
        runtime = PatientRuntime(
            session_id=row.id,
            settings=settings,
            model=model,
            model_version=model_version,
            model_version_id=row.model_version_id,
            controller=controller,
            safety=safety,
            last_seq=row.last_seq,
            last_time=last.time if last is not None else None,
            first_reading_time=row.first_reading_time,
            last_delivered_rate_ml_min=last.delivered_rate_ml_min if last is not None else None,
            revision=int(getattr(row, "revision", 0) or 0),
            last_recommendation_seq=last_recommendation_seq,
        )
        placed = safety.monitor.last_time_s
        if placed is not None and last is not None:
            runtime.last_time = datetime.fromtimestamp(
                placed, tz=UTC
            )  # a flagged future time is not the clock
            runtime.clock_anchor = (placed, last.received_at.timestamp())
        return runtime


def to_safety_readings(rows: Sequence[Any], *, server_clock: bool = True) -> list[Reading]:
    """Stored rows -> safety readings; an unknown delivered rate is the previous one (as at ingest).

    On a readings-clock session the replay runs on the readings' own times, as the ingest did."""
    out, rate = [], 0.0
    for row in rows:
        rate = rate if row.delivered_rate_ml_min is None else row.delivered_rate_ml_min
        out.append(
            Reading(
                seq=row.seq,
                time_s=row.time.timestamp(),
                map_mmhg=row.map_mmhg,
                delivered_rate_ml_min=rate,
                received_s=row.received_at.timestamp() if server_clock else None,
            )
        )
    return out
