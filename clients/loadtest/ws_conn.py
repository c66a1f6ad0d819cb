"""A lean session WebSocket for the load generator: websockets' sans-I/O protocol on an asyncio protocol.

``open_stream`` connects, authenticates (``{"type": "auth", ...}``) and returns once the ``ready``
frame came; afterwards every text frame the server sends is handed, parsed, to ``on_frame``, and
``send_text`` writes one frame without a coroutine. Pings are answered by the protocol object. No
reconnect or replay here: the generator counts a dropped stream and opens a new one at the patient's
next reading (``clients.stream`` is the full client).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any, cast
from urllib.parse import urlsplit

from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri

OnFrame = Callable[[dict[str, Any]], None]


class StreamOpenError(ConnectionError):
    """The WebSocket could not be opened or authenticated (the message says why)."""


class WsConnection(asyncio.Protocol):
    def __init__(self, url: str, on_frame: OnFrame, on_close: Callable[[], None]) -> None:
        self.protocol = ClientProtocol(parse_uri(url), max_size=2**22)
        self.on_frame = on_frame
        self.on_close = on_close
        self.transport: asyncio.Transport | None = None
        self.ready: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._auth = b""
        self.closed = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's transports are not subclasses
        self.protocol.send_request(self.protocol.connect())
        self._flush()

    def _flush(self) -> None:
        assert self.transport is not None
        for data in self.protocol.data_to_send():
            if data:
                self.transport.write(data)
            elif self.transport.can_write_eof():
                self.transport.write_eof()

    def data_received(self, data: bytes) -> None:
        self.protocol.receive_data(data)
        for event in self.protocol.events_received():
            if isinstance(event, Response):
                if self.protocol.handshake_exc is not None:
                    self._fail(f"handshake refused: {self.protocol.handshake_exc}")
                    return
                self.protocol.send_text(self._auth)
            elif isinstance(event, Frame) and event.opcode is Opcode.TEXT:
                frame = json.loads(bytes(event.data))
                if not self.ready.done():
                    if frame.get("type") == "ready":
                        self.ready.set_result(frame)
                    else:
                        self._fail(f"expected a ready frame, got {frame.get('type')!r}")
                    continue
                self.on_frame(frame)
            elif isinstance(event, Frame) and event.opcode is Opcode.CLOSE:
                self._fail(f"closed by the server (code {self.protocol.close_code})")
        self._flush()

    def send_text(self, text: bytes) -> None:
        if self.closed:
            raise ConnectionError("stream closed")
        self.protocol.send_text(text)
        self._flush()

    def _fail(self, why: str) -> None:
        if not self.ready.done():
            self.ready.set_exception(StreamOpenError(why))
        self.close()

    def connection_lost(self, exc: Exception | None) -> None:
        was_open = not self.closed
        self.closed = True
        if not self.ready.done():
            self.ready.set_exception(StreamOpenError(f"connection lost: {exc}"))
        if was_open or self.ready.done():
            self.on_close()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.transport is not None:
                self.transport.close()


async def open_stream(
    base_url: str,
    session_id: str,
    token: str,
    since_seq: int | None,
    on_frame: OnFrame,
    on_close: Callable[[], None],
    timeout_s: float = 10.0,
) -> WsConnection:
    """Connect to the session's stream and authenticate; raises ``StreamOpenError`` on any failure."""
    parts = urlsplit(base_url)
    url = f"ws://{parts.netloc}{parts.path}/v1/sessions/{session_id}/stream"
    loop = asyncio.get_running_loop()
    conn = WsConnection(url, on_frame, on_close)
    conn._auth = json.dumps({"type": "auth", "token": token, "since_seq": since_seq}).encode()
    try:
        await asyncio.wait_for(
            loop.create_connection(lambda: conn, parts.hostname or "127.0.0.1", parts.port or 80), timeout_s
        )
        await asyncio.wait_for(asyncio.shield(conn.ready), timeout_s)
    except (OSError, TimeoutError) as exc:
        conn.close()
        raise StreamOpenError(f"cannot open {url}: {exc!r}") from None
    except StreamOpenError:
        conn.close()
        raise
    return conn
