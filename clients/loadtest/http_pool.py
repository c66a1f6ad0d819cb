"""A lean HTTP/1.1 client for the load generator: keep-alive connections on asyncio protocols.

The generator sends the same few requests thousands of times, so this client does only that: requests
are pre-formatted bytes, a response is its status code and its body (``Content-Length`` framed, which
is how the service answers), and completion is a callback, not a coroutine. Connections are kept
alive and reused newest-first, so a steady load runs on a few warm connections; one idle for longer
than ``idle_s`` (below the server's keep-alive timeout: uvicorn's is 5 s) is closed instead of reused.
A reused connection that the server closed before answering is retried once on a new connection
(every request the generator sends is idempotent: readings by seq). Bounded by ``max_connections``;
requests beyond it wait in a FIFO queue.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

# (HTTP status or 0 for a transport failure, body, error kind for a transport failure)
Done = Callable[[int, bytes, str | None], None]


@dataclass
class _Request:
    head: bytes
    body: bytes
    done: Done
    retried: bool = False


class _Connection(asyncio.Protocol):
    def __init__(self, pool: HttpPool) -> None:
        self.pool = pool
        self.transport: asyncio.Transport | None = None
        self.request: _Request | None = None
        self.buffer = bytearray()
        self.expected = -1  # total response length once the head is parsed
        self.body_start = 0
        self.status = 0
        self.served = 0
        self.idle_since = 0.0
        self.closed = False
        self.close_after = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's transports are not subclasses

    def send(self, request: _Request) -> None:
        assert self.transport is not None
        self.request = request
        self.buffer.clear()
        self.expected = -1
        self.transport.write(request.head + request.body)

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        if self.expected < 0:
            end = self.buffer.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(self.buffer[:end]).lower()
            try:
                self.status = int(head[9:12])
                at = head.index(b"\r\ncontent-length:") + 17
                stop = head.find(b"\r", at)
                length = int(head[at:] if stop < 0 else head[at:stop])
            except ValueError:
                self._fail("ProtocolError")
                return
            self.close_after = b"\r\nconnection: close" in head
            self.body_start = end + 4
            self.expected = end + 4 + length
        if len(self.buffer) >= self.expected:
            body = bytes(self.buffer[self.body_start : self.expected])
            request, self.request = self.request, None
            self.served += 1
            self.pool._release(self)
            if request is not None:
                request.done(self.status, body, None)

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        self.pool._forget(self)
        request, self.request = self.request, None
        if request is not None:
            self.pool._lost(request, fresh=self.served == 0 and not request.retried, reused=self.served > 0)

    def _fail(self, kind: str) -> None:
        request, self.request = self.request, None
        self.close()
        if request is not None:
            request.done(0, b"", kind)

    def close(self) -> None:
        self.closed = True
        if self.transport is not None:
            self.transport.close()


class HttpPool:
    """Keep-alive HTTP/1.1 connections to one ``host:port``; ``request(...)`` calls ``done`` once."""

    def __init__(
        self, host: str, port: int, token: str, *, max_connections: int = 100, idle_s: float = 4.0
    ) -> None:
        self.host, self.port = host, port
        self.max_connections = max_connections
        self.idle_s = idle_s
        self._auth = f"Authorization: Bearer {token}\r\n".encode()
        self._host_header = f"Host: {host}:{port}\r\n".encode()
        self._idle: list[_Connection] = []
        self._all: set[_Connection] = set()
        self._opening = 0
        self._waiting: deque[_Request] = deque()
        self.connections_opened = 0
        self._closing = False

    def head(self, method: str, path: str, body_length: int) -> bytes:
        """The request head for ``method path`` with a JSON body of ``body_length`` bytes."""
        return (
            f"{method} {path} HTTP/1.1\r\n".encode()
            + self._host_header
            + self._auth
            + b"Content-Type: application/json\r\nContent-Length: "
            + str(body_length).encode()
            + b"\r\n\r\n"
        )

    def request(self, method: str, path: str, body: bytes, done: Done) -> None:
        self._submit(_Request(self.head(method, path, len(body)), body, done))

    def _submit(self, request: _Request) -> None:
        if self._closing:
            request.done(0, b"", "PoolClosed")
            return
        now = time.monotonic()
        while self._idle:
            conn = self._idle.pop()
            if not conn.closed and now - conn.idle_since < self.idle_s:
                conn.send(request)
                return
            conn.close()
        if len(self._all) + self._opening < self.max_connections:
            self._opening += 1
            asyncio.get_running_loop().create_task(self._open(request))
        else:
            self._waiting.append(request)

    async def _open(self, request: _Request) -> None:
        loop = asyncio.get_running_loop()
        try:
            _, conn = await loop.create_connection(lambda: _Connection(self), self.host, self.port)
        except OSError as exc:
            self._opening -= 1
            request.done(0, b"", type(exc).__name__)
            self._next_waiting()
            return
        self._opening -= 1
        self.connections_opened += 1
        self._all.add(conn)
        conn.send(request)

    def _release(self, conn: _Connection) -> None:
        if conn.close_after:
            conn.close()
            self._forget(conn)
        elif self._waiting:
            conn.send(self._waiting.popleft())
            return
        else:
            conn.idle_since = time.monotonic()
            self._idle.append(conn)
            return
        self._next_waiting()

    def _forget(self, conn: _Connection) -> None:
        self._all.discard(conn)

    def _next_waiting(self) -> None:
        if self._waiting and len(self._all) + self._opening < self.max_connections:
            self._submit(self._waiting.popleft())

    def _lost(self, request: _Request, *, fresh: bool, reused: bool) -> None:
        if reused and not request.retried and not self._closing:
            request.retried = True  # the server closed a kept-alive connection as we sent: once more
            self._submit(request)
        else:
            request.done(0, b"", "ConnectionClosed")
        self._next_waiting()

    def close(self) -> None:
        self._closing = True
        for conn in list(self._all):
            conn.close()
        self._idle.clear()
        while self._waiting:
            self._waiting.popleft().done(0, b"", "PoolClosed")
