"""Latency and throughput bookkeeping for the load test (pure, no I/O)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LatencyRecorder:
    """Collects end-to-end latencies (ms) and error counts by kind."""

    latencies_ms: list[float] = field(default_factory=list)
    answered_at: list[float] = field(default_factory=list)  # time.monotonic() of each answer
    errors: dict[str, int] = field(default_factory=dict)
    recommendations: int = 0
    warming_up: int = 0

    def record(self, latency_ms: float, *, got_recommendation: bool) -> None:
        self.latencies_ms.append(latency_ms)
        self.answered_at.append(time.monotonic())
        if got_recommendation:
            self.recommendations += 1
        else:
            self.warming_up += 1

    def record_error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1

    @property
    def n_ok(self) -> int:
        return len(self.latencies_ms)

    @property
    def n_errors(self) -> int:
        return sum(self.errors.values())


@dataclass(frozen=True)
class LatencySummary:
    n: int
    mean_ms: float
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float

    def as_dict(self) -> dict[str, float | int]:
        return {
            "n": self.n,
            "mean_ms": self.mean_ms,
            "p50_ms": self.p50_ms,
            "p95_ms": self.p95_ms,
            "p99_ms": self.p99_ms,
            "max_ms": self.max_ms,
        }


def summarize_latencies(latencies_ms: list[float]) -> LatencySummary:
    """Percentiles by numpy's default linear interpolation; all zeros for an empty sample."""
    if not latencies_ms:
        return LatencySummary(0, 0.0, 0.0, 0.0, 0.0, 0.0)
    arr = np.asarray(latencies_ms, dtype=float)
    p50, p95, p99 = np.percentile(arr, [50, 95, 99])
    return LatencySummary(
        n=int(arr.size),
        mean_ms=round(float(arr.mean()), 2),
        p50_ms=round(float(p50), 2),
        p95_ms=round(float(p95), 2),
        p99_ms=round(float(p99), 2),
        max_ms=round(float(arr.max()), 2),
    )


def latency_by_window(
    answered_at: list[float], latencies_ms: list[float], start: float, window_s: float
) -> list[dict[str, float | int]]:
    """p50 / p99 of the answers in each ``window_s`` from ``start`` (a backlog shows as it builds and
    drains: the first interval's priming, a steady state, or a queue that never clears)."""
    if not answered_at:
        return []
    at = (np.asarray(answered_at) - start) // window_s
    lat = np.asarray(latencies_ms, dtype=float)
    out: list[dict[str, float | int]] = []
    for k in np.unique(at[at >= 0]):
        chunk = lat[at == k]
        p50, p99 = np.percentile(chunk, [50, 99])
        out.append(
            {"from_s": round(float(k * window_s), 1), "n": int(chunk.size),
             "p50_ms": round(float(p50), 1), "p99_ms": round(float(p99), 1)}
        )  # fmt: skip
    return out
