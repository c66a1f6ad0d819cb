"""One factory for every controller a session or the simulator can run: the MPCs and PI titration."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from models.control.config import CONTROLLER_NAMES, ControllerConfig, ControlResult
from models.control.pi import PI_NAME, PIController

CONTROLLER_KINDS: dict[str, str] = {"pi": PI_NAME, **CONTROLLER_NAMES}


class Controller(Protocol):
    """What the closed-loop engine and the service call on a controller."""

    kind: str
    name: str

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult: ...

    def reset(self) -> None: ...

    def update_model(self, model: Any) -> None: ...


def make_controller(kind: str, model: Any, config: ControllerConfig | None = None) -> Controller:
    """``kind`` in ``{"pi", "srbf", "sq", "q"}``; PI ignores ``model`` (it needs none)."""
    if kind == "pi":
        return PIController(config=config)
    from models.control.mpc import make_controller as make_mpc

    return make_mpc(kind, model, config)
