"""WebSocket stream client: authenticates first, keeps sequence numbers, replays what it missed."""

from clients.stream.client import (
    ReadingOutcome,
    ReadingRejected,
    StreamAuthRefused,
    StreamClient,
    StreamClosed,
    stream_url,
)
from clients.stream.frames import (
    AckFrame,
    AlarmFrame,
    ErrorFrame,
    Frame,
    JobFrame,
    ReadyFrame,
    RecommendationFrame,
    parse_frame,
)

__all__ = [
    "AckFrame",
    "AlarmFrame",
    "ErrorFrame",
    "Frame",
    "JobFrame",
    "ReadingOutcome",
    "ReadingRejected",
    "ReadyFrame",
    "RecommendationFrame",
    "StreamAuthRefused",
    "StreamClient",
    "StreamClosed",
    "parse_frame",
    "stream_url",
]
