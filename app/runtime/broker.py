"""Fan-out of typed frames to the WebSocket connections of a session; publish() is safe from any thread."""

from __future__ import annotations

import asyncio
import threading
from collections import defaultdict
from dataclasses import dataclass, field

from app.schemas.stream import ServerFrame

QUEUE_LIMIT = 256


@dataclass(eq=False)
class Subscription:
    session_id: str
    loop: asyncio.AbstractEventLoop
    limit: int = QUEUE_LIMIT
    queue: asyncio.Queue[ServerFrame] = field(init=False)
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

    def subscribe(self, session_id: str, limit: int = QUEUE_LIMIT) -> Subscription:
        sub = Subscription(session_id, asyncio.get_running_loop(), limit)
        with self._lock:
            self._subs[session_id].add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs[sub.session_id].discard(sub)

    def subscriber_count(self) -> int:
        with self._lock:
            return sum(len(subs) for subs in self._subs.values())

    def publish(self, session_id: str, frame: ServerFrame) -> None:
        with self._lock:
            subs = list(self._subs.get(session_id, ()))
        for sub in subs:
            sub.loop.call_soon_threadsafe(_offer, sub, frame)


def _offer(sub: Subscription, frame: ServerFrame) -> None:
    # A consumer that cannot keep up is cut off (it reconnects with since_seq) rather than growing memory.
    try:
        sub.queue.put_nowait(frame)
    except asyncio.QueueFull:
        sub.overflowed = True
        sub.overflow_event.set()
