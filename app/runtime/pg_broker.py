"""WebSocket fan-out across service instances over PostgreSQL LISTEN/NOTIFY, behind EventBroker's interface.

``publish`` delivers to this instance's subscribers as ``EventBroker`` does, then sends the frame on the
``rdss_frames`` channel; a listener thread of every other instance on the same database hands it to its
own subscribers (frames carry the sender's origin id, so nobody gets its own frame twice). A frame is
compressed when its JSON is near NOTIFY's 8000-byte payload limit; one that is still too large is only
delivered locally (logged and counted), as is everything while the database cannot be reached: frames are
best-effort everywhere in this service, and a client that misses one replays with ``since_seq``.

Opt in with ``RDSS_WS_FANOUT=postgres`` (app/main.py builds it instead of ``EventBroker``). Every
frame is one ``pg_notify`` round trip on a connection of its own, after the commit that produced it.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import uuid
import zlib
from typing import Any

from app.runtime.broker import Delivery, EventBroker
from app.schemas.stream import SERVER_FRAME, ServerFrame

log = logging.getLogger(__name__)

CHANNEL = "rdss_frames"
PAYLOAD_LIMIT = 7900  # PostgreSQL refuses NOTIFY payloads of 8000 bytes and more


def libpq_url(url: str) -> str:
    """The SQLAlchemy URL as psycopg takes it (no ``+psycopg`` driver suffix)."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() not in ("postgresql", "postgres"):
        raise ValueError("PostgresBroker needs a PostgreSQL URL")
    return parsed.set(drivername="postgresql").render_as_string(hide_password=False)


def encode(origin: str, session_id: str, frame: ServerFrame, previous_seq: int | None = None) -> str | None:
    """The NOTIFY payload, or None when even compressed it exceeds the limit.

    The frame travels as the JSON the WebSocket sends (``SERVER_FRAME``), so the receiving instance
    validates it back into the same typed frame."""
    body: Any = json.loads(SERVER_FRAME.dump_json(frame))
    message = {"o": origin, "s": session_id, "f": body, "p": previous_seq}
    text = json.dumps(message, separators=(",", ":"), allow_nan=False)
    if len(text.encode()) <= PAYLOAD_LIMIT:
        return "j" + text
    packed = "z" + base64.b64encode(zlib.compress(text.encode(), 6)).decode("ascii")
    return packed if len(packed) <= PAYLOAD_LIMIT else None


def decode(payload: str) -> tuple[str, str, ServerFrame]:
    origin, session_id, delivery = decode_delivery(payload)
    return origin, session_id, delivery.frame


def decode_delivery(payload: str) -> tuple[str, str, Delivery]:
    text = payload[1:] if payload[0] == "j" else zlib.decompress(base64.b64decode(payload[1:])).decode()
    message = json.loads(text)
    previous = message.get("p")
    frame = SERVER_FRAME.validate_python(message["f"])
    return (
        str(message["o"]),
        str(message["s"]),
        Delivery(frame, previous if isinstance(previous, int) else None),
    )


class PostgresBroker(EventBroker):
    def __init__(self, url: str, *, channel: str = CHANNEL, reconnect_s: float = 1.0) -> None:
        super().__init__()
        if not channel.isidentifier():
            raise ValueError("channel must be a plain identifier")
        self.channel = channel
        self.origin = uuid.uuid4().hex
        self._url = libpq_url(url)
        self._reconnect_s = reconnect_s
        self._send_lock = threading.Lock()
        self._send_conn: Any = None
        self._stop = threading.Event()
        self._listening = threading.Event()
        self._thread: threading.Thread | None = None
        self.dropped = 0  # frames only delivered locally (too large, or the database unreachable)

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the listener thread; returns once it LISTENs (or after ``timeout_s``)."""
        self._thread = threading.Thread(target=self._listen, name="rdss-pg-broker", daemon=True)
        self._thread.start()
        self._listening.wait(timeout_s)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._send_lock:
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
            self.dropped += 1
            log.warning("frame for %s too large for NOTIFY: delivered locally only", session_id)
            return
        import psycopg

        with self._send_lock:
            try:
                if self._send_conn is None or self._send_conn.closed:
                    self._send_conn = psycopg.connect(
                        self._url, autocommit=True, application_name="rdss-broker"
                    )
                self._send_conn.execute("SELECT pg_notify(%s, %s)", (self.channel, payload))
            except psycopg.Error:
                self.dropped += 1
                log.warning("NOTIFY failed: frame for %s delivered locally only", session_id, exc_info=True)
                if self._send_conn is not None:
                    self._send_conn.close()
                self._send_conn = None

    def _deliver(self, payload: str) -> None:
        try:
            origin, session_id, delivery = decode_delivery(payload)
        except Exception:
            log.warning("ignoring a malformed %s payload", self.channel)
            return
        if origin != self.origin:
            self.deliver(session_id, delivery)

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
