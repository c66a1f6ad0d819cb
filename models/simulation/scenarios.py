"""The paper's four hemorrhage scenarios and the closed-loop protocol timing (paper sections II-B-2, IV).

Scenarios come from ``closed_loop.scenarios`` of the paper's ``tables.json`` (the copy shipped in
``models/data``, read by ``models.paper``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import Any

from models.paper import paper_tables

DT_MIN = 0.1
DURATION_MIN = 180.0
CONTROL_START_MIN = 30.0
FINE_TUNE_TIMES_MIN: tuple[float, ...] = (60.0, 90.0, 120.0, 150.0)
FINE_TUNE_WINDOW_MIN = 30.0


def step_index(time_min: float, dt_min: float = DT_MIN) -> int:
    """The sample index of ``time_min`` on the ``dt_min`` grid (times are multiples of the grid)."""
    return round(time_min / dt_min)


@dataclass(frozen=True)
class HemorrhageEvent:
    """A bleed active over ``[start_min, end_min)`` that makes MAP fall at ``rate_mmhg_per_min``."""

    start_min: float
    end_min: float
    rate_mmhg_per_min: float

    def __post_init__(self) -> None:
        if not (0.0 <= self.start_min < self.end_min):
            raise ValueError(f"hemorrhage window must satisfy 0 <= start < end, got {self}")
        if self.rate_mmhg_per_min < 0.0:
            raise ValueError(f"hemorrhage rate must be >= 0 mmHg/min, got {self.rate_mmhg_per_min}")

    @property
    def duration_min(self) -> float:
        return self.end_min - self.start_min

    def active_at_step(self, k: int, dt_min: float = DT_MIN) -> bool:
        """True if the interval ``[t_k, t_k+1)`` lies inside the bleed (integer grid, no float drift)."""
        return step_index(self.start_min, dt_min) <= k < step_index(self.end_min, dt_min)


@dataclass(frozen=True)
class Scenario:
    name: str
    hemorrhage: tuple[HemorrhageEvent, ...]
    duration_min: float = DURATION_MIN
    control_start_min: float = CONTROL_START_MIN
    fine_tune_times_min: tuple[float, ...] = field(default=FINE_TUNE_TIMES_MIN)
    fine_tune_window_min: float = FINE_TUNE_WINDOW_MIN

    def active_event(self, k: int, dt_min: float = DT_MIN) -> HemorrhageEvent | None:
        for event in self.hemorrhage:
            if event.active_at_step(k, dt_min):
                return event
        return None

    def hemorrhage_rate_mmhg_per_min(self, k: int, dt_min: float = DT_MIN) -> float:
        event = self.active_event(k, dt_min)
        return 0.0 if event is None else event.rate_mmhg_per_min

    def shortened(self, duration_min: float) -> Scenario:
        """The same scenario cut at ``duration_min`` (events and fine-tunes beyond it dropped): for tests."""
        return Scenario(
            name=self.name,
            hemorrhage=tuple(e for e in self.hemorrhage if e.start_min < duration_min),
            duration_min=duration_min,
            control_start_min=self.control_start_min,
            fine_tune_times_min=tuple(t for t in self.fine_tune_times_min if t < duration_min),
            fine_tune_window_min=self.fine_tune_window_min,
        )


def scenarios_from_tables(tables: dict[str, Any]) -> dict[str, Scenario]:
    """The scenarios in ``tables["closed_loop"]["scenarios"]`` (the paper's ``tables.json`` layout)."""
    out: dict[str, Scenario] = {}
    for name, spec in tables["closed_loop"]["scenarios"].items():
        events = tuple(
            HemorrhageEvent(float(e["start_min"]), float(e["end_min"]), float(e["rate_mmhg_per_min"]))
            for e in spec["hemorrhage"]
        )
        out[str(name)] = Scenario(str(name), events)
    return out


@cache
def paper_scenarios() -> dict[str, Scenario]:
    """Scenarios 1-4 of the paper (section IV, Fig. 8, Table IV)."""
    return scenarios_from_tables(paper_tables())


def get_scenario(name: str | Scenario) -> Scenario:
    if isinstance(name, Scenario):
        return name
    known = paper_scenarios()
    try:
        return known[str(name)]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; known: {', '.join(known)}") from None
