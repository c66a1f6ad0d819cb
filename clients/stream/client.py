"""A reconnecting WebSocket client for ``/v1/sessions/{id}/stream``.

Protocol (docs/API.md): the first frame authenticates (``{"type": "auth", "token", "since_seq"}``);
the server answers ``ready``, replays every ``recommendation`` and ``alarm`` frame with ``seq`` >
``since_seq``, then streams live frames.

What this client adds:

* **Sequence bookkeeping.** It remembers the highest ``seq`` of the recommendation and alarm frames it
  has delivered. When the connection drops it reconnects (exponential back-off, bounded attempts) and
  asks for a replay from ``highest - replay_overlap``: the overlap re-covers a reading whose
  recommendation and alarm frames were split by the drop, and everything replayed twice is dropped
  here, so a subscriber sees every recommendation, alarm, ack and job state exactly once.
* **An outbox.** A reading stays in the outbox until the server acknowledges it (ack, recommendation or
  error for its seq). After a reconnect the outbox is resent in seq order before any new reading; the
  service is idempotent by (session, seq), so a reading that did arrive is only acknowledged again as a
  duplicate (and that second ack is not delivered).
* ``submit(reading)`` resolves with the reading's ack and, when the model is past warm-up, its
  recommendation.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections import OrderedDict
from collections.abc import AsyncIterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self
from urllib.parse import urlsplit, urlunsplit

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from clients.bedside.errors import BedsideError, ProtocolError
from clients.bedside.types import ReadingIn, Recommendation
from clients.stream import frames as wire

log = logging.getLogger(__name__)

POLICY_VIOLATION = 1008  # the server closes with this on a bad or missing auth frame
_RECENT_RECOMMENDATIONS = 512


class StreamClosed(BedsideError):
    """The stream has stopped for good: closed by the caller, refused, or out of reconnect attempts."""


class StreamAuthRefused(StreamClosed):
    """The server closed the connection with 1008: bad token, no access to the session, or late auth."""


class ReadingRejected(BedsideError):
    """The server answered a reading with an ``error`` frame (the connection stays open)."""

    def __init__(self, frame: wire.ErrorFrame) -> None:
        self.frame = frame
        where = f" (field {frame.field!r})" if frame.field else ""
        super().__init__(f"reading {frame.seq} rejected: {frame.error}: {frame.detail}{where}")


@dataclass(frozen=True)
class ReadingOutcome:
    ack: wire.AckFrame
    recommendation: Recommendation | None


def stream_url(base_url: str, session_id: str) -> str:
    """``http(s)://host:port[/prefix]`` (or ``ws(s)://...``) -> the session's WebSocket URL."""
    parts = urlsplit(base_url.rstrip("/"))
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"base URL must be http(s):// or ws(s)://, got {base_url!r}")
    path = f"{parts.path}/v1/sessions/{session_id}/stream"
    return urlunsplit((scheme, parts.netloc, path, "", ""))


