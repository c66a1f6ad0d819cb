"""SessionSafety: one object per session that the app's ingest path calls (docs/SAFETY_API.md).

Not thread-safe by itself: the app calls it under the session's lock, like the model.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from models.safety.checks import EncoderWindow, QualityVerdict, Reading
from models.safety.codes import Mode
from models.safety.config import SafetyConfig
from models.safety.decision import ControlResultLike, SafetyDecision, SessionSafetyState
from models.safety.quality import SignalQualityMonitor
from models.safety.supervisor import stale_decision, supervise


def readings_to_restore(*, sample_interval_s: float, volume_period_min: float, window: int = 20) -> int:
    """How many of the latest stored readings ``SessionSafety.restore`` needs: the encoder window, the
    flat-line run and the jump baseline, and every reading of the volume-cap period (with fewer, a restart
    would forget volume already given and the cap would allow it again)."""
    history = 2 * window + 10
    if not (math.isfinite(sample_interval_s) and sample_interval_s > 0 and math.isfinite(volume_period_min)):
        return history
    return max(history, math.ceil(volume_period_min * 60.0 / sample_interval_s) + 1)


class SessionSafety:
    def __init__(
        self,
        cfg: SafetyConfig,
        *,
        mode: Mode = Mode.ADVISORY,
        last_enacted_rate_ml_min: float | None = None,
    ) -> None:
        self.config = cfg
        self.monitor = SignalQualityMonitor(cfg.quality)
        self.state = SessionSafetyState(mode=Mode(mode))
        if last_enacted_rate_ml_min is not None and math.isfinite(last_enacted_rate_ml_min):
            self.state.set_enacted(last_enacted_rate_ml_min, math.nan)
        self._stale_reported_for: float | None = None
        self._last_seq: int | None = None
        self._undecided: list[QualityVerdict] = []  # verdicts since the last decide() (a batch)

    @classmethod
    def restore(
        cls,
        cfg: SafetyConfig,
        readings: Iterable[Reading],
        *,
        mode: Mode = Mode.ADVISORY,
        last_enacted_rate_ml_min: float | None = None,
    ) -> SessionSafety:
        """Rebuild after a restart from the latest ``readings_to_restore(...)`` stored readings (oldest first)."""
        safety = cls(cfg, mode=mode)
        for reading in sorted(readings, key=lambda r: r.seq):
            now = reading.received_s if reading.received_s is not None else reading.time_s
            safety.observe(reading, now_s=now)
        safety._undecided.clear()  # their alarms were raised before the restart
        if last_enacted_rate_ml_min is not None and math.isfinite(last_enacted_rate_ml_min):
            safety.state.set_enacted(last_enacted_rate_ml_min, math.nan)
        return safety

    @property
    def mode(self) -> Mode:
        return self.state.mode

    def set_mode(self, mode: Mode) -> None:
        self.state.mode = Mode(mode)

    @property
    def last_enacted_rate_ml_min(self) -> float | None:
        return self.state.last_enacted_rate_ml_min

    def observe(self, reading: Reading, now_s: float) -> QualityVerdict:
        previous_time = self.monitor.last_time_s
        verdict = self.monitor.observe(reading, now_s)
        if self.monitor.last_time_s != previous_time:  # the reading was placed in time
            if previous_time is not None:
                self.state.ledger.add(previous_time, reading.time_s, reading.delivered_rate_ml_min)
            rate = reading.delivered_rate_ml_min
            newer = self.state.last_enacted_s is None or reading.time_s > self.state.last_enacted_s
            if math.isfinite(rate) and newer:
                self.state.set_enacted(rate, reading.time_s)
            self._last_seq = reading.seq
        latest = verdict.map_mmhg if verdict.usable else verdict.latest_map_mmhg
        if latest is not None and math.isfinite(latest):
            self.state.latest_map_mmhg = latest  # known to the stale watchdog's hold, after a restore too
        self._undecided.append(verdict)
        del self._undecided[:-64]
        return verdict

    def encoder_window(self) -> EncoderWindow:
        return self.monitor.encoder_window()

    def decide(
        self, outcome: ControlResultLike | BaseException | None, verdict: QualityVerdict, *, now_s: float
    ) -> SafetyDecision:
        earlier = [v for v in self._undecided if v is not verdict]
        self._undecided.clear()
        decision = supervise(
            outcome,
            verdict,
            self.config,
            self.state,
            now_s=now_s,
            window=self.monitor.encoder_window(),
            earlier=earlier,
        )
        if self.state.mode == Mode.CLOSED_LOOP:
            # The pump applies the decision: it is the enacted rate until the next report says otherwise.
            self.record_enacted(decision.rate_ml_min, decision.issued_s)
        return decision

    def is_stale(self, now_s: float) -> bool:
        return self.monitor.is_stale(now_s)

    def check_stale(self, now_s: float) -> SafetyDecision | None:
        """A fallback decision with a stale_data alarm, once per silent stretch; None otherwise."""
        last = self.monitor.last_time_s
        if last is None or not self.monitor.is_stale(now_s) or self._stale_reported_for == last:
            return None
        self._stale_reported_for = last
        decision = stale_decision(
            self.config, self.state, now_s=now_s, last_time_s=last, based_on_seq=self._last_seq
        )
        if self.state.mode == Mode.CLOSED_LOOP:
            self.record_enacted(decision.rate_ml_min, decision.issued_s)
        return decision

    def record_enacted(self, rate_ml_min: float, time_s: float) -> None:
        """A rate a clinician started (advisory) or the pump applied (closed loop)."""
        if not math.isfinite(rate_ml_min):
            return
        self.state.set_enacted(rate_ml_min, time_s)
