"""This instance's runtimes as a cache of the database: stateless workers.

Any instance on the database may serve any open session. Its in-memory ``PatientRuntime`` (model copy,
controller, safety state) is a cache, valid while it agrees with the session's stored *stamp*: status,
``last_seq``, ``model_version_id`` and ``revision`` (bumped by settings, mode and infusion changes).

- a registry miss for an open session loads it (``load``: the start-up restore path, weights verified by
  sha256); closed or unknown sessions keep their 409 / 404;
- before each ingest the stamp is read (one primary-key read) and a stale runtime is rebuilt in place
  (``refresh``), so another instance's readings, fine-tune swap or settings change are seen;
- the conditional append (``repositories.append_readings``) checks the same stamp at commit; when another
  instance wrote in between, the ingest raises ``StaleRuntime``, rebuilds and tries again.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.repositories import SessionStamp
from app.db.tables import ModelVersionRow, ReadingRow, SessionRow
from app.errors import Conflict, NotReady
from app.observability import metrics
from app.runtime import weights
from app.runtime.patient import PatientRuntime, PatientSettings
from app.runtime.registry import RESTORE_READINGS
from app.services import audit
from app.services.context import ServiceContext

log = logging.getLogger(__name__)


class StaleRuntime(Exception):
    """The conditional append found the session moved on since the runtime's stamp (another instance)."""


@dataclass(frozen=True)
class Snapshot:
    """What a runtime is rebuilt from: the session row and its stored state."""

    row: SessionRow
    version: ModelVersionRow
    recent: Sequence[ReadingRow]
    last_enacted_rate_ml_min: float | None
    last_recommended_rate_ml_min: float | None
    last_recommendation_seq: int | None = None


def stamp_of(runtime: PatientRuntime) -> SessionStamp:
    return SessionStamp(
        "open" if runtime.open else "closed", runtime.last_seq, runtime.model_version_id, runtime.revision
    )


def read_stamp(ctx: ServiceContext, session_id: str) -> SessionStamp | None:
    with ctx.db.connection() as conn:  # Core, no ORM session: this runs once per ingested batch
        return repo.session_stamp(conn, session_id)


def snapshot(db: Session, row: SessionRow) -> Snapshot:
    """The stored state of an open session: current model version, recent readings (enough for the
    encoder window, the flat-line and jump checks and the whole volume-cap period), last enacted and
    last recommended rates."""
    from models.safety import readings_to_restore

    mv = repo.get_model_version(db, row.model_version_id)
    if mv is None:
        raise RuntimeError(f"session {row.id} points at a missing model version {row.model_version_id}")
    count = max(
        RESTORE_READINGS,
        readings_to_restore(
            sample_interval_s=row.sample_interval_s,
            volume_period_min=PatientSettings.model_validate(row).safety.volume_period_min,
        ),
    )
    recent = repo.recent_readings(db, row.id, count)
    infusion = repo.last_infusion(db, row.id)
    last_enacted = None
    if infusion is not None and (not recent or infusion.started_at >= recent[-1].time):
        last_enacted = infusion.rate_ml_min
    latest = repo.latest_recommendation(db, row.id)
    if latest is None:
        return Snapshot(row, mv, recent, last_enacted, None)
    return Snapshot(row, mv, recent, last_enacted, latest.rate_ml_min, latest.after_seq)


def quarantine(ctx: ServiceContext, row: SessionRow, mv: ModelVersionRow, exc: Exception) -> NotReady:
    """Never run a patient on weights that are not the ones recorded: the session is refused (503
    model_integrity on every use), the failure logged and audited; the error to raise."""
    reason = f"model version {mv.version}: {exc}"
    ctx.registry.quarantined[row.id] = reason
    log.error("session %s NOT served: %s", row.id, exc)
    with ctx.db.write() as db:
        audit.record(
            db,
            None,
            "model.integrity_failed",
            at=ctx.clock.now(),
            session_id=row.id,
            model_version=mv.version,
            details={"error": str(exc)},
        )
    return NotReady(
        f"the session's stored weights failed their integrity check ({reason})", code="model_integrity"
    )


def make(ctx: ServiceContext, snap: Snapshot) -> PatientRuntime:
    """A runtime from a snapshot, not registered; NotReady (and quarantine) if the weights fail sha256."""
    try:
        model = ctx.registry.model_from_blob(snap.version.id, snap.version.weights, snap.version.sha256)
    except weights.IntegrityError as exc:
        raise quarantine(ctx, snap.row, snap.version, exc) from exc
    return ctx.registry.make(
        snap.row,
        model=model,
        model_version=snap.version.version,
        recent=snap.recent,
        last_enacted_rate_ml_min=snap.last_enacted_rate_ml_min,
        last_recommended_rate_ml_min=snap.last_recommended_rate_ml_min,
        last_recommendation_seq=snap.last_recommendation_seq,
    )


def _open_snapshot(ctx: ServiceContext, session_id: str) -> Snapshot | None:
    with ctx.db.read() as db:
        row = repo.get_session(db, session_id)
        if row is None or row.status != "open":
            return None
        return snapshot(db, row)


