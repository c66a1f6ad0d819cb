"""The ingest path, one batch at a time under the session's lock:

validate (seq, idempotency, time) -> safety monitor
-> controller in the compute pool with a timeout -> safety supervisor (caps, fallback, alarms) -> commit
the readings, the recommendation and the alarms in one transaction (now the readings are acknowledged)
-> publish frames -> maybe schedule a fine-tune.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.db import repositories as repo
from app.db.tables import AlarmRow, ReadingRow, RecommendationRow
from app.errors import Conflict, Invalid, NotReady, ServiceError
from app.ids import new_id
from app.observability import metrics
from app.runtime.patient import PatientRuntime
from app.schemas.enums import Role
from app.schemas.readings import IngestOut, ReadingIn, ReadingResult
from app.schemas.recommendations import CapOut, ReasonOut, RecommendationOut, SolverInfo
from app.schemas.stream import StaleFallback
from app.services import alarms, cache, finetune, frames
from app.services.alarms import utc_from_s
from app.services.auth import Principal
from app.services.context import ServiceContext
from app.services.session_clock import session_now
from app.services.sessions import open_runtime_checked
from app.services.timecheck import check_seq, check_time
from models.safety import Reading, ReasonCode, SafetyDecision

INGEST_ROLES: tuple[Role, ...] = ("admin", "clinician", "device")
# Tries of one batch when another instance keeps committing between the freshness check and the append.
INGEST_ATTEMPTS = 3
# Rebuilds of a cached copy that looks stale to the watchdog before it concludes readings arrive elsewhere.
STALE_REBUILDS = 3
RESCUE_CONTROLLER = "safety-rescue"  # what produced a profound-hypotension rescue: not the model


def _same(reading: ReadingIn, row: ReadingRow) -> bool:
    return (
        row.time == reading.time
        and row.map_mmhg == reading.map_mmhg
        and row.delivered_rate_ml_min == reading.delivered_rate_ml_min
    )


def ingest(
    ctx: ServiceContext, principal: Principal, session_id: str, batch: Sequence[ReadingIn]
) -> IngestOut:
    if len(batch) > ctx.settings.max_batch_readings:
        raise Invalid(f"at most {ctx.settings.max_batch_readings} readings per batch", field="readings")
    runtime = open_runtime_checked(ctx, principal, session_id, *INGEST_ROLES)
    with runtime.lock:
        # The runtime is this instance's cache of the stored session. It is checked against the stored
        # stamp where that matters, not before every batch: the conditional append checks the stamp at
        # its commit, and if another instance moved the session on (readings, a model swap, settings,
        # a close) it writes nothing and raises StaleRuntime: rebuild, try again. Answers that do not
        # reach the append (a refused batch, repeats) read the stamp first (cache.raise_if_stale).
        cache.refresh(ctx, runtime, optimistic=True)
        for attempt in range(1, INGEST_ATTEMPTS + 1):
            try:
                return _ingest_locked(ctx, principal, runtime, batch)
            except cache.StaleRuntime:
                if attempt == INGEST_ATTEMPTS:
                    break
                cache.rebuild(ctx, runtime)
    raise Conflict(
        f"the session's stored readings kept moving past this instance's view ({INGEST_ATTEMPTS} attempts; "
        "another writer)",
        code="seq_out_of_order",
    )


def _ingest_locked(
    ctx: ServiceContext, principal: Principal, runtime: PatientRuntime, batch: Sequence[ReadingIn]
) -> IngestOut:
    try:
        new, duplicates = _classify(ctx, runtime, batch)
    except ServiceError:
        cache.raise_if_stale(ctx, runtime)  # judged against a stale copy: rebuild and judge again
        raise
    if not new:
        cache.raise_if_stale(ctx, runtime)
        metrics.DUPLICATES.inc(len(duplicates))
        return _original_result(ctx, runtime, batch, duplicates)
    # The safety monitor learns from each reading before the commit; if anything fails before the
    # commit is done (a value the database refuses, a full disk), the batch was never accepted and
    # the monitor must not remember it (else the re-posted readings come back time_not_increasing).
    # Rather than copy the monitor before every batch (~1.5 ms, a third of the CPU around the solve),
    # a failed batch rebuilds the runtime from what is stored, as a restart would.
    try:
        return _process(ctx, principal, runtime, new, duplicates)
    except cache.StaleRuntime:
        cache.invalidate(runtime)  # the caller rebuilds and retries
        raise
    except BaseException:
        if runtime.last_seq is None or runtime.last_seq < new[-1].seq:  # not committed
            cache.invalidate(runtime)  # if the rebuild fails too (database down), the next batch's does
            with contextlib.suppress(Exception):
                cache.rebuild(ctx, runtime)
        raise


def _classify(
    ctx: ServiceContext, runtime: PatientRuntime, batch: Sequence[ReadingIn]
) -> tuple[list[ReadingIn], list[ReadingIn]]:
    for i in range(1, len(batch)):
        if batch[i].seq <= batch[i - 1].seq:
            raise Conflict(
                "seq must be strictly increasing within a batch",
                field=f"readings.{i}.seq",
                code="seq_out_of_order",
            )
    stored: dict[int, ReadingRow] = {}
    # Every stored seq is <= last_seq (the runtime advances it after each commit), so a batch wholly
    # after it cannot hold a duplicate and needs no lookup.
    if runtime.last_seq is None or batch[0].seq <= runtime.last_seq:
        with ctx.db.read() as db:
            stored = repo.readings_by_seq(db, runtime.session_id, [r.seq for r in batch])
    new: list[ReadingIn] = []
    duplicates: list[ReadingIn] = []
    # The session clock is the newest *placed* reading: a flagged future time never moves it.
    placed = runtime.safety.monitor.last_time_s
    previous_seq = runtime.last_seq
    server_now_s = ctx.clock.now().timestamp()
    server_clock = not runtime.settings.readings_clock
    future_after_s = server_now_s + ctx.settings.future_tolerance_s
    for i, reading in enumerate(batch):
        row = stored.get(reading.seq)
        if row is not None:
            if not _same(reading, row):
                raise Conflict(
                    f"seq {reading.seq} is already stored with a different payload",
                    field=f"readings.{i}.seq",
                    code="seq_conflict",
                )
            if new:
                raise Conflict(
                    "a stored seq cannot follow a new one", field=f"readings.{i}.seq", code="seq_out_of_order"
                )
            duplicates.append(reading)
            continue
        if runtime.last_seq is not None and reading.seq <= runtime.last_seq:
            raise Conflict(
                f"seq {reading.seq} is not after the last stored seq {runtime.last_seq}",
                field=f"readings.{i}.seq",
                code="seq_out_of_order",
            )
        check_seq(reading.seq, previous_seq, f"readings.{i}.seq")
        time_s = check_time(
            reading.time,
            placed_s=placed,
            server_now_s=server_now_s,
            server_clock=server_clock,
            field=f"readings.{i}.time",
        )
        if not (server_clock and time_s > future_after_s):  # a future reading is stored, flagged, not placed
            placed = time_s
        previous_seq = reading.seq
        new.append(reading)
    return new, duplicates


def _original_result(
    ctx: ServiceContext, runtime: PatientRuntime, batch: Sequence[ReadingIn], duplicates: list[ReadingIn]
) -> IngestOut:
    """A batch of repeats: the result computed after its latest seq, nothing stored."""
    last = batch[-1].seq
    now = session_now(ctx, runtime)
    with ctx.db.read() as db:
        rec = repo.recommendation_after_seq(db, runtime.session_id, last)
        rows = repo.readings_by_seq(db, runtime.session_id, [r.seq for r in duplicates])
        window = runtime.safety.encoder_window()
        return IngestOut(
            accepted=0,
            duplicates=len(duplicates),
            last_seq=runtime.last_seq if runtime.last_seq is not None else last,
            status="ok" if rec is not None else "warming_up",
            readings_needed=0 if rec is not None else window.readings_needed,
            readings=[
                ReadingResult(seq=r.seq, duplicate=True, quality_flags=list(rows[r.seq].quality_flags))
                for r in duplicates
            ],
            recommendation=RecommendationOut.from_row(rec, now) if rec is not None else None,
        )


def _process(
    ctx: ServiceContext,
    principal: Principal,
    runtime: PatientRuntime,
    new: list[ReadingIn],
    duplicates: list[ReadingIn],
) -> IngestOut:
    started = time.perf_counter()
    now = ctx.clock.now()
    server_now_s = now.timestamp()
    readings_clock = runtime.settings.readings_clock
    safety = runtime.safety
    rows: list[ReadingRow] = []
    placed: list[ReadingIn] = []  # readings placed in time (a flagged future/repeated time is not)
    verdict = None
    for reading in new:
        delivered = reading.delivered_rate_ml_min
        effective = delivered if delivered is not None else (safety.last_enacted_rate_ml_min or 0.0)
        time_s = reading.time.timestamp()
        before = safety.monitor.last_time_s
        verdict = safety.observe(
            Reading(
                seq=reading.seq,
                time_s=time_s,
                map_mmhg=reading.map_mmhg,
                delivered_rate_ml_min=effective,
                received_s=None if readings_clock else server_now_s,
            ),
            # readings clock: each reading is "now" when it arrives (replay faster than real time)
            now_s=time_s if readings_clock else server_now_s,
        )
        if safety.monitor.last_time_s != before:
            placed.append(reading)
        rows.append(
            ReadingRow(
                session_id=runtime.session_id,
                seq=reading.seq,
                time=reading.time,
                map_mmhg=reading.map_mmhg,
                delivered_rate_ml_min=delivered,
                received_at=now,
                quality_flags=verdict.codes(),
                used_by_model=verdict.usable,
            )
        )
    assert verdict is not None
    last_placed_s = safety.monitor.last_time_s
    now_s = last_placed_s if readings_clock and last_placed_s is not None else server_now_s
    clock_now = utc_from_s(now_s) if readings_clock else now

    # 1. Controller (only for the newest reading of the batch) and the safety supervisor.
    window = safety.encoder_window()
    outcome: Any = None
    if window.ready and verdict.run_controller:
        previous = safety.last_enacted_rate_ml_min or 0.0
        map_w, inf_w = window.map_window.copy(), window.infusion_window.copy()
        try:
            outcome = ctx.compute.run(
                lambda: runtime.solve(map_w, inf_w, previous), ctx.settings.solve_timeout_s
            )
            runtime.record_disturbance(new[-1].seq, outcome)
        except Exception as exc:  # timeout or solver crash: the supervisor turns it into a fallback
            outcome = exc
    decision = safety.decide(outcome, verdict, now_s=now_s)

    # 2. Commit the readings, the recommendation (when the window is full) and the alarms in one
    # transaction (one fsync): from here on the readings are acknowledged and survive a kill -9. No
    # answer or ack leaves before this commit; a crash before it loses only unacknowledged readings.
    rec_row = None
    # A rescue in profound hypotension is a recommendation even while the window is not full.
    if window.ready or decision.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION:
        rec_row = _recommendation_row(runtime, decision, outcome, new[-1], now, verdict.codes())
    first_time = runtime.first_reading_time or (placed[0].time if placed else None)

    def commit(db: Session) -> list[tuple[AlarmRow, bool]]:
        if not repo.append_readings(
            db,
            runtime.session_id,
            runtime.last_seq,
            rows,
            first_time,
            now,
            expected_revision=runtime.revision,
            expected_model_version_id=runtime.model_version_id,
        ):
            # Another instance committed since this runtime's stamp: nothing was written.
            raise cache.StaleRuntime(runtime.session_id)
        if rec_row is not None:
            repo.insert_rows(db, [rec_row])
        return alarms.store_specs(db, runtime.session_id, decision.alarms, now)

    # Group commit: other sessions' batches waiting at the same moment share the transaction and its
    # fsync; this returns only once it is committed.
    stored_alarms = ctx.db.write_grouped(commit)
    runtime.last_seq = new[-1].seq
    if placed:
        runtime.last_time = placed[-1].time
        if last_placed_s is not None:
            runtime.clock_anchor = (last_placed_s, server_now_s)
    runtime.first_reading_time = first_time
    runtime.last_delivered_rate_ml_min = new[-1].delivered_rate_ml_min
    alarms.note_stored(runtime, stored_alarms)

    # 3. Push frames, then maybe schedule a fine-tune (after the solve: a swap never races this step).
    served = frames.recommendation(rec_row, clock_now) if rec_row is not None else None
    if served is not None:
        ctx.broker.publish(runtime.session_id, served, previous_seq=runtime.last_recommendation_seq)
        runtime.last_recommendation_seq = served.seq
    alarms.publish(ctx, stored_alarms)
    if placed:  # the schedule runs on reading time (session minutes since the first placed reading)
        finetune.maybe_schedule(ctx, runtime, placed[-1].time)
    metrics.observe_ingest(rec_row, len(new), len(duplicates), started)

    flags_by_seq = {r.seq: list(r.quality_flags) for r in rows}
    return IngestOut(
        accepted=len(new),
        duplicates=len(duplicates),
        last_seq=new[-1].seq,
        status="ok" if served is not None else "warming_up",
        readings_needed=window.readings_needed,
        readings=[ReadingResult(seq=r.seq, duplicate=True, quality_flags=[]) for r in duplicates]
        + [ReadingResult(seq=r.seq, duplicate=False, quality_flags=flags_by_seq[r.seq]) for r in new],
        recommendation=served.recommendation if served is not None else None,
    )


def _finite(value: Any) -> float | None:
    return float(value) if isinstance(value, float | int) and math.isfinite(value) else None


def _recommendation_row(
    runtime: PatientRuntime,
    decision: SafetyDecision,
    outcome: Any,
    reading: ReadingIn,
    now: datetime,
    flags: list[str],
) -> RecommendationRow:
    result = None if decision.fallback or isinstance(outcome, BaseException) or outcome is None else outcome
    horizon: list[dict[str, Any]] = []
    solver = SolverInfo(
        status=None,
        message=None,
        iterations=None,
        solve_ms=None,
        cost_mode=None,
        disturbance_ml_min=None,
        disturbance_fitted=None,
        disturbance_change_detected=None,
        steady_state_rate_ml_min=None,
    )
    if outcome is not None and not isinstance(outcome, BaseException):
        solver = SolverInfo(
            status=str(outcome.solver_status),
            message=str(outcome.solver_message),
            iterations=int(outcome.iterations),
            solve_ms=float(outcome.solve_ms) if math.isfinite(outcome.solve_ms) else None,
            cost_mode=getattr(outcome, "cost_mode", None),
            disturbance_ml_min=_finite(getattr(outcome, "disturbance_ml_min", None)),
            disturbance_fitted=getattr(outcome, "disturbance_fitted", None),
            disturbance_change_detected=getattr(outcome, "disturbance_change_detected", None),
            steady_state_rate_ml_min=_finite(getattr(outcome, "steady_state_rate_ml_min", None)),
        )
    elif isinstance(outcome, BaseException):
        solver.message = f"{type(outcome).__name__}: {outcome}"
    reasons = [ReasonOut(code=r.code.value, level=r.level.value, message=r.detail) for r in decision.reasons]
    if result is not None:
        horizon = _horizon(result, runtime.settings.sample_interval_s / 60.0)
        # The controller's own binding limits come first; the caps after it follow in decision.reasons.
        reasons = [
            ReasonOut(code=b, level="info", message=f"controller first move bound by {b}")
            for b in result.bound
        ] + reasons
    caps = [
        CapOut(
            code=b.code.value,
            limit_ml_min=b.limit_ml_min,
            before_ml_min=b.before_ml_min,
            after_ml_min=b.after_ml_min,
            message=b.detail,
        )
        for b in decision.caps_bound
    ]
    return RecommendationRow(
        id=new_id("rec"),
        session_id=runtime.session_id,
        after_seq=reading.seq,
        rate_ml_min=float(decision.rate_ml_min),
        controller_rate_ml_min=decision.suggested_rate_ml_min,
        controller=(
            result.controller
            if result is not None
            else (
                RESCUE_CONTROLLER
                if decision.fallback_reason == ReasonCode.RESCUE_PROFOUND_HYPOTENSION
                else (decision.controller or runtime.controller.name)
            )
        ),
        mode=decision.mode.value,
        model_version=runtime.model_version,
        created_at=now,
        reading_time=reading.time,
        valid_until=utc_from_s(decision.valid_until_s),
        fallback=decision.fallback,
        fallback_reason=decision.fallback_reason.value if decision.fallback_reason else None,
        min_margin_mmhg=float(result.min_margin_mmhg) if result is not None else None,
        constraint_enforced=bool(result.constraint_enforced) if result is not None else False,
        constraint_satisfied=bool(result.constraint_satisfied) if result is not None else None,
        # the JSON columns hold the wire shapes of app/schemas/recommendations.py
        solver=solver.model_dump(),
        horizon=horizon,
        reasons=[r.model_dump() for r in reasons],
        caps_bound=[c.model_dump() for c in caps],
        quality_flags=list(flags),
    )


def _horizon(result: Any, dt_min: float) -> list[dict[str, Any]]:
    """The planned horizon in the wire shape of ``HorizonStep``, built as plain dicts: twenty models
    validated and dumped per reading cost more than the commit's SQL, and the served record is
    validated against ``HorizonStep`` when it is read (``RecommendationOut``)."""
    columns = zip(
        np.asarray(result.planned_ml_min, dtype=np.float64).tolist(),
        np.asarray(result.mean_mmhg, dtype=np.float64).tolist(),
        np.asarray(result.sigma_mmhg, dtype=np.float64).tolist(),
        np.asarray(result.lower_mmhg, dtype=np.float64).tolist(),
        np.asarray(result.margin_mmhg, dtype=np.float64).tolist(),
        strict=False,  # a controller may plan further than it predicts (PI): the predicted steps count
    )
    return [
        {
            "step": i + 1,
            "time_offset_min": round((i + 1) * dt_min, 9),
            "planned_rate_ml_min": planned,
            "predicted_map_mean_mmhg": mean,
            "predicted_map_sigma_mmhg": sigma,
            "lower_bound_mmhg": lower,
            "margin_mmhg": margin,
        }
        for i, (planned, mean, sigma, lower, margin) in enumerate(columns)
    ]


def stale_check(ctx: ServiceContext, runtime: PatientRuntime) -> None:
    """Watchdog: escalate unacknowledged urgent alarms; once per silent stretch, raise the stale alarm
    (the latest recommendation already expired). Runs on the session's clock."""
    if not runtime.lock.acquire(blocking=False):
        return  # an ingest is running: the stream is not stale
    try:
        now = ctx.clock.now()
        alarms.escalate_due(ctx, runtime, now)
        session_now_s = session_now(ctx, runtime).timestamp()
        if runtime.safety.is_stale(session_now_s) and cache.fresh_elsewhere(ctx, runtime, now.timestamp()):
            return  # readings arrive through another worker or instance: no rebuild needed to know
        decision = runtime.safety.check_stale(session_now_s)
        if decision is None or not decision.alarms:
            return
        # This cached copy may only look silent: another instance may be taking the readings. Judge on
        # the stored state (a stream that really stopped, on a dead instance too, still alarms).
        for _ in range(STALE_REBUILDS):
            if not runtime.open or cache.is_current(ctx, runtime):
                break
            try:
                cache.rebuild(ctx, runtime)
            except (Conflict, NotReady):
                return  # closed elsewhere, or quarantined: nothing to watch
            decision = runtime.safety.check_stale(session_now(ctx, runtime).timestamp())
            if decision is None or not decision.alarms:
                return
        else:
            return  # readings keep arriving elsewhere while this copy catches up: not stale
        if not runtime.open:
            return
        specs = decision.alarms
        stored = ctx.db.write_grouped(lambda db: alarms.store_specs(db, runtime.session_id, specs, now))
        alarms.note_stored(runtime, stored)
        # The stale decision is not a new recommendation (no new reading); its fallback rides on the frame.
        fallback = StaleFallback(
            rate_ml_min=decision.rate_ml_min,
            fallback_reason=decision.fallback_reason.value if decision.fallback_reason else None,
            mode=decision.mode.value,
            fresh=decision.fresh,
        )
        alarms.publish(ctx, stored, fallback)
    finally:
        runtime.lock.release()
