"""The load generator: N simulated patients on one event loop, one timer, callbacks, vectorised steps.

What one patient does is what ``clients.simulated_patient.driver`` does (same sessions, same priming,
same closed loop, same missed-reading rule), organised for cost rather than per patient:

* **One timer.** Patients are dealt round-robin into ``slots`` groups; the groups' ticks are spread
  evenly over one reading interval (a steady load, as the driver's stagger), so each tick handles
  ~N/slots patients. There is no task or sleep per patient.
* **Vectorised patients.** At its tick a group steps together (``patient_batch``: the cohort
  patients' physiology over numpy arrays; the scalar model for VPG draws) under each patient's
  running rate, i.e. the rate of its last answer (0 before the scenario's control start).
* **Lean wire.** Readings are formatted straight to JSON bytes and sent on keep-alive HTTP/1.1
  connections (``http_pool``) or the session's WebSocket (``ws_conn``); an answer is ``json.loads``-ed
  and only its status and recommended rate are read (no response models in the hot loop).

Step k of a patient (simulated time k * 0.1 min) is sent at its k-th live tick. Its first tick sends
the fast-forwarded encoder window as one batch (not timed: over HTTP a POST, over the WebSocket one
``readings`` frame on the session's stream); the live readings follow, one per tick.
Patients join over ``ramp_intervals`` reading intervals (each group's members spread evenly over
them), so the priming batches of a ward are spread over that many intervals.
Latency runs from the tick's scheduled time to the parsed answer. A patient with a reading still in
flight at its tick does not send: it lives through the tick at its running rate and the tick counts
as a **missed reading** (as in the driver: a monitor with one request in flight). A reading with no
answer after ``request_timeout_s`` counts as a ``RequestTimeout`` error.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import partial
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np

from clients.loadtest.http_pool import HttpPool
from clients.loadtest.patient_batch import FloatArray, IntArray, PatientBatch, make_batch
from clients.loadtest.ws_conn import StreamOpenError, WsConnection, open_stream
from clients.simulated_patient.driver import (
    DT_MIN,
    ENCODER_WINDOW,
    RATE_REPORT_THRESHOLD_ML_MIN,
    DriveConfig,
    session_options,
)
from clients.simulated_patient.patients import SimulatedPatient

DEFAULT_SLOTS = 60  # ticks per reading interval (100 ms apart at the real 6-s cadence)
# The patients join over 30 s (5 reading intervals at 6 s), not all in the first interval: a ward does
# not fast-forward 1000 encoder windows into the same 6 s, and the load test is not about that burst.
DEFAULT_RAMP_S = 30.0
AFFINITY_IDLE_S = 30.0  # a patient's connection is reused after up to this idle (reading interval: 6 s)


class Recorder(Protocol):
    """Where answers and errors go (``clients.loadtest.stats.LatencyRecorder``)."""

    def record(self, latency_ms: float, *, got_recommendation: bool) -> None: ...

    def record_error(self, kind: str) -> None: ...


@dataclass
class GeneratorResult:
    patients: int
    sessions_opened: int
    missed_readings: int
    stream_reconnects: int
    timeouts: int
    ticks: int
    http_connections_opened: int
    live_wall_s: float
    live_cpu_s: float
    setup_wall_s: float
    setup_cpu_s: float

    @classmethod
    def combined(cls, parts: Sequence[GeneratorResult]) -> GeneratorResult:
        """Several generators in one process (one per service instance): counts add up; the CPU figures
        are this process's over overlapping phases, so the largest is the process's, not their sum."""
        return cls(
            patients=sum(p.patients for p in parts),
            sessions_opened=sum(p.sessions_opened for p in parts),
            missed_readings=sum(p.missed_readings for p in parts),
            stream_reconnects=sum(p.stream_reconnects for p in parts),
            timeouts=sum(p.timeouts for p in parts),
            ticks=max(p.ticks for p in parts),
            http_connections_opened=sum(p.http_connections_opened for p in parts),
            live_wall_s=max(p.live_wall_s for p in parts),
            live_cpu_s=max(p.live_cpu_s for p in parts),
            setup_wall_s=max(p.setup_wall_s for p in parts),
            setup_cpu_s=max(p.setup_cpu_s for p in parts),
        )

    @property
    def cpu_share(self) -> float:
        """The generator's CPU time over wall time in the timed phase (1.0 = one core busy)."""
        return self.live_cpu_s / self.live_wall_s if self.live_wall_s > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "patients": self.patients,
            "sessions_opened": self.sessions_opened,
            "ticks": self.ticks,
            "http_connections_opened": self.http_connections_opened,
            "timed_phase": {
                "wall_s": round(self.live_wall_s, 3),
                "cpu_s": round(self.live_cpu_s, 3),
                "cpu_share_of_a_core": round(self.cpu_share, 4),
            },
            "setup": {"wall_s": round(self.setup_wall_s, 3), "cpu_s": round(self.setup_cpu_s, 3)},
        }


