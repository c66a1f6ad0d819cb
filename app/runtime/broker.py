"""Fan-out of typed frames to the WebSocket connections of a session; publish() is safe from any thread."""

from __future__ import annotations

import asyncio
import threading
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

from app.schemas.stream import ServerFrame

QUEUE_LIMIT = 256


class Delivery(NamedTuple):
    """A frame for a session's sockets. ``previous_seq``: for a recommendation frame, the seq of the
    session's recommendation before it (None: none, or unknown), so a socket that did not get that one
    (it was published by another worker or instance) can fetch the gap from the database first."""

    frame: ServerFrame
    previous_seq: int | None = None


@dataclass(eq=False)
class Subscription:
    session_id: str
    loop: asyncio.AbstractEventLoop
    limit: int = QUEUE_LIMIT
    queue: asyncio.Queue[Delivery] = field(init=False)
    overflowed: bool = False
    # Set on overflow so the writer wakes up at once (it may be blocked on a send, not on the queue).
    overflow_event: asyncio.Event = field(init=False)

    def __post_init__(self) -> None:
        self.queue = asyncio.Queue(self.limit)
        self.overflow_event = asyncio.Event()


class EventBroker:
    def __init__(self) -> None:
        self._subs: dict[str, set[Subscription]] = defaultdict(set)
        self._lock = threading.Lock()
        self._signal_handlers: dict[str, Callable[[], None]] = {}

    def on_signal(self, topic: str, handler: Callable[[], None]) -> None:
        """Run ``handler`` when a sibling worker signals ``topic`` (e.g. a token was revoked there)."""
        self._signal_handlers[topic] = handler

    def signal_siblings(self, topic: str) -> None:
        """Tell this service's other worker processes about ``topic``; one process: nobody to tell."""

    def handle_signal(self, topic: str) -> None:
        handler = self._signal_handlers.get(topic)
        if handler is not None:
            handler()

    def subscribe(self, session_id: str, limit: int = QUEUE_LIMIT) -> Subscription:
        sub = Subscription(session_id, asyncio.get_running_loop(), limit)
        with self._lock:
            self._subs[session_id].add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            subs = self._subs.get(sub.session_id)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._subs[sub.session_id]

    def subscriber_count(self) -> int:
        with self._lock:
            return sum(len(subs) for subs in self._subs.values())

    def has_subscribers(self, session_id: str) -> bool:
        with self._lock:
            return bool(self._subs.get(session_id))

    def publish(self, session_id: str, frame: ServerFrame, previous_seq: int | None = None) -> None:
        self.deliver(session_id, Delivery(frame, previous_seq))

    def deliver(self, session_id: str, delivery: Delivery) -> None:
        """To this process's subscribers only (what a fan-out receiver calls)."""
        with self._lock:
            subs = list(self._subs.get(session_id, ()))
        for sub in subs:
            sub.loop.call_soon_threadsafe(_offer, sub, delivery)


def _offer(sub: Subscription, delivery: Delivery) -> None:
    # A consumer that cannot keep up is cut off (it reconnects with since_seq) rather than growing memory.
    try:
        sub.queue.put_nowait(delivery)
    except asyncio.QueueFull:
        sub.overflowed = True
        sub.overflow_event.set()
