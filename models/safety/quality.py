"""Signal quality per reading: the monitor that applies the checks (``models.safety.checks``) and
builds the encoder window.

The monitor keeps only what the checks need (the encoder window, a short baseline, the flat-line
run and a pending jump), so it is rebuilt after a restart by replaying the recent readings.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from models.safety.checks import (
    EncoderWindow,
    QualityVerdict,
    Reading,
    check_timestamp,
    check_value,
    is_stale,
    valid_until,
)
from models.safety.codes import Level, Reason, ReasonCode
from models.safety.config import QualityConfig


@dataclass
class _Slot:
    map_mmhg: float
    rate_ml_min: float
    filled: bool


@dataclass
class SignalQualityMonitor:
    """Applies the checks reading by reading and keeps the encoder window (carry-forward for bad slots)."""

    cfg: QualityConfig
    last_time_s: float | None = None
    last_seq: int | None = None
    last_good_mmhg: float | None = None
    _slots: deque[_Slot] = field(init=False)
    _baseline: deque[float] = field(init=False)
    _pending: list[float] = field(default_factory=list, init=False)
    _flat_value: float | None = field(default=None, init=False)
    _flat_run: int = field(default=0, init=False)
    _flat_start_s: float = field(default=math.nan, init=False)
    # profound hypotension: the current run of low readings, whether it followed on from the reading
    # before it, and the open episode (see _profound)
    _low_run: list[float] = field(default_factory=list, init=False)
    _low_run_approached: bool = field(default=False, init=False)
    _prev_value: float | None = field(default=None, init=False)
    _prev_time_s: float | None = field(default=None, init=False)
    profound: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        self._slots = deque(maxlen=max(self.cfg.window, self.cfg.history))
        self._baseline = deque(maxlen=self.cfg.baseline_count)

    @classmethod
    def restore(cls, cfg: QualityConfig, readings: Iterable[Reading]) -> SignalQualityMonitor:
        """Rebuild the state by replaying stored readings (in seq order) with their receive times."""
        monitor = cls(cfg)
        for reading in sorted(readings, key=lambda r: r.seq):
            now = reading.received_s if reading.received_s is not None else reading.time_s
            monitor.observe(reading, now_s=now)
        return monitor

    def observe(self, reading: Reading, now_s: float) -> QualityVerdict:
        cfg = self.cfg
        time_flags = check_timestamp(reading.time_s, now_s, self.last_time_s, cfg)
        if time_flags:
            # A reading with a bad time cannot be placed in the window; the stream clock is unchanged.
            anchor = self.last_time_s if self.last_time_s is not None else now_s - cfg.stale_after_s
            if not math.isfinite(anchor):
                anchor = -cfg.stale_after_s
            return QualityVerdict(
                reading.seq, False, time_flags, False, anchor, valid_until(anchor, cfg), reading.map_mmhg
            )

        flags: list[Reason] = []
        rate = self._sanitised_rate(reading.delivered_rate_ml_min)
        flags.extend(self._handle_gap(reading.time_s, rate))

        value = reading.map_mmhg
        value_flags = check_value(value, cfg)
        flags.extend(value_flags)
        flat = self._flat_line(value, reading.time_s)
        if flat is not None:
            flags.append(flat)
        usable = not value_flags and flat is None
        if usable:
            jump_flag, usable = self._jump(value)
            if jump_flag is not None:
                flags.append(jump_flag)
        profound_flag = self._profound(value, reading.time_s, usable, flat is not None)
        if profound_flag is not None:
            flags.append(profound_flag)

        if usable:
            self._slots.append(_Slot(value, rate, False))
            self.last_good_mmhg = value
            self._baseline.append(value)
        elif self.last_good_mmhg is not None:
            self._slots.append(_Slot(self.last_good_mmhg, rate, True))
        else:
            self._slots.clear()
        self.last_time_s = reading.time_s
        self.last_seq = reading.seq

        window = self.encoder_window()
        run_controller = usable and window.ready
        if self.profound and run_controller:
            self.profound = False  # back in the model's range and the window refilled: the model resumes
        return QualityVerdict(
            seq=reading.seq,
            usable=usable,
            flags=tuple(flags),
            run_controller=run_controller,
            anchor_s=reading.time_s,
            valid_until_s=valid_until(reading.time_s, cfg),
            map_mmhg=value,
            suspect_since_s=self._flat_start_s if flat is not None else None,
            rescue=self.profound,
            last_good_mmhg=self.last_good_mmhg,
            latest_map_mmhg=self._prev_value,
        )

    def encoder_window(self) -> EncoderWindow:
        """The newest ``history`` readings for the controller; readiness is judged on the newest ``window``."""
        cfg = self.cfg
        history = list(self._slots)
        slots = history[-cfg.window :]
        filled = sum(slot.filled for slot in slots)
        maps = np.array([slot.map_mmhg for slot in history], dtype=np.float64)
        rates = np.array([slot.rate_ml_min for slot in history], dtype=np.float64)
        reason: Reason | None = None
        needed = 0
        if len(slots) < cfg.window:
            needed = cfg.window - len(slots)
            reason = Reason(
                ReasonCode.WARMING_UP,
                Level.INFO,
                f"warming up: {needed} more readings needed for the {cfg.window}-reading window",
            )
        elif filled > cfg.max_filled_in_window:
            needed = filled - cfg.max_filled_in_window
            reason = Reason(
                ReasonCode.WINDOW_DEGRADED,
                Level.INFO,
                f"{filled} of {cfg.window} window slots carried forward (limit {cfg.max_filled_in_window})",
            )
        return EncoderWindow(reason is None, maps, rates, filled, needed, reason)

    def is_stale(self, now_s: float) -> bool:
        return is_stale(self.last_time_s, now_s, self.cfg)

    # -- the individual stateful checks ------------------------------------------------------------

    def _sanitised_rate(self, rate: float) -> float:
        if math.isfinite(rate):
            return max(0.0, rate)
        return self._slots[-1].rate_ml_min if self._slots else 0.0

    def _handle_gap(self, time_s: float, rate: float) -> list[Reason]:
        if self.last_time_s is None:
            return []
        intervals = (time_s - self.last_time_s) / self.cfg.sample_interval_s
        if not math.isfinite(intervals):
            intervals = math.inf
        missed = round(intervals) - 1 if intervals < 1e9 else 10**9
        if missed <= 0:
            return []
        if missed > self.cfg.max_gap_fill_samples:
            self._slots.clear()
            self._baseline.clear()
            self._pending.clear()
            self._flat_value, self._flat_run = None, 0
            return [
                Reason(
                    ReasonCode.GAP_RESET,
                    Level.INFO,
                    f"{missed} missed samples (> {self.cfg.max_gap_fill_samples}): encoder window restarts",
                )
            ]
        if self.last_good_mmhg is not None:
            for _ in range(missed):
                self._slots.append(_Slot(self.last_good_mmhg, rate, True))
        return [
            Reason(
                ReasonCode.GAP_FILLED,
                Level.INFO,
                f"{missed} missed samples filled with the last good MAP",
            )
        ]

    def _flat_line(self, value: float, time_s: float) -> Reason | None:
        if not math.isfinite(value):
            self._flat_value, self._flat_run = None, 0
            return None
        if self._flat_value is not None and abs(value - self._flat_value) <= self.cfg.flat_tolerance_mmhg:
            self._flat_run += 1
        else:
            self._flat_value, self._flat_run, self._flat_start_s = value, 1, time_s
        if self._flat_run >= self.cfg.flat_line_count:
            return Reason(
                ReasonCode.FLAT_LINE,
                Level.WARNING,
                f"MAP {value:.1f} mmHg unchanged for {self._flat_run} readings: sensor stuck?",
            )
        return None

    def _jump(self, value: float) -> tuple[Reason | None, bool]:
        """Classify a plausible value against the recent median: (flag, usable)."""
        cfg = self.cfg
        if not self._baseline:
            return None, True
        baseline = statistics.median(self._baseline)
        if abs(value - baseline) <= cfg.jump_threshold_mmhg:
            if self._pending:
                n = len(self._pending)
                self._pending.clear()
                return (
                    Reason(
                        ReasonCode.SPIKE,
                        Level.INFO,
                        f"jump of {n} reading(s) returned to {baseline:.1f} mmHg: treated as an artefact",
                    ),
                    True,
                )
            return None, True
        self._pending.append(value)
        # A jump too big to be physiology within seconds must persist longer before it is believed.
        big = any(abs(v - baseline) > cfg.large_jump_mmhg for v in self._pending)
        needed = cfg.large_shift_confirm_count if big else cfg.level_shift_confirm_count
        self._pending = self._pending[-cfg.large_shift_confirm_count :]
        recent = self._pending[-needed:]
        same_side = all((v > baseline) == (value > baseline) for v in recent)
        steady = max(recent) - min(recent) <= cfg.jump_threshold_mmhg
        if len(self._pending) >= needed and same_side and steady:
            self._pending = recent
            self._accept_level_shift()
            return (
                Reason(
                    ReasonCode.LEVEL_SHIFT,
                    Level.WARNING,
                    f"MAP moved from {baseline:.1f} to {value:.1f} mmHg and stayed for "
                    f"{needed} readings: accepted; check transducer zero and height",
                ),
                True,
            )
        return (
            Reason(
                ReasonCode.SUSPECT_JUMP,
                Level.WARNING,
                f"MAP {value:.1f} mmHg is {value - baseline:+.1f} mmHg from the recent median: held out",
            ),
            False,
        )

    def _profound(self, value: float, time_s: float, usable: bool, flat: bool) -> Reason | None:
        """Tell profound hypotension (physiology) from a low artefact; the flag while an episode is open.

        A low value (zeroing_below <= MAP < plausible_low) joins the run of low readings. The run is
        physiology once it holds ``profound_confirm_count`` readings that follow on from the reading
        before the run and from each other within ``jump_threshold_mmhg`` per sample (a fall through
        30 mmHg), or ``profound_sustained_count`` readings without that approach; never while every
        value is identical (a stuck transducer). An isolated low, a sampling low of 2-6 samples after a
        normal pressure, a zeroing (< 5 mmHg) or non-finite value does not qualify.
        """
        cfg = self.cfg
        low = math.isfinite(value) and cfg.zeroing_below_mmhg <= value < cfg.plausible_low_mmhg
        prev, prev_t = self._prev_value, self._prev_time_s
        recent = (
            prev_t is not None and time_s - prev_t <= (cfg.max_gap_fill_samples + 1.5) * cfg.sample_interval_s
        )
        follows = recent and prev is not None and abs(value - prev) <= cfg.jump_threshold_mmhg
        if low or usable:
            self._prev_value, self._prev_time_s = value, time_s
        if not low:
            # A usable reading just above 30 does not break the run: MAP hovering at 30 (29, 31, 28.5,
            # ...) is one fall, not a series of isolated lows.
            if flat or (usable and value >= cfg.plausible_low_mmhg + cfg.profound_hover_mmhg):
                self._low_run.clear()
            still_low = prev is not None and prev < cfg.plausible_low_mmhg
            return self._profound_reason(value) if self.profound and not usable and still_low else None
        if not self._low_run:
            self._low_run_approached = follows
        elif not follows:
            self._low_run, self._low_run_approached = [], False
        self._low_run.append(value)
        del self._low_run[: -cfg.profound_sustained_count]
        if not self.profound:
            run = self._low_run
            needed = cfg.profound_confirm_count if self._low_run_approached else cfg.profound_sustained_count
            varied = max(run) - min(run) > cfg.flat_tolerance_mmhg
            if len(run) >= needed and varied:
                self.profound = True
                self._baseline.clear()  # judge the way back up against the low pressures, not the old ones
                self._pending.clear()
        if self.profound:
            self._baseline.append(value)
            return self._profound_reason(value)
        return None

    def _profound_reason(self, value: float) -> Reason:
        shown = f"MAP {value:.1f} mmHg" if math.isfinite(value) else "the newest reading is not usable"
        return Reason(
            ReasonCode.PROFOUND_HYPOTENSION,
            Level.URGENT,
            f"profound hypotension: sustained MAP below {self.cfg.plausible_low_mmhg:.0f} mmHg with a "
            f"consistent trend ({shown}); treated as physiology, not an artefact",
        )

    def _accept_level_shift(self) -> None:
        # The held-out readings were real after all: put them back into their window slots.
        earlier = self._pending[:-1]
        carried = [slot for slot in list(self._slots)[-len(earlier) :] if slot.filled] if earlier else []
        if len(carried) == len(earlier):
            for slot, value in zip(carried, earlier, strict=True):
                slot.map_mmhg, slot.filled = value, False
        self._baseline.clear()
        self._baseline.extend(self._pending)
        self._pending.clear()
