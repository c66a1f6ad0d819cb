"""Alarm specifications: plain data the app stores, pushes on the WebSocket and lets clinicians acknowledge."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from models.safety.codes import AlarmType, Level, ReasonCode


@dataclass(frozen=True)
class AlarmSpec:
    type: AlarmType
    level: Level
    code: ReasonCode
    message: str
    raised_s: float
    seq: int | None = None
    detail: dict[str, float | str | int | None] = field(default_factory=dict)

    @property
    def key(self) -> str:
        """One open alarm per key per session: the app coalesces and silences by it."""
        return alarm_key(self.type, self.code)

    def to_dict(self) -> dict[str, Any]:
        detail = {
            k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in self.detail.items()
        }
        return {
            "type": self.type.value,
            "level": self.level.value,
            "code": self.code.value,
            "key": self.key,
            "message": self.message,
            "raised_s": self.raised_s,
            "seq": self.seq,
            "detail": detail,
        }


def alarm_key(alarm_type: AlarmType, code: ReasonCode) -> str:
    return f"{alarm_type.value}:{code.value}"


def fine_tune_rejected_alarm(
    reason: str, rmse_before_mmhg: float, rmse_after_mmhg: float, *, now_s: float
) -> AlarmSpec:
    """A fine-tune that did not beat the current model on the held-back slice: the old model stays."""
    return AlarmSpec(
        type=AlarmType.FINE_TUNE_REJECTED,
        level=Level.WARNING,
        code=ReasonCode.FINE_TUNE_REJECTED,
        message=(
            f"fine-tune rejected ({reason}): held-back RMSE {rmse_after_mmhg:.2f} mmHg vs "
            f"{rmse_before_mmhg:.2f} mmHg before; the current model stays in use"
        ),
        raised_s=now_s,
        detail={"reason": reason, "rmse_before_mmhg": rmse_before_mmhg, "rmse_after_mmhg": rmse_after_mmhg},
    )
