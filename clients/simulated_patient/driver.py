"""Driving simulated patients against the service in closed loop, over HTTP or WebSocket.

One step of one patient (k = step index, t_k = k * 0.1 min of simulated time):

1. send reading ``seq = k`` with the measured MAP ``y_k`` and the rate delivered over
   ``[t_k-1, t_k)``;
2. take the answer: a recommendation, or none while the encoder window fills;
3. choose ``u_k``: 0 before the scenario's controller start (30 min: hemorrhage, then no infusion, as
   in the paper), afterwards the recommended rate (the last one is held if none came); a rate change
   is reported to the service as an enacted infusion, as a pump would;
4. advance the patient by one interval under ``u_k`` (and the scheduled bleed).

Clocks. With ``clock = "server"`` (the default) the service checks reading times against its own clock
(future readings are flagged, old ones make recommendations stale), so readings carry the wall-clock
time at which they are sent. With ``clock = "readings"`` the session runs on the readings' own times
(``safety.clock = "readings"``): reading k is stamped ``start + k * 6 s`` of simulated time, the
session keeps its 6-s interval and the paper's fine-tune schedule, and the patient can run as fast as
the answers come (``accelerate = inf``) with a fresh recommendation every step.
At ``accelerate = 1`` a reading goes out every 6 s, as at the bedside; at ``accelerate = a`` every
``6/a`` s, and the session's ``sample_interval_s`` is set to that interval (the service allows 1-60 s;
for ``a`` > 6 it stays at 1 s and readings simply come faster than it, which the service accepts);
``accelerate = inf`` sends each reading as soon as the previous answer arrived, on a 6-s session.
The simulated time of a step is always ``k * 0.1`` min: the model takes one step per reading
whatever the wall clock does.

``start_min`` fast-forwards the scenario locally (no server); the patient's first request is then the
last 20 readings as one batch (the newest stamped now, one sample interval apart), so the service
recommends from the first live reading on, one interval later (the load test uses this to measure
steady state rather than warm-up).

Latency is measured from each reading's *scheduled* send time to its answer. A patient has one reading
in flight at a time; when an answer comes more than one interval late, the ticks that passed are not
sent as a backlog but counted as *missed readings* (the patient lives through them at the running
rate and sends its current reading at the next tick), as a monitor showing the latest value would.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, Protocol

from clients.bedside.client import AsyncBedsideClient
from clients.bedside.errors import BedsideError, ServiceError
from clients.bedside.types import ReadingIn, Recommendation
from clients.simulated_patient.patients import SimulatedPatient
from clients.stream.client import StreamClient

DT_MIN = 0.1
REAL_INTERVAL_S = 6.0
ENCODER_WINDOW = 20
MIN_SAMPLE_INTERVAL_S = 1.0
MAX_SAMPLE_INTERVAL_S = 60.0
RATE_REPORT_THRESHOLD_ML_MIN = 0.05  # smaller changes are not reported as a new enacted infusion


@dataclass(frozen=True)
class DriveConfig:
    duration_min: float = 180.0
    start_min: float = 0.0
    control_start_min: float | None = None  # None: the scenario's own (30 min)
    accelerate: float = 1.0
    transport: str = "http"
    controller: str = "srbf"
    mode: str = "closed_loop"
    record_infusions: bool = True
    fine_tune: bool = False
    request_timeout_s: float = 30.0
    clock: str = "server"  # "server": wall-clock stamps; "readings": simulated time (replay speed)
    fine_tune_seed: int | None = None  # the session's fine_tune.seed (reproducible runs)

    def __post_init__(self) -> None:
        if self.clock not in ("server", "readings"):
            raise ValueError(f"clock must be 'server' or 'readings', got {self.clock!r}")
        if self.transport not in ("http", "ws"):
            raise ValueError(f"transport must be 'http' or 'ws', got {self.transport!r}")
        if not self.accelerate > 0:
            raise ValueError(f"accelerate must be > 0 (inf = as fast as possible), got {self.accelerate}")
        if not 0 <= self.start_min < self.duration_min:
            raise ValueError(f"need 0 <= start_min < duration_min, got {self.start_min}, {self.duration_min}")

    @property
    def interval_s(self) -> float:
        """Wall seconds between two readings of one patient (0 = as soon as the answer came)."""
        return 0.0 if math.isinf(self.accelerate) else REAL_INTERVAL_S / self.accelerate

    @property
    def sample_interval_s(self) -> float:
        """The session's nominal interval: readings may come faster (never flagged), not slower.
        On the readings clock it is the simulated 6 s whatever the wall pace."""
        if self.clock == "readings":
            return REAL_INTERVAL_S
        interval = self.interval_s or REAL_INTERVAL_S
        return min(MAX_SAMPLE_INTERVAL_S, max(MIN_SAMPLE_INTERVAL_S, interval))


@dataclass(frozen=True)
class StepRecord:
    seq: int
    time_min: float
    map_mmhg: float
    map_true_mmhg: float
    delivered_rate_ml_min: float
    status: str
    recommendation: Recommendation | None
    enacted_rate_ml_min: float
    latency_ms: float


@dataclass
class PatientRun:
    patient: SimulatedPatient
    session_id: str | None = None
    steps: list[StepRecord] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)
    infusions_recorded: int = 0
    missed_readings: int = 0  # ticks that passed while waiting for an answer: not sent (see run_live)
    stream_reconnects: int = 0

    @property
    def recommendations(self) -> list[Recommendation]:
        return [s.recommendation for s in self.steps if s.recommendation is not None]

    def summary(self) -> dict[str, Any]:
        recs = self.recommendations
        return {
            "label": self.patient.label,
            "session_id": self.session_id,
            "steps": len(self.steps),
            "recommendations": len(recs),
            "errors": dict(self.errors),
            "infusions_recorded": self.infusions_recorded,
            "missed_readings": self.missed_readings,
            "final_time_min": self.steps[-1].time_min if self.steps else None,
            "final_map_true_mmhg": round(self.steps[-1].map_true_mmhg, 2) if self.steps else None,
            "model_versions": sorted({r.model_version for r in recs}),
        }


class DriveObserver(Protocol):
    def on_step(self, index: int, record: StepRecord) -> None: ...

    def on_error(self, index: int, kind: str) -> None: ...


class _NullObserver:
    def on_step(self, index: int, record: StepRecord) -> None:
        pass

    def on_error(self, index: int, kind: str) -> None:
        pass


def error_kind(exc: BaseException) -> str:
    if isinstance(exc, ServiceError):
        return f"{exc.status_code}:{exc.error}"
    return type(exc).__name__


def session_options(config: DriveConfig, patient: SimulatedPatient) -> dict[str, Any]:
    scale = config.sample_interval_s / REAL_INTERVAL_S  # wall minutes per simulated minute
    fine_tune: dict[str, Any] = {"enabled": config.fine_tune}
    if config.fine_tune:
        fine_tune.update(
            start_min=60.0 * scale, every_min=30.0 * scale, stop_min=150.0 * scale, window_min=30.0 * scale
        )
    if config.fine_tune_seed is not None:
        fine_tune["seed"] = config.fine_tune_seed
    options: dict[str, Any] = {
        "controller": config.controller,
        "mode": config.mode,
        "sample_interval_s": config.sample_interval_s,
        "fine_tune": fine_tune,
    }
    if config.clock == "readings":
        options["safety"] = {"clock": "readings"}
    return options


class _Clock:
    """Reading timestamps. Server clock: wall time that never goes backwards (the service rejects
    decreasing times). Readings clock: simulated time, ``start + k * 6 s`` for step k."""

    def __init__(self, readings_clock: bool = False) -> None:
        self._last = datetime.fromtimestamp(0, UTC)
        self.readings_clock = readings_clock
        self.start = datetime.now(UTC)

    def now(self) -> datetime:
        now = datetime.now(UTC)
        if now <= self._last:
            now = self._last + timedelta(microseconds=1)
        self._last = now
        return now

    def stamp(self, k: int) -> datetime:
        """The time of step k's reading."""
        if self.readings_clock:
            return self.start + timedelta(seconds=k * REAL_INTERVAL_S)
        return self.now()


