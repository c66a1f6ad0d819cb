"""CPU offload: model and solver work runs in a bounded thread pool with a timeout, never on the event loop."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import TypeVar

from models.safety import SolverTimeout

T = TypeVar("T")


class ComputePool:
    def __init__(self, workers: int, torch_threads: int = 1) -> None:
        self._torch_threads = torch_threads
        self._pool = ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix="rdss-compute", initializer=self._init_worker
        )

    def _init_worker(self) -> None:
        import torch

        torch.set_num_threads(self._torch_threads)

    def run(self, fn: Callable[[], T], timeout_s: float) -> T:
        """Run ``fn`` in the pool; raise SolverTimeout after ``timeout_s`` (the work itself finishes later)."""
        future = self._pool.submit(fn)
        try:
            return future.result(timeout=timeout_s)
        except FutureTimeout as exc:
            future.cancel()
            raise SolverTimeout(f"solve exceeded {timeout_s:g} s") from exc

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
