"""Signal quality, the pure part: one reading (``Reading``), what the monitor says of it
(``QualityVerdict``, ``EncoderWindow``) and the checks that need no history (value, timestamp, staleness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from models.safety.codes import Level, Reason, ReasonCode
from models.safety.config import QualityConfig


@dataclass(frozen=True)
class Reading:
    """One MAP sample; ``delivered_rate_ml_min`` is the rate that ran over (previous reading, this one]."""

    seq: int
    time_s: float
    map_mmhg: float
    delivered_rate_ml_min: float
    received_s: float | None = None


@dataclass(frozen=True)
class QualityVerdict:
    seq: int
    usable: bool
    flags: tuple[Reason, ...]
    run_controller: bool
    anchor_s: float
    valid_until_s: float
    map_mmhg: float = math.nan
    suspect_since_s: float | None = None  # a stuck run was detected late: data since then is suspect too
    rescue: bool = False  # a profound-hypotension episode is open: the supervisor gives the rescue rate
    last_good_mmhg: float | None = None  # the newest MAP the model may use (for the below-floor hold)
    latest_map_mmhg: float | None = None  # the newest physiological MAP: usable, or a profound low

    def codes(self) -> list[str]:
        return [flag.code.value for flag in self.flags]

    def has(self, code: ReasonCode) -> bool:
        return any(flag.code == code for flag in self.flags)

    def to_dict(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "usable": self.usable,
            "run_controller": self.run_controller,
            "flags": [flag.to_dict() for flag in self.flags],
            "anchor_s": self.anchor_s,
            "valid_until_s": self.valid_until_s,
            "suspect_since_s": self.suspect_since_s,
            "rescue": self.rescue,
        }


@dataclass(frozen=True)
class EncoderWindow:
    ready: bool
    map_window: np.ndarray
    infusion_window: np.ndarray
    filled: int
    readings_needed: int
    reason: Reason | None


def check_value(map_mmhg: float, cfg: QualityConfig) -> tuple[Reason, ...]:
    """Flags for a MAP value on its own: non-finite, implausible, zeroing and flush artefacts."""
    if not math.isfinite(map_mmhg):
        return (Reason(ReasonCode.NON_FINITE_MAP, Level.WARNING, f"MAP is {map_mmhg!r}, not a number"),)
    flags: list[Reason] = []
    if map_mmhg < cfg.plausible_low_mmhg:
        flags.append(
            Reason(
                ReasonCode.IMPLAUSIBLE_LOW,
                Level.WARNING,
                f"MAP {map_mmhg:.1f} mmHg below the plausible {cfg.plausible_low_mmhg:.0f} mmHg",
            )
        )
        if abs(map_mmhg) < cfg.zeroing_below_mmhg:
            flags.append(
                Reason(
                    ReasonCode.ZEROING_ARTEFACT,
                    Level.WARNING,
                    f"MAP {map_mmhg:.1f} mmHg near zero: transducer open to air or being zeroed",
                )
            )
    elif map_mmhg > cfg.plausible_high_mmhg:
        flags.append(
            Reason(
                ReasonCode.IMPLAUSIBLE_HIGH,
                Level.WARNING,
                f"MAP {map_mmhg:.1f} mmHg above the plausible {cfg.plausible_high_mmhg:.0f} mmHg",
            )
        )
        if map_mmhg >= cfg.flush_above_mmhg:
            flags.append(
                Reason(
                    ReasonCode.FLUSH_ARTEFACT,
                    Level.WARNING,
                    f"MAP {map_mmhg:.1f} mmHg: pressurised line flush or sampling",
                )
            )
    return tuple(flags)


def check_timestamp(
    time_s: float, now_s: float, last_time_s: float | None, cfg: QualityConfig
) -> tuple[Reason, ...]:
    """Flags for a reading's time: from the future beyond the tolerance, or not after the previous one."""
    if not math.isfinite(time_s):
        return (Reason(ReasonCode.TIME_NOT_INCREASING, Level.WARNING, f"reading time is {time_s!r}"),)
    if math.isfinite(now_s) and time_s > now_s + cfg.future_tolerance_s:
        return (
            Reason(
                ReasonCode.FUTURE_TIMESTAMP,
                Level.WARNING,
                f"reading is {time_s - now_s:.1f} s in the future (tolerance {cfg.future_tolerance_s:.0f} s)",
            ),
        )
    if last_time_s is not None and time_s <= last_time_s:
        return (
            Reason(
                ReasonCode.TIME_NOT_INCREASING,
                Level.WARNING,
                f"reading time is {last_time_s - time_s:.1f} s at or before the previous reading",
            ),
        )
    return ()


def valid_until(anchor_s: float, cfg: QualityConfig) -> float:
    """A recommendation based on a reading at ``anchor_s`` expires when the stream would be stale."""
    return anchor_s + cfg.stale_after_s


def is_stale(last_time_s: float | None, now_s: float, cfg: QualityConfig) -> bool:
    """No reading for ``stale_after_intervals`` sample intervals (by the 2nd missed sample by default)."""
    if last_time_s is None:
        return False
    return not (now_s < last_time_s + cfg.stale_after_s)
