"""Bounds on a reading's seq and time, checked before anything is stored (docs/safety.md, "Time").

A reading with a bad clock is stored and flagged by the safety layer when it can be (a future time:
not placed, the session clock does not move); these bounds refuse what could never be placed
sensibly: a seq that leaves no room after it, a first reading far from the server clock, a jump of
more than a day.
"""

from __future__ import annotations

from datetime import datetime

from app.errors import Invalid

MAX_FIRST_SEQ = 2**32  # a 32-bit device counter; far below the JSON-safe 2**53, so later seqs fit
MAX_SEQ_GAP = 1_000_000  # > 69 days of 6-s readings missed; more is a corrupt counter
MAX_FIRST_READING_AGE_S = 3600.0  # server clock: a first reading (or backfill) at most an hour old
MAX_FORWARD_JUMP_S = 86_400.0  # more than a day after the previous reading is a wrong clock


def check_seq(seq: int, previous: int | None, field: str) -> None:
    if previous is None and seq > MAX_FIRST_SEQ:
        raise Invalid(
            f"the first seq of a session may be at most {MAX_FIRST_SEQ} (got {seq}): later readings need room",
            field=field,
        )
    if previous is not None and seq - previous > MAX_SEQ_GAP:
        raise Invalid(
            f"seq {seq} jumps {seq - previous} past the previous seq {previous} (limit {MAX_SEQ_GAP})",
            field=field,
        )


def check_time(
    time: datetime, *, placed_s: float | None, server_now_s: float, server_clock: bool, field: str
) -> float:
    """The reading's Unix time, after checking it against the session's placed clock."""
    time_s = time.timestamp()
    if placed_s is None:
        if server_clock and time_s < server_now_s - MAX_FIRST_READING_AGE_S:
            raise Invalid(
                f"the first reading is {(server_now_s - time_s) / 3600.0:.1f} h before the server clock "
                f"(limit {MAX_FIRST_READING_AGE_S / 3600.0:g} h): check the device clock, or create the "
                'session with safety.clock = "readings" to replay recorded data',
                field=field,
            )
        return time_s
    if time_s < placed_s:
        raise Invalid("time is earlier than the previous reading", field=field)
    if time_s - placed_s > MAX_FORWARD_JUMP_S:
        raise Invalid(
            f"time jumps {(time_s - placed_s) / 3600.0:.1f} h past the previous reading "
            f"(limit {MAX_FORWARD_JUMP_S / 3600.0:g} h): check the device clock",
            field=field,
        )
    return time_s
