"""``python -m clients.loadtest``: N simulated patients against one service, bounded, on loopback only.

By default the load test starts its own service (``python -m app serve`` on a free loopback port with
a temporary data dir) and stops it afterwards; ``--url`` points it at a running one instead (loopback
only). Every patient first opens a session and, with ``--start-min`` (default 30, the controller
start), has its encoder window filled in one batch, so the timed phase measures steady-state
recommending, not warm-up. Then each patient sends one reading per interval (6 s, or 6/``--accelerate``
s) and waits for its recommendation, for ``--duration`` seconds. The run is bounded in patients
(<= 2000) and time (``--duration`` <= 3600 s, plus a hard stop 60 s later) and stops by itself.
"""

from __future__ import annotations

import asyncio
import math
import os
import platform
import re
import sys
import time
from collections.abc import Coroutine
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

import httpx
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from clients.common.cli import fail, print_json
from clients.loadtest.generator import DEFAULT_RAMP_S, GeneratorResult, LoadGenerator, ramp_interval_count
from clients.loadtest.loopback import NotLoopbackError, require_loopback_url
from clients.loadtest.monitor import ResourceMonitor
from clients.loadtest.server import (
    ServerStartError,
    TokenCreateError,
    find_listening_pid,
    log_tail,
    start_servers,
)
from clients.loadtest.stats import LatencyRecorder, latency_by_window, summarize_latencies
from clients.simulated_patient.driver import ENCODER_WINDOW, DriveConfig
from clients.simulated_patient.patients import PATIENT_KINDS, make_patients, provenance

MAX_PATIENTS = 2000
MAX_DURATION_S = 3600.0
HARD_STOP_GRACE_S = 60.0
MAX_INSTANCES = 4
MAX_PRIME_READINGS = 600  # the service's default batch limit (RDSS_MAX_BATCH_READINGS)
TARGET_P99_MS = 250.0
GENERATOR_CPU_TARGET = 0.25  # the generator's own CPU at 1000 patients: at most a quarter of a core
GENERATOR_CPU_TARGET_PATIENTS = 1000

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
err = Console(stderr=True)


class Transport(StrEnum):
    http = "http"
    ws = "ws"