@dataclass
class _LiveState:
    """A patient between steps: its session, latest measurement and the rate running now."""

    run: PatientRun
    clock: _Clock
    measured: float
    previous_rate: float
    k: int
    history: list[tuple[float, float]] = field(default_factory=list)  # fast-forwarded (MAP, rate) to prime


async def prepare_patient(
    index: int,
    sim: SimulatedPatient,
    client: AsyncBedsideClient,
    config: DriveConfig,
    observer: DriveObserver,
) -> _LiveState:
    """Open the session and fast-forward the patient to ``start_min`` locally (not timed)."""
    run = PatientRun(sim)
    try:
        session = await client.create_session(sim.label, sim.weight_kg, **session_options(config, sim))
    except BedsideError as exc:
        _count(run, observer, index, error_kind(exc))
        return _LiveState(run, _Clock(config.clock == "readings"), math.nan, 0.0, -1)
    run.session_id = session.id
    patient = sim.patient
    measured = patient.reset()
    history: list[tuple[float, float]] = []  # (measured MAP, rate delivered over the interval before it)
    k = 0
    # No infusion before the controller starts (hemorrhage, then a pause), as in the protocol.
    while k < round(config.start_min / DT_MIN):
        history.append((measured, 0.0))
        measured = patient.step(0.0)
        k += 1
    return _LiveState(run, _Clock(config.clock == "readings"), float(measured), 0.0, k, history)


