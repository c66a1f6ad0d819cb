"""Service CPU per reading, stage by stage, around the sRBF-MPC solve.

    python benchmarks/ingest_profile.py --json [--sessions 20] [--readings 40] [--server/--no-server]

Two measurements of the same ingest path (one reading per POST, as a bedside monitor sends them):

1. **Stage table, in process.** The app runs under ``fastapi.testclient``; the ingest path's steps are
   wrapped with timers of the *calling thread's* CPU time (``time.thread_time``; the solve runs in the
   compute pool's thread and is timed there). Nested stages are exclusive: the commit's time is not also
   counted under its caller. Parsing the request and serialising the answer happen inside FastAPI, so
   they are timed here as the same calls on the same bodies (``ReadingBatch`` from the JSON bytes, the
   ``IngestOut`` response to JSON bytes).
2. **Whole server, out of process** (``--server``): ``python -m app serve`` on a fresh SQLite directory,
   driven over HTTP keep-alive by this process; the server's CPU (utime + stime from ``/proc``) per
   reading. The difference to the stage sum is the framework (uvicorn, Starlette routing, dependency
   injection, logging, metrics middleware).

Sessions use the readings clock (replay), so nothing waits on real time. Nothing passes or fails on a
time; the script measures and prints. Data: synthetic MAP around 65 mmHg with noise, not a cohort.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import typer

from app.db import repositories as repo
from app.db.engine import Database
from app.main import create_app
from app.schemas.readings import IngestOut, ReadingBatch
from app.services import alarms, auth, finetune, frames, ingest
from app.settings import Settings
from clients.loadtest.server import start_server
from models.control.mpc import MPCController
from models.safety.session import SessionSafety

T0 = datetime(2026, 12, 13, 9, 0, tzinfo=UTC)
WARMUP = 25  # past the 20-reading encoder window, so every timed reading is solved
app = typer.Typer(add_completion=False, help=__doc__)


class StageTimer:
    """Exclusive CPU time per stage, per thread (a stage's children are subtracted from it)."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)
        self._local = threading.local()
        self._lock = threading.Lock()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        stack: list[list[float]] = self._local.__dict__.setdefault("stack", [])
        frame = [time.thread_time(), 0.0]  # start, children's time
        stack.append(frame)
        try:
            yield
        finally:
            elapsed = time.thread_time() - frame[0]
            stack.pop()
            if stack:
                stack[-1][1] += elapsed
            with self._lock:
                self.totals[name] += elapsed - frame[1]
                self.counts[name] += 1

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        original: Callable[..., Any] = getattr(owner, attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.stage(name):
                return original(*args, **kwargs)

        setattr(owner, attr, timed)


def _instrument(timer: StageTimer) -> None:
    timer.wrap(ingest, "ingest", "ingest (rest: classify, bookkeeping)")
    timer.wrap(ingest, "open_runtime_checked", "auth + session lookup")
    timer.wrap(auth, "authenticate_cached", "auth + session lookup")
    timer.wrap(SessionSafety, "observe", "quality (safety monitor)")
    timer.wrap(MPCController, "_estimate", "encode + disturbance estimate")
    timer.wrap(MPCController, "_solve", "solve (sRBF-MPC, SLSQP)")
    timer.wrap(SessionSafety, "decide", "caps + supervisor")
    timer.wrap(ingest, "_recommendation_row", "recommendation record")
    timer.wrap(Database, "write_grouped", "commit (SQLite, one fsync)")  # the ingest's transaction
    timer.wrap(repo, "append_readings", "commit (SQLite, one fsync)")
    timer.wrap(frames, "recommendation", "push (frame + broker)")
    timer.wrap(alarms, "publish", "push (frame + broker)")
    timer.wrap(finetune, "maybe_schedule", "fine-tune schedule check")


def _readings(rng: np.random.Generator, start: int, count: int) -> list[dict[str, Any]]:
    return [
        {
            "seq": seq,
            "time": (T0 + timedelta(seconds=6 * seq)).isoformat().replace("+00:00", "Z"),
            "map_mmhg": round(float(65.0 + rng.normal(0.0, 1.0)), 2),
            "delivered_rate_ml_min": 20.0,
        }
        for seq in range(start, start + count)
    ]


def _session_body(k: int) -> dict[str, Any]:
    return {"patient_label": f"bench {k}", "weight_kg": 40.0, "safety": {"clock": "readings"}}


def _stage_table(sessions: int, readings: int) -> dict[str, Any]:
    timer = StageTimer()
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), compute_workers=1)
        from fastapi.testclient import TestClient

        service = create_app(settings)
        with TestClient(service) as client:
            headers = {"Authorization": f"Bearer {settings.admin_token_file.read_text().strip()}"}
            ids = [
                client.post("/v1/sessions", json=_session_body(k), headers=headers).json()["id"]
                for k in range(sessions)
            ]
            rng = np.random.default_rng(7)
            for sid in ids:
                batch = {"readings": _readings(rng, 0, WARMUP)}
                client.post(f"/v1/sessions/{sid}/readings", json=batch, headers=headers).raise_for_status()
            _instrument(timer)
            bodies: list[bytes] = []
            answers: list[bytes] = []
            statuses: dict[str, int] = defaultdict(int)
            for step in range(readings):
                for sid in ids:
                    body = json.dumps({"readings": _readings(rng, WARMUP + step, 1)}).encode()
                    r = client.post(
                        f"/v1/sessions/{sid}/readings",
                        content=body,
                        headers={**headers, "Content-Type": "application/json"},
                    )
                    r.raise_for_status()
                    statuses[r.json()["recommendation"]["solver"]["status"]] += 1
                    bodies.append(body)
                    answers.append(r.content)
    n = len(bodies)
    # Parse and serialise as FastAPI does them, on the same bodies and answers, in this thread.
    with timer.stage("parse (JSON + ReadingBatch)"):
        parsed = [ReadingBatch.model_validate(json.loads(b)) for b in bodies]
    outs = [IngestOut.model_validate_json(a) for a in answers]
    with timer.stage("serialise (IngestOut -> JSON)"):
        for out in outs:
            out.model_dump_json()
    assert len(parsed) == n
    per_reading = {name: round(1000.0 * total / n, 3) for name, total in sorted(timer.totals.items())}
    solve_keys = ("encode + disturbance estimate", "solve (sRBF-MPC, SLSQP)")
    around = sum(v for k, v in per_reading.items() if k not in solve_keys)
    return {
        "readings": n,
        "sessions": sessions,
        "solver_status": dict(statuses),
        "cpu_ms_per_reading": per_reading,
        "solve_and_encode_ms": round(sum(per_reading.get(k, 0.0) for k in solve_keys), 3),
        "around_the_solve_ms": round(around, 3),
        "target_around_the_solve_ms": 3.0,
    }


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` and its children (the workers of `serve --workers N`, N = cores)."""
    procs = [pid, *_children(pid)]
    total = 0
    for p in procs:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids = (task / "children").read_text().split()
        except OSError:
            continue
        for kid in map(int, kids):
            out += [kid, *_children(kid)]
    return out


def _whole_server(sessions: int, readings: int) -> dict[str, Any]:
    rng = np.random.default_rng(7)
    with start_server(env={"RDSS_COMPUTE_WORKERS": "1"}) as server:
        headers = {"Authorization": f"Bearer {server.token}"}
        with httpx.Client(base_url=server.url, headers=headers, timeout=60) as client:
            ids = [client.post("/v1/sessions", json=_session_body(k)).json()["id"] for k in range(sessions)]
            for sid in ids:
                client.post(
                    f"/v1/sessions/{sid}/readings", json={"readings": _readings(rng, 0, WARMUP)}
                ).raise_for_status()
            cpu0, wall0 = _proc_cpu_s(server.pid), time.perf_counter()
            for step in range(readings):
                for sid in ids:
                    client.post(
                        f"/v1/sessions/{sid}/readings",
                        json={"readings": _readings(rng, WARMUP + step, 1)},
                    ).raise_for_status()
            cpu1, wall1 = _proc_cpu_s(server.pid), time.perf_counter()
    n = sessions * readings
    return {
        "readings": n,
        "server_cpu_ms_per_reading": round(1000.0 * (cpu1 - cpu0) / n, 3),
        "wall_ms_per_reading": round(1000.0 * (wall1 - wall0) / n, 3),
    }


@app.command()
def main(
    sessions: int = typer.Option(20, min=1, help="Sessions streamed round-robin."),
    readings: int = typer.Option(40, min=1, help="Timed readings per session (after the warm-up)."),
    server: bool = typer.Option(True, help="Also measure a real server process's CPU per reading."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    import torch

    torch.set_num_threads(1)
    report: dict[str, Any] = {"stages": _stage_table(sessions, readings)}
    if server:
        report["server"] = _whole_server(sessions, readings)
        stages = report["stages"]
        report["server"]["framework_and_unattributed_ms"] = round(
            report["server"]["server_cpu_ms_per_reading"]
            - stages["around_the_solve_ms"]
            - stages["solve_and_encode_ms"],
            3,
        )
    if as_json:
        print(json.dumps(report, indent=2))
        return
    stages = report["stages"]
    print(f"{stages['readings']} readings, {sessions} sessions; CPU ms per reading:")
    for name, value in stages["cpu_ms_per_reading"].items():
        print(f"  {name:<50} {value:8.3f}")
    print(f"  around the solve: {stages['around_the_solve_ms']:.3f} ms (target <= 3 ms)")
    if server:
        s = report["server"]
        print(
            f"  whole server process: {s['server_cpu_ms_per_reading']:.3f} ms CPU per reading "
            f"(framework and unattributed {s['framework_and_unattributed_ms']:.3f} ms)"
        )


if __name__ == "__main__":
    app()