@app.command()
def main(
    patients: Annotated[int, typer.Option(help=f"Concurrent simulated patients (1..{MAX_PATIENTS}).")] = 100,
    duration: Annotated[float, typer.Option(help=f"Seconds of timed load (1..{MAX_DURATION_S:.0f}).")] = 60.0,
    transport: Annotated[
        Transport, typer.Option(help="http: POST readings; ws: the session WebSocket.")
    ] = Transport.http,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    url: Annotated[
        str | None,
        typer.Option(
            help=(
                "A running service on loopback (default: start one); several instances of one service "
                "(one database) comma-separated: the patients are split over them round-robin."
            )
        ),
    ] = None,
    token: Annotated[
        str | None, typer.Option(envvar="RDSS_TOKEN", help="Admin or clinician token for --url.")
    ] = None,
    token_file: Annotated[Path | None, typer.Option(help="Read the token from this file.")] = None,
    server_pid: Annotated[
        int | None, typer.Option(help="Pid of the --url service (default: found by its port).")
    ] = None,
    accelerate: Annotated[
        float, typer.Option(help="Readings every 6/ACCELERATE s (1 = the real cadence).")
    ] = 1.0,
    patient_kind: Annotated[
        str, typer.Option(help=f"{' | '.join(PATIENT_KINDS)} (cohort is cheapest for the client).")
    ] = "cohort",
    scenarios: Annotated[
        str, typer.Option(help="Comma-separated hemorrhage scenarios, assigned round-robin.")
    ] = "1,2,3,4",
    start_min: Annotated[
        float, typer.Option(help="Simulated minute at which the timed phase starts.")
    ] = 30.0,
    controller: Annotated[str, typer.Option(help="srbf | sq | q")] = "srbf",
    seed: Annotated[int, typer.Option(help="Patient seed (patient i uses SEED + i).")] = 0,
    record_infusions: Annotated[
        bool, typer.Option(help="Also POST each enacted rate change (more requests).")
    ] = False,
    max_connections: Annotated[int, typer.Option(help="HTTP connection pool size of the client.")] = 100,
    connection_affinity: Annotated[
        bool,
        typer.Option(
            help="Patient i always uses HTTP connection i mod --max-connections (a bedside keeps its "
            "connection, and so its server worker); off: one shared pool, any free connection."
        ),
    ] = True,
    compute_workers: Annotated[
        int | None, typer.Option(help="RDSS_COMPUTE_WORKERS of the started service.")
    ] = None,
    ramp: Annotated[
        float,
        typer.Option(
            help="Seconds over which the patients join (each primes its encoder window in its own reading "
            "interval; a spawn rate). 0: all prime in the first interval."
        ),
    ] = DEFAULT_RAMP_S,
    prime_readings: Annotated[
        int,
        typer.Option(
            help="Readings of the fast-forward each patient primes with (20: the encoder window; 170: the "
            "controller's whole history, so the disturbance estimate fits its full 15 min from the start)."
        ),
    ] = ENCODER_WINDOW,
    database_url: Annotated[
        str | None,
        typer.Option(
            help="RDSS_DATABASE_URL of the started service (default: SQLite in its temp dir); an empty "
            "PostgreSQL database for --instances > 1 (the run leaves its sessions open)."
        ),
    ] = None,
    instances: Annotated[
        int,
        typer.Option(
            help="Service instances to start on --database-url (each RDSS_WORKERS=1, WebSocket fan-out "
            "over PostgreSQL); the patients are split over them round-robin."
        ),
    ] = 1,
) -> None:
    """Run a bounded load and report throughput, end-to-end latency, errors and the server's CPU and memory."""
    if not 1 <= patients <= MAX_PATIENTS:
        fail(f"--patients must be in 1..{MAX_PATIENTS}, got {patients}")
    if not 1.0 <= duration <= MAX_DURATION_S:
        fail(f"--duration must be in 1..{MAX_DURATION_S:.0f} s, got {duration}")
    if not (accelerate > 0 and math.isfinite(accelerate)):
        fail(f"--accelerate must be a positive number, got {accelerate}")
    if patient_kind not in PATIENT_KINDS:
        fail(f"--patient-kind must be one of {', '.join(PATIENT_KINDS)}, got {patient_kind!r}")
    if controller not in ("srbf", "sq", "q"):
        fail(f"--controller must be srbf, sq or q, got {controller!r}")
    if seed < 0:
        fail(f"--seed must be a non-negative integer, got {seed}")
    if not (math.isfinite(ramp) and 0.0 <= ramp <= duration):
        fail(f"--ramp must be in 0..--duration ({duration:g}) s, got {ramp}")
    if not 1 <= prime_readings <= MAX_PRIME_READINGS:
        fail(f"--prime-readings must be in 1..{MAX_PRIME_READINGS}, got {prime_readings}")
    if not 1 <= instances <= MAX_INSTANCES:
        fail(f"--instances must be in 1..{MAX_INSTANCES}, got {instances}")
    if instances > 1 and (database_url is None or not database_url.startswith("postgres")):
        fail("--instances > 1 needs --database-url postgresql://... (instances share one database)")
    if url is not None and (database_url is not None or instances > 1):
        fail("--database-url and --instances start services; --url names a running one")
    if not 1 <= max_connections <= 1000:
        fail(f"--max-connections must be in 1..1000, got {max_connections}")
    if token_file is not None:
        try:
            token = token_file.read_text().strip()
        except OSError as exc:
            fail(f"cannot read --token-file {str(token_file)!r}: {exc.strerror or exc}")

    urls: list[str] = []
    if url is not None:
        try:
            urls = [require_loopback_url(u.strip()) for u in url.split(",") if u.strip()]
        except NotLoopbackError as exc:
            fail(str(exc))
        if not urls:
            fail("--url names no service")
        if server_pid is not None and len(urls) > 1:
            fail("--server-pid names one process; with several --url instances their pids are found by port")
        if not token:
            fail("--url needs --token or --token-file (an admin or clinician token)")
    scenario_list = [s.strip() for s in scenarios.split(",") if s.strip()]
    try:
        readings_per_patient = math.ceil(duration * accelerate / 6.0) + 1
        config = DriveConfig(
            # Long enough for the wall-clock duration, which is what stops the run.
            duration_min=start_min + readings_per_patient * 0.1,
            start_min=start_min,
            accelerate=accelerate,
            transport=transport.value,
            controller=controller,
            mode="closed_loop",
            record_infusions=record_infusions,
        )
        sims = make_patients(patients, kind=patient_kind, scenarios=scenario_list, seed=seed)
    except ValueError as exc:
        fail(str(exc))
    if urls:
        assert token is not None
        found = [server_pid] if server_pid else [find_listening_pid(urlsplit(u).port or 80) for u in urls]
        pids = [pid for pid in found if pid is not None]
        result = _run(
            sims,
            config,
            urls,
            token,
            pids,
            duration,
            started_server=False,
            max_connections=max_connections,
            connection_affinity=connection_affinity,
            ramp_s=ramp,
            prime_readings=prime_readings,
        )
    else:
        # A capacity test, not an admission test: the service it starts admits all the run's sessions
        # on its one token (the defaults cap a token at 1000 open sessions and 1000 creates a minute).
        env = {
            "RDSS_MAX_OPEN_SESSIONS_PER_TOKEN": str(max(1000, patients)),
            "RDSS_SESSIONS_PER_TOKEN_PER_MIN": str(float(max(1000, patients))),
        }
        if compute_workers:
            env["RDSS_COMPUTE_WORKERS"] = str(compute_workers)
        if database_url is not None:
            env["RDSS_DATABASE_URL"] = database_url
        err.print(f"starting {instances} service instance(s) on free loopback ports ...")
        try:
            with start_servers(instances, env) as servers:
                err.print("service " + ", ".join(f"pid {s.pid} at {s.url}" for s in servers))
                result = _run(
                    sims,
                    config,
                    [s.url for s in servers],
                    servers[0].token,
                    [s.pid for s in servers],
                    duration,
                    started_server=True,
                    max_connections=max_connections,
                    connection_affinity=connection_affinity,
                    ramp_s=ramp,
                    prime_readings=prime_readings,
                )
                if _has_server_errors(result["errors_by_kind"]):
                    # The service's own account of its 5xx answers, before its temp dirs are deleted.
                    result["server_log_tail"] = [
                        line for s in servers for line in log_tail(s.log_path, 40).splitlines()
                    ]
        except (ServerStartError, TokenCreateError) as exc:
            fail(str(exc))
    result["patients_provenance"] = provenance(patient_kind, seed)
    result["scenarios"] = scenario_list
    if as_json:
        print_json(result)
    else:
        _print_table(result)