def _count(run: PatientRun, observer: DriveObserver, index: int, kind: str) -> None:
    run.errors[kind] = run.errors.get(kind, 0) + 1
    observer.on_error(index, kind)


async def run_live(
    index: int,
    state: _LiveState,
    client: AsyncBedsideClient,
    config: DriveConfig,
    *,
    base_url: str,
    token: str,
    observer: DriveObserver,
    start_delay_s: float = 0.0,
    stop_at: float | None = None,
) -> PatientRun:
    """The timed closed loop, until ``duration_min`` of simulated time or the ``stop_at`` loop time."""
    run = state.run
    if run.session_id is None:
        return run
    session_id = run.session_id
    loop = asyncio.get_running_loop()
    patient = run.patient.patient
    control_start = (
        config.control_start_min
        if config.control_start_min is not None
        else patient.scenario.control_start_min
    )
    n_steps = round(config.duration_min / DT_MIN)
    measured, previous_rate, k = state.measured, state.previous_rate, state.k
    stream: StreamClient | None = None
    try:
        if start_delay_s > 0:
            await asyncio.sleep(start_delay_s)
        t0 = loop.time()
        if state.history:
            # The fast-forwarded window goes out as one batch, ending now; the live readings follow
            # at the next tick, so the service sees one steady cadence from here on.
            try:
                await _prime(client, session_id, state.history, k, state.clock, config.sample_interval_s)
            except BedsideError as exc:
                _count(run, observer, index, "prime:" + error_kind(exc))
            t0 += config.interval_s
        if config.transport == "ws":
            stream = StreamClient(base_url, session_id, token)
            await stream.start()
        last_reported: float | None = None
        live = 0
        while k <= n_steps:
            scheduled = t0 + live * config.interval_s
            if stop_at is not None and scheduled >= stop_at:
                break
            delay = scheduled - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            sent_at = scheduled if config.interval_s > 0 else loop.time()
            reading = ReadingIn(k, state.clock.stamp(k), float(measured), float(previous_rate))
            try:
                status, recommendation = await _send(client, stream, session_id, reading, config)
            except BedsideError as exc:
                _count(run, observer, index, error_kind(exc))
                status, recommendation = "error", None
            latency_ms = (loop.time() - sent_at) * 1000.0
            time_min = k * DT_MIN
            if time_min < control_start:
                rate = 0.0
            elif recommendation is not None:
                rate = recommendation.rate_ml_min
            else:
                rate = previous_rate  # no answer: the pump keeps running at the last rate
            changed = last_reported is None or abs(rate - last_reported) >= RATE_REPORT_THRESHOLD_ML_MIN
            if config.record_infusions and time_min >= control_start and changed:
                try:
                    await client.record_infusion(
                        session_id,
                        rate,
                        by="simulated-pump",
                        recommendation_id=recommendation.id if recommendation is not None else None,
                    )
                    run.infusions_recorded += 1
                    last_reported = rate
                except BedsideError as exc:
                    _count(run, observer, index, "infusion:" + error_kind(exc))
            if status != "error":
                record = StepRecord(
                    seq=k,
                    time_min=round(time_min, 6),
                    map_mmhg=float(measured),
                    map_true_mmhg=float(patient.map_true_mmhg),
                    delivered_rate_ml_min=float(previous_rate),
                    status=status,
                    recommendation=recommendation,
                    enacted_rate_ml_min=rate,
                    latency_ms=latency_ms,
                )
                run.steps.append(record)
                observer.on_step(index, record)
            if k == n_steps:
                break
            measured = patient.step(rate)
            previous_rate = rate
            k += 1
            live += 1
            # Like a monitor with one request in flight, a patient whose answer came more than an
            # interval late does not send the backlog: it lives through the missed ticks at the
            # running rate and sends its current reading at the next tick (seq jumps accordingly).
            while (
                config.interval_s > 0 and k < n_steps and t0 + (live + 1) * config.interval_s <= loop.time()
            ):
                measured = patient.step(rate)
                k += 1
                live += 1
                run.missed_readings += 1
    except BedsideError as exc:  # the stream could not be opened, or stopped for good
        _count(run, observer, index, error_kind(exc))
    except (ConnectionError, TimeoutError, OSError) as exc:
        _count(run, observer, index, type(exc).__name__)
    finally:
        if stream is not None:
            run.stream_reconnects = stream.reconnects
            await stream.close()
    return run


