"""WebSocket fan-out across service instances over PostgreSQL LISTEN/NOTIFY, behind EventBroker's interface.

``publish`` delivers to this instance's subscribers as ``EventBroker`` does, then queues the frame for the
``rdss_frames`` channel; a listener thread of every other instance on the same database hands it to its
own subscribers (frames carry the sender's origin id, so nobody gets its own frame twice). A frame is
compressed when its JSON is near NOTIFY's 8000-byte payload limit; one that is still too large is only
delivered locally (logged and counted), as is everything while the database cannot be reached: frames are
best-effort everywhere in this service, and a client that misses one replays with ``since_seq``.

Cost, because every instance sees every frame (issue 14):

- **Off the request path.** ``publish`` only queues; a sender thread sends what has queued in one
  statement (``pg_notify`` over an array: one round trip and one transaction for many frames).
- **No fsync per frame.** The sender's connection runs with ``synchronous_commit=off``: a NOTIFY
  carries no data (the reading and recommendation it describes are committed, durably, before it is
  queued), so its transaction need not wait for the WAL flush, and PostgreSQL delivers it at commit.
- **Skipped unread.** The payload starts with a plain header (origin, session, previous seq); a
  receiver drops its own frames and those of sessions it has no WebSocket for before it parses any
  JSON, as the worker fan-out does (``app.runtime.siblings``).

Opt in with ``RDSS_WS_FANOUT=postgres`` (app/main.py builds it instead of ``EventBroker``).
"""

from __future__ import annotations

import base64
import logging
import queue
import threading
import uuid
import zlib
from typing import Any

from app.observability import metrics
from app.runtime.broker import Delivery, EventBroker
from app.schemas.stream import SERVER_FRAME, ServerFrame

log = logging.getLogger(__name__)

CHANNEL = "rdss_frames"
PAYLOAD_LIMIT = 7900  # PostgreSQL refuses NOTIFY payloads of 8000 bytes and more
SEND_BATCH = 256  # frames in one pg_notify statement at most
OUTBOX_LIMIT = 20_000  # frames queued for the sender at most (a database that stopped answering)
# One statement, one transaction for the batch; WITH ORDINALITY keeps the frames in publish order.
_NOTIFY_BATCH = "SELECT pg_notify(%s, p) FROM unnest(%s::text[]) WITH ORDINALITY AS t(p, n) ORDER BY n"


def libpq_url(url: str) -> str:
    """The SQLAlchemy URL as psycopg takes it (no ``+psycopg`` driver suffix)."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() not in ("postgresql", "postgres"):
        raise ValueError("PostgresBroker needs a PostgreSQL URL")
    return parsed.set(drivername="postgresql").render_as_string(hide_password=False)


def encode(origin: str, session_id: str, frame: ServerFrame, previous_seq: int | None = None) -> str | None:
    """The NOTIFY payload, or None when even compressed it exceeds the limit.

    ``j|z`` + ``origin \n session \n previous seq (or empty) \n`` + the frame as the WebSocket sends it
    (``SERVER_FRAME``; after ``z`` zlib-compressed and base64-encoded), so the receiving instance reads
    the header alone and validates the body back into the same typed frame."""
    header = f"{origin}\n{session_id}\n{'' if previous_seq is None else previous_seq}\n"
    body = SERVER_FRAME.dump_json(frame)
    if 1 + len(header.encode()) + len(body) <= PAYLOAD_LIMIT:
        return "j" + header + body.decode()
    packed = "z" + header + base64.b64encode(zlib.compress(body, 6)).decode("ascii")
    return packed if len(packed.encode()) <= PAYLOAD_LIMIT else None


def decode_header(payload: str) -> tuple[str, str, int | None, str]:
    """``(origin, session id, previous seq, body)`` of a payload, split once; the body, still as sent,
    goes to ``decode_body`` with the payload's kind (``payload[0]``) only when someone wants the frame."""
    if payload[:1] not in ("j", "z"):
        raise ValueError("not a frame payload")
    origin, session_id, previous, body = payload[1:].split("\n", 3)
    return origin, session_id, int(previous) if previous else None, body


def decode_body(kind: str, body: str) -> ServerFrame:
    text = body if kind == "j" else zlib.decompress(base64.b64decode(body)).decode()
    return SERVER_FRAME.validate_json(text)


def decode(payload: str) -> tuple[str, str, ServerFrame]:
    origin, session_id, _, body = decode_header(payload)
    return origin, session_id, decode_body(payload[0], body)


