"""CPU and memory of the server, of this client and of the whole machine during a load run (psutil)."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from typing import Any

import psutil


@dataclass
class _Series:
    samples: list[float] = field(default_factory=list)

    def add(self, value: float) -> None:
        self.samples.append(value)

    def mean(self) -> float:
        return sum(self.samples) / len(self.samples) if self.samples else 0.0

    def max(self) -> float:
        return max(self.samples) if self.samples else 0.0


class ResourceMonitor:
    """Samples every ``period_s`` in a background thread; CPU in percent of one core (200 = both cores)."""

    def __init__(self, server_pid: int | None, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._server = _process(server_pid)
        self._client = psutil.Process(os.getpid())
        self.server_cpu = _Series()
        self.server_rss_mb = _Series()
        self.client_cpu = _Series()
        self.machine_cpu = _Series()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="resource-monitor", daemon=True)
        self._load_start = os.getloadavg()

    def start(self) -> None:
        for proc in (self._server, self._client):
            if proc is not None:
                _cpu(proc)  # the first cpu_percent() call only sets the baseline
        psutil.cpu_percent(None)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(self.period_s * 3)

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            if self._server is not None:
                cpu = _cpu(self._server)
                if cpu is not None:
                    self.server_cpu.add(cpu)
                    self.server_rss_mb.add(_rss_mb(self._server))
            cpu = _cpu(self._client)
            if cpu is not None:
                self.client_cpu.add(cpu)
            self.machine_cpu.add(psutil.cpu_percent(None) * psutil.cpu_count())

    def report(self) -> dict[str, Any]:
        cores = psutil.cpu_count() or 1
        server = None
        if self._server is not None:
            server = {
                "pid": self._server.pid,
                "cpu_pct_mean": round(self.server_cpu.mean(), 1),
                "cpu_pct_max": round(self.server_cpu.max(), 1),
                "rss_mb_mean": round(self.server_rss_mb.mean(), 1),
                "rss_mb_max": round(self.server_rss_mb.max(), 1),
            }
        machine_mean = self.machine_cpu.mean()
        others = machine_mean - self.client_cpu.mean() - (self.server_cpu.mean() if server else 0.0)
        return {
            "cpu_unit": "percent of one core",
            "cores": cores,
            "server": server,
            "client_cpu_pct_mean": round(self.client_cpu.mean(), 1),
            "machine_cpu_pct_mean": round(machine_mean, 1),
            "other_processes_cpu_pct_mean": round(max(0.0, others), 1),
            "load_average_1min_start": round(self._load_start[0], 2),
            "load_average_1min_end": round(os.getloadavg()[0], 2),
        }


def _process(pid: int | None) -> psutil.Process | None:
    if pid is None:
        return None
    try:
        return psutil.Process(pid)
    except psutil.Error:
        return None


def _cpu(proc: psutil.Process) -> float | None:
    # `python -m app serve` is one process (its compute threads included), so no children to add.
    try:
        return float(proc.cpu_percent(None))
    except psutil.Error:
        return None


def _rss_mb(proc: psutil.Process) -> float:
    try:
        return float(proc.memory_info().rss) / 2**20
    except psutil.Error:
        return 0.0