def _run(
    sims: list[Any],
    config: DriveConfig,
    urls: list[str],
    token: str,
    server_pids: list[int],
    duration_s: float,
    *,
    started_server: bool,
    max_connections: int,
    connection_affinity: bool = True,
    ramp_s: float = 0.0,
    prime_readings: int = ENCODER_WINDOW,
) -> dict[str, Any]:
    recorder = LatencyRecorder()
    ramp_intervals = ramp_interval_count(ramp_s, config.interval_s)
    monitor = ResourceMonitor(server_pids)
    timing: dict[str, float] = {}
    # One generator per instance, on one event loop and one recorder: patient i goes to urls[i % n].
    generators = [
        LoadGenerator(
            sims[k :: len(urls)],
            config,
            base_url=u,
            token=token,
            recorder=recorder,
            max_connections=max(1, max_connections // len(urls)),
            connection_affinity=connection_affinity,
            ramp_intervals=ramp_intervals,
            prime_readings=prime_readings,
        )
        for k, u in enumerate(urls)
        if sims[k :: len(urls)]
    ]
    url = ",".join(urls)

    async def body() -> GeneratorResult:
        progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[stats]}"),
            console=err,
            transient=True,
            auto_refresh=False,  # redrawn by the ticker below, once a second: the generator stays cheap
        )

        def on_live() -> None:
            if "live_start" not in timing:  # the first generator to go live starts the clock
                timing["live_start"] = time.monotonic()
                monitor.start()

        async def ticker(task_id: Any) -> None:
            while True:
                await asyncio.sleep(1.0)
                if "live_start" not in timing:
                    progress.update(task_id, stats=f"opening sessions: {recorder.n_errors} errors")
                    progress.refresh()
                    continue
                elapsed = time.monotonic() - timing["live_start"]
                recent = summarize_latencies(recorder.latencies_ms[-2000:])
                progress.update(
                    task_id,
                    completed=min(elapsed, duration_s),
                    description="load",
                    stats=(
                        f"{recorder.n_ok} answered · {recorder.n_errors} errors · "
                        f"{recorder.n_ok / max(elapsed, 1e-9):.1f}/s · recent p99 {recent.p99_ms:.0f} ms"
                    ),
                )
                progress.refresh()

        with progress:
            task_id = progress.add_task("setup", total=duration_s, stats="")
            tick = asyncio.create_task(ticker(task_id))
            try:
                parts = asyncio.gather(*(g.run(duration_s, on_live=on_live) for g in generators))
                return GeneratorResult.combined(
                    await asyncio.wait_for(
                        parts,
                        # Setup (opening sessions) is bounded too: a generous second per patient.
                        timeout=duration_s + HARD_STOP_GRACE_S + 1.0 * len(sims),
                    )
                )
            finally:
                tick.cancel()

    model_version = _served_model_version(urls[0])
    started = time.monotonic()
    started_utc = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    try:
        outcome = _event_loop_run(body())
    finally:
        monitor.stop()
    ended = time.monotonic()
    live_s = ended - timing.get("live_start", started)
    latency = summarize_latencies(recorder.latencies_ms)
    setup_s = timing.get("live_start", ended) - started
    missed = outcome.missed_readings
    resources = monitor.report()
    resources["generator"] = outcome.as_dict()
    resources["generator_cpu_share_of_a_core"] = round(outcome.cpu_share, 4)
    met = latency.n > 0 and latency.p99_ms <= TARGET_P99_MS and recorder.n_errors == 0 and missed == 0
    return {
        "started_utc": started_utc,
        "url": url,
        "service_started_by_loadtest": started_server,
        "service_instances": len(urls),
        "patients": len(sims),
        "transport": config.transport,
        "http_connections": {"max": max_connections, "affinity": connection_affinity},
        "ramp": {"s": ramp_s, "intervals": ramp_intervals},
        "prime_readings": prime_readings,
        "controller": config.controller,
        "service_model_version": model_version,
        "accelerate": config.accelerate,
        "interval_s": config.interval_s,
        "offered_readings_per_s": round(len(sims) / config.interval_s, 2) if config.interval_s else None,
        "start_min": config.start_min,
        "duration_s": round(live_s, 2),
        "setup_s": round(setup_s, 2),
        "readings_answered": recorder.n_ok,
        "recommendations": recorder.recommendations,
        "warming_up_answers": recorder.warming_up,
        "throughput_readings_per_s": round(recorder.n_ok / live_s, 2) if live_s > 0 else 0.0,
        "latency_ms": latency.as_dict(),
        "latency_by_30s": latency_by_window(
            recorder.answered_at, recorder.latencies_ms, timing.get("live_start", started), 30.0
        ),
        "errors": recorder.n_errors,
        "errors_by_kind": dict(sorted(recorder.errors.items())),
        "missed_readings": missed,
        "stream_reconnects": outcome.stream_reconnects,
        "resources": resources,
        "target": {"p99_ms": TARGET_P99_MS, "errors": 0, "met": met},
        "generator_target": {
            "cpu_share_of_a_core_max": GENERATOR_CPU_TARGET,
            "at_patients": GENERATOR_CPU_TARGET_PATIENTS,
            "measured": round(outcome.cpu_share, 4),
        },
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }


def _event_loop_run(coro: Coroutine[Any, Any, GeneratorResult]) -> GeneratorResult:
    """One event loop for the whole run: uvloop when installed (it comes with uvicorn[standard])."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - the loadtest extra installs it on Linux and macOS
        return asyncio.run(coro)
    return uvloop.run(coro)


def _served_model_version(url: str) -> str | None:
    """The model version the service reports on ``/readyz`` (every figure says what produced it)."""
    try:
        answer = httpx.get(f"{url}/readyz", timeout=10.0)
        return str(answer.json().get("model_version")) if answer.status_code == 200 else None
    except (httpx.HTTPError, ValueError):
        return None


def _has_server_errors(errors_by_kind: dict[str, int]) -> bool:
    """True if any error kind is a 5xx answer (kinds look like ``500:internal_error``, ``prime:503:...``)."""
    return any(re.search(r"(^|:)5\d\d:", kind) for kind in errors_by_kind)


def _print_table(result: dict[str, Any]) -> None:
    lat = result["latency_ms"]
    res = result["resources"]
    server = res.get("server") or {}
    table = Table(
        title=f"load test: {result['patients']} patients over {result['transport']}", show_header=False
    )
    table.add_column("what", style="bold")
    table.add_column("value")
    rows = [
        ("timed phase", f"{result['duration_s']} s (setup {result['setup_s']} s)"),
        (
            "offered load",
            f"{result['offered_readings_per_s']} readings/s (one per {result['interval_s']:g} s each)",
        ),
        ("throughput", f"{result['throughput_readings_per_s']} readings/s"),
        ("answered / recommendations", f"{result['readings_answered']} / {result['recommendations']}"),
        (
            "latency p50 / p95 / p99 / max",
            f"{lat['p50_ms']} / {lat['p95_ms']} / {lat['p99_ms']} / {lat['max_ms']} ms",
        ),
        ("errors", f"{result['errors']} {result['errors_by_kind'] or ''}"),
        ("missed readings (answer > 1 interval late)", str(result["missed_readings"])),
        (
            "server CPU mean / max",
            f"{server.get('cpu_pct_mean', '-')} / {server.get('cpu_pct_max', '-')} % of a core",
        ),
        ("server RSS mean / max", f"{server.get('rss_mb_mean', '-')} / {server.get('rss_mb_max', '-')} MB"),
        (
            "load generator CPU (process time / wall)",
            f"{100 * res['generator_cpu_share_of_a_core']:.1f} % of a core "
            f"(sampled mean {res['client_cpu_pct_mean']} %)",
        ),
        ("other processes CPU mean", f"{res['other_processes_cpu_pct_mean']} % of a core"),
        ("target p99 <= 250 ms, 0 errors", "met" if result["target"]["met"] else "NOT met"),
    ]
    for what, value in rows:
        table.add_row(what, value)
    Console().print(table)


def run() -> None:
    if sys.platform == "win32":  # pragma: no cover - getloadavg and signals assume POSIX
        sys.exit("error: the load test runs on Linux or macOS")
    # Ctrl-C: typer prints "Aborted!" (exit 1); the service it started stops on the way out.
    app()