def load(ctx: ServiceContext, session_id: str) -> PatientRuntime | None:
    """A registry miss: the open session loaded from the database and registered (or the runtime another
    thread registered meanwhile); None if the session is closed, unknown or quarantined."""
    if session_id in ctx.registry.quarantined:
        return None
    snap = _open_snapshot(ctx, session_id)
    if snap is None:
        return None
    runtime = ctx.registry.install(make(ctx, snap))
    metrics.RUNTIME_LOADS.labels("miss").inc()
    log.info("loaded session %s at model version %s (registry miss)", session_id, runtime.model_version)
    return runtime


def get_or_load(ctx: ServiceContext, session_id: str) -> PatientRuntime | None:
    return ctx.registry.get(session_id) or load(ctx, session_id)


def drop(ctx: ServiceContext, runtime: PatientRuntime) -> None:
    """The session was closed (here or elsewhere): no ingest may follow on this runtime (lock held)."""
    runtime.open = False
    ctx.registry.discard(runtime)


def rebuild(ctx: ServiceContext, runtime: PatientRuntime) -> None:
    """Rebuild ``runtime`` in place from the database (caller holds its lock). Conflict session_closed
    if the session was closed meanwhile; NotReady model_integrity if its stored weights fail their check."""
    snap = _open_snapshot(ctx, runtime.session_id)
    if snap is None:
        drop(ctx, runtime)
        raise Conflict("the session is closed", code="session_closed")
    try:
        fresh = make(ctx, snap)
    except NotReady:
        drop(ctx, runtime)
        raise
    runtime.adopt(fresh)
    metrics.RUNTIME_LOADS.labels("stale").inc()
    log.info(
        "rebuilt session %s from the database (last seq %s, model version %s, revision %d)",
        runtime.session_id,
        runtime.last_seq,
        runtime.model_version,
        runtime.revision,
    )


def invalidate(runtime: PatientRuntime) -> None:
    """The runtime's memory ran ahead of the database (a batch failed before its commit, lock held): its
    stamp no longer matches any stored one, so the next ``refresh`` rebuilds it."""
    runtime.revision = -1


def is_current(ctx: ServiceContext, runtime: PatientRuntime) -> bool:
    return read_stamp(ctx, runtime.session_id) == stamp_of(runtime)


def raise_if_stale(ctx: ServiceContext, runtime: PatientRuntime) -> None:
    """On a shared database: ``StaleRuntime`` if the stored stamp moved past this copy (one read). For
    answers an optimistic ingest gives without reaching the conditional append (a refused batch, a
    batch of repeats): they must not be judged against a stale copy."""
    if database_shared(ctx) and not is_current(ctx, runtime):
        raise StaleRuntime(runtime.session_id)


def database_shared(ctx: ServiceContext) -> bool:
    """Whether other instances may write this database (RDSS_SHARED_DATABASE; default: not on SQLite)."""
    shared = ctx.settings.shared_database
    return shared if shared is not None else ctx.db.backend != "sqlite"


def refresh(ctx: ServiceContext, runtime: PatientRuntime, *, optimistic: bool = False) -> None:
    """Make ``runtime`` current (caller holds its lock): one read of the stored stamp; a rebuild if it
    differs (another instance took readings, swapped the model, changed settings or closed it). The sole
    instance of a database only checks a runtime it marked behind itself (``invalidate``).

    ``optimistic`` (the ingest path, whose conditional append checks the same stamp at its commit and
    raises ``StaleRuntime``): no read here either; a stale copy costs one wasted solve and a rebuild
    when it happens, instead of a round trip before every batch when it does not."""
    if not runtime.open:
        raise Conflict("the session is closed", code="session_closed")
    if optimistic or not database_shared(ctx):
        if runtime.revision < 0:
            rebuild(ctx, runtime)
        return
    if not is_current(ctx, runtime):
        rebuild(ctx, runtime)


def fresh_elsewhere(ctx: ServiceContext, runtime: PatientRuntime, server_now_s: float) -> bool:
    """The copy looks silent, but the stored stream is newer and not stale by the copy's own rule
    (readings arrive through another worker or instance): one indexed read instead of a rebuild, then
    none until that newest reading would go stale. False when unsure: the caller rebuilds and judges."""
    if runtime.fresh_elsewhere_until_s > server_now_s:
        return True
    with ctx.db.connection() as conn:
        newest = repo.newest_reading_times(conn, runtime.session_id)
    if newest is None or runtime.last_seq is None or newest[0] <= runtime.last_seq:
        return False
    _, time, received_at = newest
    seen_s = (received_at if runtime.settings.readings_clock else time).timestamp()
    until_s = seen_s + runtime.safety.monitor.cfg.stale_after_s
    if not seen_s <= server_now_s < until_s:  # stale there too, or a future time: judge it exactly
        return False
    runtime.fresh_elsewhere_until_s = until_s
    return True


def note_revision(runtime: PatientRuntime, revision: int) -> None:
    """After this instance bumped the stored revision (lock held): the runtime reflects the change only if
    nobody else's came in between; otherwise it stays behind and the next check rebuilds it."""
    if revision == runtime.revision + 1:
        runtime.revision = revision