class PostgresBroker(EventBroker):
    def __init__(self, url: str, *, channel: str = CHANNEL, reconnect_s: float = 1.0) -> None:
        super().__init__()
        if not channel.isidentifier():
            raise ValueError("channel must be a plain identifier")
        self.channel = channel
        self.origin = uuid.uuid4().hex
        self._url = libpq_url(url)
        self._reconnect_s = reconnect_s
        self._send_conn: Any = None
        self._outbox: queue.Queue[str] = queue.Queue(OUTBOX_LIMIT)
        self._stop = threading.Event()
        self._listening = threading.Event()
        self._thread: threading.Thread | None = None
        self._sender: threading.Thread | None = None
        self.dropped = 0  # frames only delivered locally (too large, or the database unreachable)
        self.skipped = 0  # other instances' frames for sessions nobody here watches (not parsed)

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the listener and sender threads; returns once it LISTENs (or after ``timeout_s``)."""
        self._thread = threading.Thread(target=self._listen, name="rdss-pg-broker", daemon=True)
        self._thread.start()
        self._sender = threading.Thread(target=self._send_loop, name="rdss-pg-broker-send", daemon=True)
        self._sender.start()
        self._listening.wait(timeout_s)

    def close(self) -> None:
        """Stop; the sender sends what was queued before it exits (bounded by its join)."""
        self._stop.set()
        for thread in (self._sender, self._thread):
            if thread is not None:
                thread.join(timeout=10)
        if self._send_conn is not None:
            self._send_conn.close()
            self._send_conn = None

    def publish(self, session_id: str, frame: ServerFrame, previous_seq: int | None = None) -> None:
        super().publish(session_id, frame, previous_seq)
        try:
            payload = encode(self.origin, session_id, frame, previous_seq)
        except (TypeError, ValueError):
            log.exception("frame for %s is not JSON: delivered locally only", session_id)
            payload = None
        if payload is None:
            self._drop(1)
            log.warning("frame for %s too large for NOTIFY: delivered locally only", session_id)
            return
        try:
            self._outbox.put_nowait(payload)
        except queue.Full:
            self._drop(1)
            log.warning("NOTIFY queue full (database not answering?): frame for %s local only", session_id)

    def pending(self) -> int:
        """Frames queued for the other instances, not sent yet."""
        return self._outbox.qsize()

    def _drop(self, count: int) -> None:
        self.dropped += count
        metrics.FANOUT_DROPPED.inc(count)

    def _send_loop(self) -> None:
        while True:
            try:
                batch = [self._outbox.get(timeout=0.5)]
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            while len(batch) < SEND_BATCH:
                try:
                    batch.append(self._outbox.get_nowait())
                except queue.Empty:
                    break
            self._send(batch)

    def _send(self, batch: list[str]) -> None:
        import psycopg

        try:
            if self._send_conn is None or self._send_conn.closed:
                self._send_conn = psycopg.connect(
                    self._url,
                    autocommit=True,
                    application_name="rdss-broker",
                    options="-c synchronous_commit=off",
                )
            self._send_conn.execute(_NOTIFY_BATCH, (self.channel, batch))
        except psycopg.Error:
            self._drop(len(batch))
            log.warning("NOTIFY failed: %d frame(s) delivered locally only", len(batch), exc_info=True)
            if self._send_conn is not None:
                self._send_conn.close()
            self._send_conn = None

    def _deliver(self, payload: str) -> None:
        try:
            origin, session_id, previous, body = decode_header(payload)
            if origin == self.origin:
                return
            if not self.has_subscribers(session_id):
                self.skipped += 1  # nobody here watches that session: skip the JSON
                return
            frame = decode_body(payload[0], body)
        except Exception:
            log.warning("ignoring a malformed %s payload", self.channel)
            return
        self.deliver(session_id, Delivery(frame, previous))

    def _listen(self) -> None:
        import psycopg

        while not self._stop.is_set():
            try:
                with psycopg.connect(self._url, autocommit=True, application_name="rdss-broker") as conn:
                    conn.execute(f"LISTEN {self.channel}")
                    self._listening.set()
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=0.5):
                            self._deliver(note.payload)
            except psycopg.Error:
                self._listening.clear()
                if not self._stop.is_set():
                    log.warning("broker listener lost the database; reconnecting", exc_info=True)
                    self._stop.wait(self._reconnect_s)
