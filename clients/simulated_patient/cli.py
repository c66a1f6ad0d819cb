"""``python -m clients.simulated_patient``: N simulated patients in closed loop against the service.

Without ``--url`` it starts its own service on a free loopback port (temporary data dir) and stops it
afterwards. Prints one line per patient (readings, recommendations, errors, infused volume, B60 and
RMSE % of the true MAP against the 80 mmHg target over the controlled phase) or ``--json``.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from clients.common.cli import fail, print_json
from clients.loadtest.server import ServerStartError, start_server
from clients.simulated_patient.driver import DT_MIN, DriveConfig, PatientRun, drive_patients
from clients.simulated_patient.patients import PATIENT_KINDS, make_patients, provenance
from models.metrics import b60_pct, rmse_pct, total_infusion_ml

MAX_PATIENTS = 200
TARGET_MMHG = 80.0

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
err = Console(stderr=True)


def patient_report(run: PatientRun, control_start_min: float) -> dict[str, Any]:
    """The run's own summary plus closed-loop figures over the steps at or after the controller start."""
    out = run.summary()
    out["patient"] = run.patient.describe()
    steps = [s for s in run.steps if s.time_min >= control_start_min - 1e-9]
    if steps:
        time_min = np.array([s.time_min for s in steps])
        map_true = np.array([s.map_true_mmhg for s in steps])
        out["controlled_min"] = round(float(time_min[-1] - time_min[0] + DT_MIN), 2)
        out["infused_ml"] = round(total_infusion_ml([s.enacted_rate_ml_min for s in steps]), 1)
        out["b60_pct"] = round(b60_pct(map_true, time_min, start_min=control_start_min), 2)
        out["rmse_pct_vs_target"] = round(rmse_pct(map_true, np.full_like(map_true, TARGET_MMHG)), 2)
    return out


@app.command()
def main(
    patients: Annotated[int, typer.Option(help=f"How many patients (1..{MAX_PATIENTS}).")] = 3,
    kind: Annotated[str, typer.Option(help=f"{' | '.join(PATIENT_KINDS)}")] = "mixed",
    scenarios: Annotated[
        str, typer.Option(help="Comma-separated scenarios 1-4, assigned round-robin.")
    ] = "1,2,3,4",
    duration_min: Annotated[float, typer.Option(help="Simulated minutes to run (the paper: 180).")] = 180.0,
    start_min: Annotated[float, typer.Option(help="Fast-forward this many minutes locally first.")] = 0.0,
    accelerate: Annotated[
        float, typer.Option(help="1 = a reading every 6 s; 0 = as fast as answers come.")
    ] = 0.0,
    transport: Annotated[str, typer.Option(help="http | ws")] = "http",
    controller: Annotated[str, typer.Option(help="srbf | sq | q")] = "srbf",
    fine_tune: Annotated[
        bool, typer.Option(help="Keep the service's fine-tune schedule on (scaled to the clock).")
    ] = False,
    seed: Annotated[int, typer.Option(help="Patient i uses SEED + i.")] = 0,
    clock: Annotated[
        str,
        typer.Option(
            help="server = wall-clock stamps; readings = simulated time on a readings-clock session "
            "(faster than real time with fresh recommendations and the paper's fine-tune schedule)."
        ),
    ] = "server",
    fine_tune_seed: Annotated[
        int | None, typer.Option(help="The sessions' fine_tune.seed (reproducible fine-tunes).")
    ] = None,
    url: Annotated[
        str | None, typer.Option(help="A running service (default: start one on loopback).")
    ] = None,
    token: Annotated[str | None, typer.Option(envvar="RDSS_TOKEN", help="Token for --url.")] = None,
    token_file: Annotated[Path | None, typer.Option(help="Read the token from this file.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Drive simulated hemorrhage patients through the service in closed loop and summarise each one."""
    if not 1 <= patients <= MAX_PATIENTS:
        fail(f"--patients must be in 1..{MAX_PATIENTS}, got {patients}")
    if accelerate < 0 or not math.isfinite(accelerate):
        fail(f"--accelerate must be >= 0 (0 = as fast as possible), got {accelerate}")
    if controller not in ("srbf", "sq", "q"):
        fail(f"--controller must be srbf, sq or q, got {controller!r}")
    if seed < 0:
        fail(f"--seed must be a non-negative integer, got {seed}")
    scenario_list = [s.strip() for s in scenarios.split(",") if s.strip()]
    try:
        config = DriveConfig(
            duration_min=duration_min,
            start_min=start_min,
            accelerate=accelerate or math.inf,
            transport=transport,
            controller=controller,
            mode="closed_loop",
            fine_tune=fine_tune,
            clock=clock,
            fine_tune_seed=fine_tune_seed,
        )
        sims = make_patients(patients, kind=kind, scenarios=scenario_list, seed=seed)
    except ValueError as exc:
        fail(str(exc))
    if token_file is not None:
        try:
            token = token_file.read_text().strip()
        except OSError as exc:
            fail(f"cannot read --token-file {str(token_file)!r}: {exc.strerror or exc}")

    def drive(base_url: str, bearer: str) -> list[PatientRun]:
        err.print(f"driving {len(sims)} patient(s) against {base_url} ...")
        return asyncio.run(drive_patients(sims, config, base_url=base_url, token=bearer, stagger=False))

    if url is not None:
        if not token:
            fail("--url needs --token or --token-file")
        runs = drive(url, token)
    else:
        try:
            with start_server() as server:
                runs = drive(server.url, server.token)
        except ServerStartError as exc:
            fail(str(exc))
    control_start = config.control_start_min if config.control_start_min is not None else 30.0
    reports = [patient_report(run, control_start) for run in runs]
    result = {"provenance": provenance(kind, seed), "config": _config_dict(config), "patients": reports}
    if as_json:
        print_json(result)
        return
    table = Table(title="simulated patients (closed loop through the service)", header_style="bold")
    for name in (
        "patient",
        "session",
        "readings",
        "recs",
        "errors",
        "infused ml",
        "B60 %",
        "RMSE % vs 80",
        "final MAP",
    ):
        table.add_column(name)
    for rep in reports:
        table.add_row(
            rep["label"], str(rep["session_id"]), str(rep["steps"]), str(rep["recommendations"]),
            str(sum(rep["errors"].values())), str(rep.get("infused_ml", "-")), str(rep.get("b60_pct", "-")),
            str(rep.get("rmse_pct_vs_target", "-")), str(rep["final_map_true_mmhg"]),
        )  # fmt: skip
    Console().print(table)
    prov = result["provenance"]
    err.print(f"patients: {prov}")


def _config_dict(config: DriveConfig) -> dict[str, Any]:
    return {
        "duration_min": config.duration_min,
        "start_min": config.start_min,
        "accelerate": None if math.isinf(config.accelerate) else config.accelerate,
        "transport": config.transport,
        "controller": config.controller,
        "fine_tune": config.fine_tune,
        "clock": config.clock,
        "fine_tune_seed": config.fine_tune_seed,
    }