def _stamp(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")


def reading_json(seq: int, time_s: float, map_mmhg: float, rate_ml_min: float) -> str:
    """One reading as the service's JSON (``repr`` of a finite float is a JSON number)."""
    if not (math.isfinite(map_mmhg) and math.isfinite(rate_ml_min)):
        raise ValueError(f"reading {seq} is not finite: MAP {map_mmhg}, rate {rate_ml_min}")
    return (
        f'{{"seq":{seq},"time":"{_stamp(time_s)}","map_mmhg":{map_mmhg!r},'
        f'"delivered_rate_ml_min":{rate_ml_min!r}}}'
    )


@dataclass
class _Patients:
    """Per-patient state as flat arrays and lists (index = patient)."""

    n: int
    session_ids: list[str | None]
    readings_path: list[str]
    k: IntArray
    measured: FloatArray
    rate: FloatArray  # the running rate (enacted now, delivered over the coming interval)
    delivered: FloatArray  # the rate delivered over the interval that ended at the current reading
    window: FloatArray  # the last prime_readings measured values of the fast-forward
    in_flight: list[int]  # seq in flight, -1 if none
    sent_at: list[float]
    ack_status: list[str | None]
    got_rate: list[float | None]
    last_reported: list[float | None]
    streams: list[WsConnection | None]
    opening: list[bool] = field(default_factory=list)
    priming: list[bool] = field(default_factory=list)  # the in-flight request is the priming batch


def ramp_interval_count(ramp_s: float, interval_s: float) -> int:
    """The reading intervals the patients join over: ``ceil(ramp_s / interval_s)``, at least 1."""
    return max(1, math.ceil(ramp_s / interval_s - 1e-9))


class LoadGenerator:
    """Drives ``sims`` against ``base_url`` (see the module docstring); ``await run()`` once."""

    def __init__(
        self,
        sims: Sequence[SimulatedPatient],
        config: DriveConfig,
        *,
        base_url: str,
        token: str,
        recorder: Recorder,
        max_connections: int = 100,
        connection_affinity: bool = True,
        slots: int = DEFAULT_SLOTS,
        setup_concurrency: int = 16,
        ramp_intervals: int = 1,
        prime_readings: int = ENCODER_WINDOW,
    ) -> None:
        if not sims:
            raise ValueError("need at least one patient")
        if prime_readings < 1:
            raise ValueError(f"prime_readings must be >= 1, got {prime_readings}")
        # Readings of the fast-forward each patient sends as its priming batch: the encoder window by
        # default; the controller's whole history (170) makes the timed phase a steady state, in which
        # the disturbance estimate fits its full 15 min from the first live reading.
        self.prime_readings = prime_readings
        if config.interval_s <= 0:
            raise ValueError("the load generator needs a finite cadence (accelerate < inf)")
        self.sims = list(sims)
        self.config = config
        self.base_url = base_url
        self.token = token
        self.recorder = recorder
        self.max_connections = max_connections
        # Affinity: patient i always talks on connection i mod max_connections, as a bedside client
        # keeps its own connection (and so its server worker) from reading to reading. Without it the
        # patients share one pool and a reading goes out on whichever connection is free.
        self.connection_affinity = connection_affinity
        self.slots = max(1, min(slots, len(self.sims)))
        self.setup_concurrency = setup_concurrency
        if ramp_intervals < 1:
            raise ValueError(f"ramp_intervals must be >= 1, got {ramp_intervals}")
        # Patients join over this many reading intervals (a spawn rate): each primes in its own
        # interval, so the 20-reading priming batches of a whole ward do not land in one interval.
        self.ramp_intervals = ramp_intervals
        self.batch: PatientBatch = make_batch([s.patient for s in self.sims])
        n = len(self.sims)
        self.p = _Patients(
            n=n,
            session_ids=[None] * n,
            readings_path=[""] * n,
            k=np.zeros(n, dtype=np.intp),
            measured=np.zeros(n),
            rate=np.zeros(n),
            delivered=np.zeros(n),
            window=np.zeros((n, ENCODER_WINDOW)),
            in_flight=[-1] * n,
            sent_at=[0.0] * n,
            ack_status=[None] * n,
            got_rate=[None] * n,
            last_reported=[None] * n,
            streams=[None] * n,
            opening=[False] * n,
            priming=[False] * n,
        )
        self.missed = 0
        self.reconnects = 0
        self.timeouts = 0
        self.ticks = 0
        self._last_stamp = 0.0
        self._pool: HttpPool | None = None  # setup calls, and every request without affinity
        self._pools: list[HttpPool] = []  # with affinity: one single-connection pool per slot

    # ----------------------------------------------------------------------------------- setup

    def _now_stamp(self) -> float:
        """Wall time for a reading, never going backwards (the service refuses decreasing times)."""
        now = time.time()
        if now <= self._last_stamp:
            now = self._last_stamp + 1e-6
        self._last_stamp = now
        return now

    def _pool_for(self, i: int) -> HttpPool:
        """The connection patient ``i``'s readings go out on (see ``connection_affinity``)."""
        if self._pools:
            return self._pools[i % len(self._pools)]
        assert self._pool is not None
        return self._pool

    async def _call(self, method: str, path: str, body: bytes) -> tuple[int, bytes, str | None]:
        assert self._pool is not None
        future: asyncio.Future[tuple[int, bytes, str | None]] = asyncio.get_running_loop().create_future()

        def done(status: int, raw: bytes, error: str | None) -> None:
            if not future.done():
                future.set_result((status, raw, error))

        self._pool.request(method, path, body, done)
        return await asyncio.wait_for(future, self.config.request_timeout_s)

    async def _open_session(self, i: int, gate: asyncio.Semaphore) -> None:
        sim = self.sims[i]
        body = {"patient_label": sim.label, "weight_kg": sim.weight_kg, **session_options(self.config, sim)}
        async with gate:
            try:
                status, raw, error = await self._call("POST", "/v1/sessions", json.dumps(body).encode())
            except TimeoutError:
                status, raw, error = 0, b"", "RequestTimeout"
        if status == 201:
            sid = str(json.loads(raw)["id"])
            self.p.session_ids[i] = sid
            self.p.readings_path[i] = f"/v1/sessions/{sid}/readings"
        else:
            self.recorder.record_error(error or _error_kind(status, raw))

    def _fast_forward(self) -> None:
        """Every patient from t = 0 to ``start_min`` with no infusion, all at once (untimed)."""
        p = self.p
        measured = self.batch.reset()
        everyone = np.arange(p.n, dtype=np.intp)
        n_steps = round(self.config.start_min / DT_MIN)
        history = np.zeros((p.n, max(n_steps, 1)))
        zeros = np.zeros(p.n)
        for j in range(n_steps):
            history[:, j] = measured
            measured = self.batch.step(everyone, zeros)
        p.measured[:] = measured
        p.k[:] = n_steps
        width = min(self.prime_readings, n_steps)
        p.window = history[:, n_steps - width : n_steps] if n_steps else np.zeros((p.n, 0))

    async def _open_stream(self, i: int, since_seq: int | None) -> None:
        p = self.p
        sid = p.session_ids[i]
        assert sid is not None
        p.opening[i] = True
        try:
            p.streams[i] = await open_stream(
                self.base_url,
                sid,
                self.token,
                since_seq,
                partial(self._on_frame, i),
                partial(self._on_drop, i),
            )
        except StreamOpenError:
            self.recorder.record_error("ConnectionError")
        finally:
            p.opening[i] = False

    # ------------------------------------------------------------------------------------ run

    async def run(
        self,
        duration_s: float,
        on_live: Callable[[], None] | None = None,
        setup_timeout_s: float | None = None,
    ) -> GeneratorResult:
        """Open the sessions (and streams), fast-forward, then the timed phase for ``duration_s``."""
        parts = urlsplit(self.base_url)
        host, port = parts.hostname or "127.0.0.1", parts.port or 80
        self._pool = HttpPool(host, port, self.token, max_connections=self.max_connections)
        if self.connection_affinity:
            # kept open across the reading interval (the service keeps idle connections RDSS_KEEP_ALIVE_S);
            # one the server closed anyway is retried once on a new connection
            self._pools = [
                HttpPool(host, port, self.token, max_connections=1, idle_s=AFFINITY_IDLE_S)
                for _ in range(min(self.max_connections, self.p.n))
            ]
        wall0, cpu0 = time.monotonic(), time.process_time()
        try:
            gate = asyncio.Semaphore(self.setup_concurrency)
            await asyncio.gather(*(self._open_session(i, gate) for i in range(self.p.n)))
            self._fast_forward()
            live = [i for i in range(self.p.n) if self.p.session_ids[i] is not None]
            if self.config.transport == "ws":
                await asyncio.gather(*(self._open_with(gate, i) for i in live))
            groups = [np.asarray(live[s :: self.slots], dtype=np.intp) for s in range(self.slots)]
            if on_live is not None:
                on_live()
            wall1, cpu1 = time.monotonic(), time.process_time()
            await self._ticks(groups, time.monotonic() + duration_s)
            await self._drain()
            wall2, cpu2 = time.monotonic(), time.process_time()
        finally:
            self._close()
        return GeneratorResult(
            patients=self.p.n,
            sessions_opened=len(live),
            missed_readings=self.missed,
            stream_reconnects=self.reconnects,
            timeouts=self.timeouts,
            ticks=self.ticks,
            http_connections_opened=self._pool.connections_opened
            + sum(pool.connections_opened for pool in self._pools),
            live_wall_s=wall2 - wall1,
            live_cpu_s=cpu2 - cpu1,
            setup_wall_s=wall1 - wall0,
            setup_cpu_s=cpu1 - cpu0,
        )

    async def _open_with(self, gate: asyncio.Semaphore, i: int) -> None:
        async with gate:
            await self._open_stream(i, None)

    async def _ticks(self, groups: list[IntArray], stop_at: float) -> None:
        period = self.config.interval_s / self.slots
        # member r of a group of m joins in interval floor(r R / m): it primes then, and its first live
        # reading follows one interval later (fixed for the run: computed once, not at every tick)
        joined = [(np.arange(len(group)) * self.ramp_intervals) // max(len(group), 1) for group in groups]
        t0 = time.monotonic()  # not loop.time(): uvloop's clock ticks in whole milliseconds
        j = 0
        while True:
            scheduled = t0 + j * period
            if scheduled >= stop_at:
                return
            delay = scheduled - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            group = groups[j % self.slots]
            interval = j // self.slots
            if len(group) and interval > self.ramp_intervals:  # all joined, each had its first tick
                self._tick(group, scheduled, first=False)
            elif len(group):
                joins = joined[j % self.slots]
                if np.any(joins == interval):
                    self._prime(group[joins == interval])
                if np.any(joins == interval - 1):
                    self._tick(group[joins == interval - 1], scheduled, first=True)
                if np.any(joins < interval - 1):
                    self._tick(group[joins < interval - 1], scheduled, first=False)
            self.ticks += 1
            j += 1

    def _prime(self, group: IntArray) -> None:
        """The fast-forwarded encoder window as one batch per patient, the newest stamped now."""
        p = self.p
        interval = self.config.sample_interval_s
        for i in group.tolist():
            width = p.window.shape[1]
            first_seq = int(p.k[i]) - width
            now = self._now_stamp()
            items = ",".join(
                reading_json(first_seq + j, now - interval * (width - 1 - j), float(p.window[i, j]), 0.0)
                for j in range(width)
            )
            if items:
                # In flight like a reading: no live reading (on either transport) overtakes the window.
                last_seq = first_seq + width - 1
                p.in_flight[i], p.sent_at[i], p.priming[i] = last_seq, time.monotonic(), True
                stream = p.streams[i] if self.config.transport == "ws" else None
                if stream is not None and not stream.closed:
                    # On the session's WebSocket, as one readings frame: the worker that holds the
                    # stream builds the session's runtime once (over HTTP the window could land on the
                    # other worker, which would build it a second time).
                    p.ack_status[i], p.got_rate[i] = None, None
                    stream.send_text(f'{{"type":"readings","readings":[{items}]}}'.encode())
                    continue
                body = f'{{"readings":[{items}]}}'.encode()
                self._pool_for(i).request(
                    "POST", p.readings_path[i], body, partial(self._on_prime, i, last_seq)
                )

    def _on_prime(self, i: int, seq: int, status: int, raw: bytes, error: str | None) -> None:
        p = self.p
        if p.in_flight[i] == seq and p.priming[i]:
            p.in_flight[i], p.priming[i] = -1, False
        if status != 200:
            self.recorder.record_error("prime:" + (error or _error_kind(status, raw)))

    def _tick(self, group: IntArray, scheduled: float, *, first: bool) -> None:
        p = self.p
        if not first:
            # Everyone in the group lives through one interval at its running rate.
            rates = p.rate[group]
            p.measured[group] = self.batch.step(group, rates)
            p.delivered[group] = rates
            p.k[group] += 1
        now = scheduled
        timeout = self.config.request_timeout_s
        ws = self.config.transport == "ws"
        for i in group.tolist():
            if p.in_flight[i] >= 0:
                if now - p.sent_at[i] > timeout:
                    p.in_flight[i] = -1  # a late answer is ignored (its seq no longer matches)
                    self.timeouts += 1
                    self.recorder.record_error(("prime:" if p.priming[i] else "") + "RequestTimeout")
                    p.priming[i] = False
                else:
                    self.missed += 1
                    continue
            seq = int(p.k[i])
            text = reading_json(seq, self._now_stamp(), float(p.measured[i]), float(p.delivered[i]))
            if ws:
                stream = p.streams[i]
                if stream is None or stream.closed:
                    if not p.opening[i]:
                        self.reconnects += 1
                        asyncio.get_running_loop().create_task(self._open_stream(i, seq - 1))
                    self.missed += 1
                    continue
                p.in_flight[i], p.sent_at[i] = seq, scheduled
                p.ack_status[i], p.got_rate[i] = None, None
                stream.send_text(f'{{"type":"reading",{text[1:]}'.encode())
            else:
                p.in_flight[i], p.sent_at[i] = seq, scheduled
                body = f'{{"readings":[{text}]}}'.encode()
                self._pool_for(i).request("POST", p.readings_path[i], body, partial(self._on_http, i, seq))

    # ------------------------------------------------------------------------------- answers

    def _answered(self, i: int, seq: int, rate: float | None, recommendation_id: str | None) -> None:
        p = self.p
        p.in_flight[i] = -1
        self.recorder.record((time.monotonic() - p.sent_at[i]) * 1000.0, got_recommendation=rate is not None)
        if seq * DT_MIN < float(self.batch.control_start_min[i]):
            new_rate = 0.0
        elif rate is not None:
            new_rate = rate
        else:
            return  # no recommendation: the pump keeps its rate
        p.rate[i] = new_rate
        if self.config.record_infusions and seq * DT_MIN >= float(self.batch.control_start_min[i]):
            last = p.last_reported[i]
            if last is None or abs(new_rate - last) >= RATE_REPORT_THRESHOLD_ML_MIN:
                p.last_reported[i] = new_rate
                body = json.dumps(
                    {"rate_ml_min": new_rate, "recommendation_id": recommendation_id, "by": "simulated-pump"}
                ).encode()
                sid = p.session_ids[i]
                self._pool_for(i).request("POST", f"/v1/sessions/{sid}/infusions", body, self._on_infusion)

    def _on_infusion(self, status: int, raw: bytes, error: str | None) -> None:
        if status != 201:
            self.recorder.record_error("infusion:" + (error or _error_kind(status, raw)))

    def _on_http(self, i: int, seq: int, status: int, raw: bytes, error: str | None) -> None:
        if self.p.in_flight[i] != seq:
            return  # timed out already
        if status != 200:
            self.p.in_flight[i] = -1
            self.recorder.record_error(error or _error_kind(status, raw))
            return
        answer = json.loads(raw)
        rec = answer.get("recommendation")
        if rec is None:
            self._answered(i, seq, None, None)
        else:
            self._answered(i, seq, float(rec["rate_ml_min"]), rec.get("id"))

    def _on_frame(self, i: int, frame: dict[str, Any]) -> None:
        p = self.p
        seq = p.in_flight[i]
        if seq < 0 or frame.get("seq") != seq:
            return  # an alarm, a job, or a frame of a reading that timed out
        kind = frame.get("type")
        if p.priming[i]:  # the window's last ack (or its refusal) ends the priming; nothing is timed
            if kind in ("ack", "error"):
                p.in_flight[i], p.priming[i] = -1, False
                if kind == "error":
                    self.recorder.record_error(f"prime:{frame.get('error', 'ReadingRejected')}")
            return
        if kind == "ack":
            p.ack_status[i] = status = str(frame.get("status"))
            if status != "ok":
                self._answered(i, seq, None, None)
            elif p.got_rate[i] is not None:
                self._answered(i, seq, p.got_rate[i], None)
        elif kind == "recommendation":
            rate = float(frame["recommendation"]["rate_ml_min"])
            p.got_rate[i] = rate
            if p.ack_status[i] == "ok":
                self._answered(i, seq, rate, frame["recommendation"].get("id"))
        elif kind == "error":
            p.in_flight[i] = -1
            self.recorder.record_error("ReadingRejected")

    def _on_drop(self, i: int) -> None:
        p = self.p
        p.streams[i] = None
        if p.in_flight[i] >= 0 and not p.priming[i]:
            p.in_flight[i] = -1
            self.recorder.record_error("ConnectionClosed")

    # ------------------------------------------------------------------------------ shutdown

    async def _drain(self) -> None:
        """Wait for the readings still in flight (up to the request timeout)."""
        deadline = time.monotonic() + self.config.request_timeout_s
        while any(s >= 0 for s in self.p.in_flight) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        late = sum(1 for s in self.p.in_flight if s >= 0)
        for _ in range(late):
            self.recorder.record_error("RequestTimeout")
        self.timeouts += late

    def _close(self) -> None:
        for i, stream in enumerate(self.p.streams):
            if stream is not None:
                self.p.streams[i] = None
                stream.on_close = _nothing
                stream.close()
        for pool in [self._pool, *self._pools]:
            if pool is not None:
                pool.close()


def _nothing() -> None:
    pass


def _error_kind(status: int, raw: bytes) -> str:
    """``<status>:<error>`` as the bedside client names a service error (``500:internal_error``)."""
    try:
        error = json.loads(raw).get("error", "error")
    except (ValueError, AttributeError):
        error = "unreadable"
    return f"{status}:{error}"