class StreamClient:
    """One session's stream. ``async with StreamClient(...) as stream:`` connects and authenticates."""

    def __init__(
        self,
        base_url: str,
        session_id: str,
        token: str,
        *,
        since_seq: int | None = None,
        replay_overlap: int = 1,
        max_reconnect_attempts: int = 20,
        reconnect_initial_delay_s: float = 0.05,
        reconnect_max_delay_s: float = 2.0,
        open_timeout_s: float = 10.0,
    ) -> None:
        if replay_overlap < 0:
            raise ValueError("replay_overlap must be >= 0")
        self.url = stream_url(base_url, session_id)
        self.session_id = session_id
        self._token = token
        self._initial_since_seq = since_seq
        self._replay_overlap = replay_overlap
        self._max_attempts = max_reconnect_attempts
        self._delay0 = reconnect_initial_delay_s
        self._delay_max = reconnect_max_delay_s
        self._open_timeout = open_timeout_s

        self._ws: ClientConnection | None = None
        self._send_lock = asyncio.Lock()
        self._runner: asyncio.Task[None] | None = None
        self._closing = False
        self._failure: StreamClosed | None = None

        self._outbox: dict[int, ReadingIn] = {}
        self._pending: dict[int, asyncio.Future[ReadingOutcome]] = {}
        self._acks: dict[int, wire.AckFrame] = {}
        self._recent: OrderedDict[int, Recommendation] = OrderedDict()
        self._delivered_recs: set[int] = set()
        self._delivered_acks: set[int] = set()
        self._delivered_alarms: set[str] = set()
        self._delivered_jobs: set[tuple[str, str]] = set()
        self._max_seq: int | None = None
        self._subscribers: list[asyncio.Queue[wire.Frame | None]] = []

        self.ready: wire.ReadyFrame | None = None
        self.reconnects = 0
        self.duplicates_dropped = 0

    # ----------------------------------------------------------------------------------- lifecycle

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def start(self) -> None:
        """Connect and authenticate once (errors raise here), then keep the stream alive in the background."""
        if self._runner is not None:
            raise RuntimeError("stream already started")
        async with self._send_lock:
            self._ws = await self._open(self._initial_since_seq)
        self._runner = asyncio.create_task(self._run(), name=f"stream-{self.session_id}")

    async def close(self) -> None:
        self._closing = True
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()
        if self._runner is not None:
            self._runner.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._runner
        self._stop(StreamClosed("stream closed by the client"))

    @property
    def last_seq(self) -> int | None:
        """The highest ``seq`` of the recommendation and alarm frames delivered so far."""
        return self._max_seq

    @property
    def unacknowledged(self) -> list[int]:
        return sorted(self._outbox)

    # --------------------------------------------------------------------------------------- sending

    async def send_reading(self, reading: ReadingIn) -> None:
        """Queue a reading and send it now if connected (else it goes out right after the reconnect)."""
        self._raise_if_stopped()
        self._outbox[reading.seq] = reading
        async with self._send_lock:
            if self._ws is not None:
                with contextlib.suppress(ConnectionClosed):
                    await self._ws.send(_reading_frame(reading))

    async def submit(self, reading: ReadingIn, timeout_s: float | None = 30.0) -> ReadingOutcome:
        """Send a reading and wait for its ack (and its recommendation once past warm-up)."""
        self._raise_if_stopped()
        future: asyncio.Future[ReadingOutcome] = asyncio.get_running_loop().create_future()
        self._pending[reading.seq] = future
        try:
            await self.send_reading(reading)
            return await asyncio.wait_for(asyncio.shield(future), timeout_s)
        finally:
            self._pending.pop(reading.seq, None)
            self._acks.pop(reading.seq, None)

    # ------------------------------------------------------------------------------------- receiving

    def subscribe(self, maxsize: int = 0) -> asyncio.Queue[wire.Frame | None]:
        """A queue of every delivered frame (deduplicated); ``None`` marks the end of the stream."""
        queue: asyncio.Queue[wire.Frame | None] = asyncio.Queue(maxsize)
        self._subscribers.append(queue)
        return queue

    async def frames(self) -> AsyncIterator[wire.Frame]:
        """Iterate over delivered frames until the stream stops."""
        queue = self.subscribe()
        try:
            while (frame := await queue.get()) is not None:
                yield frame
        finally:
            with contextlib.suppress(ValueError):
                self._subscribers.remove(queue)

    # ---------------------------------------------------------------------------------- connection

    async def _open(self, since_seq: int | None) -> ClientConnection:
        try:
            ws = await connect(self.url, open_timeout=self._open_timeout, max_size=2**22)
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise ConnectionError(f"cannot open {self.url}: {exc}") from exc
        try:
            await ws.send(_auth_frame(self._token, since_seq))
            first = wire.parse_frame(json.loads(await asyncio.wait_for(ws.recv(), self._open_timeout)))
        except TimeoutError:
            await ws.close()
            raise ConnectionError(
                f"no 'ready' frame from {self.url} within {self._open_timeout:g} s"
            ) from None
        except ConnectionClosed as exc:
            if _close_code(exc) == POLICY_VIOLATION:
                raise StreamAuthRefused(f"the server refused the stream: {_close_reason(exc)}") from None
            raise ConnectionError(f"stream closed during authentication: {exc}") from exc
        except BaseException:
            await ws.close()
            raise
        if not isinstance(first, wire.ReadyFrame):
            await ws.close()
            raise ProtocolError(f"expected a 'ready' frame after auth, got {first!r}"[:300])
        self.ready = first
        return ws

    def _resume_seq(self) -> int | None:
        if self._max_seq is None:
            return self._initial_since_seq
        return max(-1, self._max_seq - self._replay_overlap)

    async def _run(self) -> None:
        while not self._closing:
            ws = self._ws
            assert ws is not None
            try:
                async for message in ws:
                    self._handle(wire.parse_frame(json.loads(message)))
                close_code = ws.close_code
            except ConnectionClosed as exc:
                close_code = _close_code(exc)
            except (ProtocolError, ValueError) as exc:
                self._stop(StreamClosed(f"unreadable frame from the server: {exc}"))
                return
            if self._closing:
                return
            if close_code == POLICY_VIOLATION:
                self._stop(StreamAuthRefused("the server closed the stream with 1008 (policy violation)"))
                return
            self._ws = None
            if not await self._reconnect():
                return

    async def _reconnect(self) -> bool:
        delay = self._delay0
        for attempt in range(1, self._max_attempts + 1):
            await asyncio.sleep(delay)
            if self._closing:
                return False
            try:
                async with self._send_lock:
                    ws = await self._open(self._resume_seq())
                    # Unacknowledged readings first and in order, before send_reading can add new ones.
                    for seq in sorted(self._outbox):
                        await ws.send(_reading_frame(self._outbox[seq]))
                    self._ws = ws
                self.reconnects += 1
                log.info("stream %s reconnected (attempt %d)", self.session_id, attempt)
                return True
            except StreamAuthRefused as exc:
                self._stop(exc)
                return False
            except (ConnectionError, ConnectionClosed, TimeoutError, ProtocolError) as exc:
                log.info("stream %s reconnect attempt %d failed: %s", self.session_id, attempt, exc)
                delay = min(self._delay_max, delay * 2)
        self._stop(StreamClosed(f"gave up reconnecting to {self.url} after {self._max_attempts} attempts"))
        return False

    # ------------------------------------------------------------------------------------- frames

    def _handle(self, frame: wire.Frame) -> None:
        if isinstance(frame, wire.ReadyFrame):
            return
        if isinstance(frame, wire.AckFrame):
            self._outbox.pop(frame.seq, None)
            duplicate = frame.seq in self._delivered_acks
            if frame.seq in self._pending:
                self._acks.setdefault(frame.seq, frame)
                self._resolve(frame.seq)
            if duplicate:
                self.duplicates_dropped += 1
                return
            self._delivered_acks.add(frame.seq)
        elif isinstance(frame, wire.RecommendationFrame):
            self._outbox.pop(frame.seq, None)
            if frame.seq in self._delivered_recs:
                self.duplicates_dropped += 1
                return
            self._delivered_recs.add(frame.seq)
            self._bump(frame.seq)
            self._recent[frame.seq] = frame.recommendation
            while len(self._recent) > _RECENT_RECOMMENDATIONS:
                self._recent.popitem(last=False)
            self._resolve(frame.seq)
        elif isinstance(frame, wire.AlarmFrame):
            if frame.alarm.id in self._delivered_alarms:
                self.duplicates_dropped += 1
                return
            self._delivered_alarms.add(frame.alarm.id)
            if frame.seq is not None:
                self._bump(frame.seq)
        elif isinstance(frame, wire.JobFrame):
            key = (frame.job.id, frame.job.status)
            if key in self._delivered_jobs:
                self.duplicates_dropped += 1
                return
            self._delivered_jobs.add(key)
        elif isinstance(frame, wire.ErrorFrame) and frame.seq is not None:
            self._outbox.pop(frame.seq, None)
            future = self._pending.get(frame.seq)
            if future is not None and not future.done():
                future.set_exception(ReadingRejected(frame))
        self._deliver(frame)

    def _bump(self, seq: int) -> None:
        if self._max_seq is None or seq > self._max_seq:
            self._max_seq = seq

    def _resolve(self, seq: int) -> None:
        future = self._pending.get(seq)
        ack = self._acks.get(seq)
        if future is None or future.done() or ack is None:
            return
        recommendation = self._recent.get(seq)
        if ack.status == "ok" and recommendation is None:
            return  # the recommendation frame is still to come (live or in the replay)
        future.set_result(ReadingOutcome(ack, recommendation))

    def _deliver(self, frame: wire.Frame | None) -> None:
        for queue in self._subscribers:
            with contextlib.suppress(asyncio.QueueFull):
                queue.put_nowait(frame)

    def _stop(self, failure: StreamClosed) -> None:
        if self._failure is not None:
            return
        self._failure = failure
        for future in self._pending.values():
            if not future.done():
                future.set_exception(failure)
        self._deliver(None)

    def _raise_if_stopped(self) -> None:
        if self._failure is not None:
            raise self._failure


def _auth_frame(token: str, since_seq: int | None) -> str:
    return json.dumps({"type": "auth", "token": token, "since_seq": since_seq})


def _reading_frame(reading: ReadingIn) -> str:
    payload: dict[str, Any] = {"type": "reading", **reading.to_json()}
    return json.dumps(payload)


def _close_code(exc: ConnectionClosed) -> int | None:
    frame = exc.rcvd or exc.sent
    return None if frame is None else frame.code


def _close_reason(exc: ConnectionClosed) -> str:
    frame = exc.rcvd
    return (frame.reason or f"code {frame.code}") if frame is not None else "no close frame"
