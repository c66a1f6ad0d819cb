"""WebSocket fan-out between the worker processes of one `serve --workers N`, behind EventBroker's interface.

Each worker binds a Unix datagram socket ``<pid>.sock`` in a directory the parent made for this start
(``app.runtime.workers.WORKER_DIR_ENV``). ``publish`` delivers to this worker's own subscribers as
``EventBroker`` does, then sends the frame once to every sibling socket in the directory; a receiver
thread of each sibling hands it to its subscribers of that session (it skips the JSON of sessions it has
none for). No database, no other service: the kernel carries the frame between processes of one machine.

Why datagrams: a message is one frame (no framing code), a sibling that died leaves a socket nobody reads,
which ``sendto`` reports at once (ECONNREFUSED: its file is removed). The send blocks while a sibling's
queue is full, at most ``SEND_TIMEOUT_S`` (then, for ``SLOW_PEER_S``, not at all); a frame it could not
take (a sibling stuck) reaches that sibling's sockets late through the gap fill of the next
recommendation (app/api/stream.py) or a ``since_seq`` replay: as everywhere in this service, frames are
best-effort and the database is the record.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import struct
import threading
import time
from pathlib import Path

from app.observability import metrics
from app.runtime.broker import Delivery, EventBroker
from app.schemas.stream import SERVER_FRAME, ServerFrame

log = logging.getLogger(__name__)

SEND_TIMEOUT_S = 0.2
MAX_DATAGRAM = 200_000  # below the default socket buffer (net.core.wmem_default, 212992 bytes)
RECEIVE_TIMEOUT_S = 0.5  # how often the receiver looks at its stop flag
SLOW_PEER_S = 5.0  # after a send timed out, sends to that sibling do not wait for this long


SIGNAL = b"\x00"  # a datagram starting with it is a signal (a topic), not a frame (session ids never do)


def encode(session_id: str, delivery: Delivery) -> bytes:
    """``session id \\n previous seq (or empty) \\n frame JSON``: the receiver reads the session first."""
    previous = "" if delivery.previous_seq is None else str(delivery.previous_seq)
    return f"{session_id}\n{previous}\n".encode() + SERVER_FRAME.dump_json(delivery.frame)


def decode_header(data: bytes) -> tuple[str, int | None, bytes]:
    session_id, previous, body = data.split(b"\n", 2)
    return session_id.decode(), int(previous) if previous else None, body


class SiblingBroker(EventBroker):
    def __init__(self, directory: Path, name: str | None = None) -> None:
        """``name``: this worker's socket name (default its pid)."""
        super().__init__()
        self.directory = directory
        self.path = directory / f"{name or os.getpid()}.sock"
        self._inbox = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._outbox = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        # SO_SNDTIMEO in the kernel (not Python's poll-based timeout, which spins on unconnected datagrams)
        self._outbox.setsockopt(
            socket.SOL_SOCKET,
            socket.SO_SNDTIMEO,
            struct.pack("ll", int(SEND_TIMEOUT_S), int(SEND_TIMEOUT_S % 1 * 1e6)),
        )
        # a sibling that let a send time out gets non-blocking sends for a while: one stuck worker must not
        # hold every ingest of this one for SEND_TIMEOUT_S per frame
        self._slow_until: dict[Path, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.dropped = 0  # frames a sibling did not get (too large, or its queue stayed full)

    def start(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # a previous process of this pid (pids are reused)
        self._inbox.bind(str(self.path))
        self._inbox.settimeout(RECEIVE_TIMEOUT_S)
        self._thread = threading.Thread(target=self._receive, name="rdss-siblings", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._inbox.close()
        self._outbox.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def siblings(self) -> list[Path]:
        return [p for p in self.directory.glob("*.sock") if p != self.path]

    def publish(self, session_id: str, frame: ServerFrame, previous_seq: int | None = None) -> None:
        delivery = Delivery(frame, previous_seq)
        self.deliver(session_id, delivery)
        peers = self.siblings()
        if not peers:
            return
        data = encode(session_id, delivery)
        if len(data) > MAX_DATAGRAM:
            self.dropped += 1
            metrics.FANOUT_DROPPED.inc()
            log.warning(
                "frame for %s too large for the worker fan-out (%d bytes): local only", session_id, len(data)
            )
            return
        for peer in peers:  # datagrams are atomic: threads send without a lock
            self._send(peer, data)

    def signal_siblings(self, topic: str) -> None:
        for peer in self.siblings():
            self._send(peer, SIGNAL + topic.encode())

    def _send(self, peer: Path, data: bytes) -> None:
        slow = self._slow_until.get(peer, 0.0) > time.monotonic()
        try:
            self._outbox.sendto(data, socket.MSG_DONTWAIT if slow else 0, str(peer))
        except (ConnectionRefusedError, FileNotFoundError):
            # Nobody reads that socket any more: the worker exited (uvicorn starts a new one, new pid).
            with contextlib.suppress(FileNotFoundError):
                peer.unlink()
        except OSError as exc:  # its queue stayed full (EAGAIN after SO_SNDTIMEO), or worse
            self._slow_until[peer] = time.monotonic() + SLOW_PEER_S
            self.dropped += 1
            metrics.FANOUT_DROPPED.inc()
            if not slow:
                log.warning(
                    "worker %s did not take a frame (%s): it catches up from the database", peer.stem, exc
                )
        else:
            if slow:
                self._slow_until.pop(peer, None)

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._inbox.recv(MAX_DATAGRAM + 1024)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                log.exception("worker fan-out receiver failed; receiving again")
                continue
            if data.startswith(SIGNAL):
                try:
                    self.handle_signal(data[1:].decode())
                except Exception:
                    log.exception("handling a sibling's signal failed")
                continue
            try:
                session_id, previous, body = decode_header(data)
                if not self.has_subscribers(session_id):
                    continue  # nobody here watches that session: skip the JSON
                self.deliver(session_id, Delivery(SERVER_FRAME.validate_json(body), previous))
            except Exception:
                log.warning("ignoring a malformed worker fan-out datagram", exc_info=True)
