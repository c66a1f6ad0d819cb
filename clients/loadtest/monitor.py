"""CPU and memory of the server, of this client and of the whole machine during a load run (psutil)."""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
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

    def __init__(self, server_pid: int | Sequence[int] | None, period_s: float = 1.0) -> None:
        """``server_pid``: the service's pid, or every instance's pid (their CPU and memory are summed)."""
        self.period_s = period_s
        pids = [] if server_pid is None else [server_pid] if isinstance(server_pid, int) else list(server_pid)
        self._servers = [proc for proc in map(_process, pids) if proc is not None]
        # one Process object per pid, so that cpu_percent() keeps its baseline between samples
        self._known: dict[int, psutil.Process] = {proc.pid: proc for proc in self._servers}
        self._client = psutil.Process(os.getpid())
        self.server_cpu = _Series()
        self.server_rss_mb = _Series()
        self.instance_cpu: dict[int, _Series] = {proc.pid: _Series() for proc in self._servers}
        self.client_cpu = _Series()
        self.machine_cpu = _Series()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="resource-monitor", daemon=True)
        self._load_start = os.getloadavg()

    def _tree(self, proc: psutil.Process) -> list[psutil.Process]:
        """An instance and its worker processes (`serve --workers N`: the parent only supervises)."""
        try:
            found = [proc, *proc.children(recursive=True)]
        except psutil.Error:
            return [proc]
        return [self._known.setdefault(p.pid, p) for p in found]

    def start(self) -> None:
        for proc in (*(p for server in self._servers for p in self._tree(server)), self._client):
            _cpu(proc)  # the first cpu_percent() call only sets the baseline
        psutil.cpu_percent(None)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(self.period_s * 3)

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            if self._servers:
                total_cpu, total_rss, seen = 0.0, 0.0, 0
                for proc in self._servers:
                    tree = self._tree(proc)
                    cpus = [c for c in map(_cpu, tree) if c is not None]
                    if cpus:  # a worker seen for the first time adds from the next sample on
                        tree_cpu, rss = float(sum(cpus)), sum(map(_rss_mb, tree))
                        self.instance_cpu[proc.pid].add(tree_cpu)
                        total_cpu, total_rss, seen = total_cpu + tree_cpu, total_rss + rss, seen + 1
                if seen:
                    self.server_cpu.add(total_cpu)
                    self.server_rss_mb.add(total_rss)
            cpu = _cpu(self._client)
            if cpu is not None:
                self.client_cpu.add(cpu)
            self.machine_cpu.add(psutil.cpu_percent(None) * psutil.cpu_count())

    def report(self) -> dict[str, Any]:
        cores = psutil.cpu_count() or 1
        server = None
        if self._servers:
            server = {
                "pid": self._servers[0].pid,
                "instances": {str(pid): round(series.mean(), 1) for pid, series in self.instance_cpu.items()},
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
    try:
        return float(proc.cpu_percent(None))
    except psutil.Error:
        return None


def _rss_mb(proc: psutil.Process) -> float:
    try:
        return float(proc.memory_info().rss) / 2**20
    except psutil.Error:
        return 0.0