async def _prime(
    client: AsyncBedsideClient,
    session_id: str,
    history: list[tuple[float, float]],
    next_seq: int,
    clock: _Clock,
    sample_interval_s: float,
) -> None:
    """Send the last encoder window of the fast-forwarded history as one batch, the newest stamped now."""
    window = history[-ENCODER_WINDOW:]
    first_seq = next_seq - len(window)
    now = clock.now()

    def stamp(j: int) -> datetime:
        if clock.readings_clock:
            return clock.stamp(first_seq + j)
        return now - timedelta(seconds=sample_interval_s * (len(window) - 1 - j))

    readings = [
        ReadingIn(first_seq + j, stamp(j), float(map_mmhg), float(rate))
        for j, (map_mmhg, rate) in enumerate(window)
    ]
    await client.post_readings(session_id, readings)


async def _send(
    client: AsyncBedsideClient,
    stream: StreamClient | None,
    session_id: str,
    reading: ReadingIn,
    config: DriveConfig,
) -> tuple[str, Recommendation | None]:
    if stream is None:
        result = await client.post_readings(session_id, [reading])
        return result.status, result.recommendation
    try:
        outcome = await stream.submit(reading, timeout_s=config.request_timeout_s)
    except TimeoutError:
        from clients.bedside.errors import RequestTimeout

        raise RequestTimeout(f"no answer to reading {reading.seq} over the stream in time") from None
    return outcome.ack.status, outcome.recommendation


async def drive_patients(
    patients: Sequence[SimulatedPatient],
    config: DriveConfig,
    *,
    base_url: str,
    token: str,
    observer: DriveObserver | None = None,
    duration_s: float | None = None,
    stagger: bool = True,
    max_connections: int = 100,
    setup_concurrency: int = 16,
    on_live: Callable[[], None] | None = None,
) -> list[PatientRun]:
    """Open every session first (untimed), then run all patients concurrently on one connection pool.

    Live starts are spread evenly over one reading interval (``stagger``) so that the load is steady
    rather than a burst every 6 s; ``duration_s`` bounds the live phase in wall time.
    """
    observer = observer or _NullObserver()
    loop = asyncio.get_running_loop()
    gate = asyncio.Semaphore(setup_concurrency)
    async with AsyncBedsideClient(
        base_url, token, timeout_s=config.request_timeout_s, max_connections=max_connections
    ) as client:

        async def prepare(i: int, sim: SimulatedPatient) -> _LiveState:
            async with gate:
                return await prepare_patient(i, sim, client, config, observer)

        states = await asyncio.gather(*(prepare(i, sim) for i, sim in enumerate(patients)))
        if on_live is not None:
            on_live()
        stop_at = None if duration_s is None else loop.time() + duration_s
        spread = config.interval_s if stagger else 0.0
        tasks = [
            asyncio.create_task(
                run_live(
                    i,
                    state,
                    client,
                    config,
                    base_url=base_url,
                    token=token,
                    observer=observer,
                    start_delay_s=spread * i / len(patients),
                    stop_at=stop_at,
                )
            )
            for i, state in enumerate(states)
            if state is not None
        ]
        try:
            return list(await asyncio.gather(*tasks))
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
