"""Solve-time benchmark of the three controllers and of the finite-difference sRBF-MPC baseline.

    python benchmarks/solver.py --json [--steps 300] [--baseline-steps 40] [--subject held_out:0]
                                [--horizon-min 2]

Windows are consecutive receding-horizon steps (0.1 min apart) from a cohort subject's record
(``models.physiology.cohort``, the shipped generator version and seed) starting at ``--start-min``; each controller
keeps its warm start from step to step as it would at the bedside.  Each window holds as many readings as the
tracking controllers' ``history_length`` (the encoder's window plus the disturbance estimate's fit: 170 with
the shipped model), the history a bedside solve reads.  The three controllers run in the
default ``tracking`` cost mode (disturbance estimate and steady-state target included in the time);
sRBF-MPC also runs in ``paper`` mode, the problem the finite-difference baseline solves, for the
speed-up ratio.  The process is pinned to one core
and torch runs one thread.  Wall time (``solve_ms``) and the thread's CPU time are both reported: on a
shared machine the wall figure includes time spent waiting for the core.  Nothing passes or fails on a
time; the script measures and prints.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import typer

from models.cli.common import fail, print_json
from models.control import ControllerConfig, ControlResult, make_controller
from models.control.baseline import FiniteDifferenceSRBF
from models.control.mpc import MPCController
from models.control.network import NumpyUVAESSM
from models.control.uncertainty import monte_carlo_moments, unscented_moments
from models.physiology.cohort import DEFAULT_SEED, GENERATOR_VERSION, SubjectRecord, make_sheep_cohort
from models.ssm.checkpoints import CheckpointError, load_uvae_ssm
from models.ssm.uvae_ssm import UVAESSM

WINDOW = 20
app = typer.Typer(add_completion=False, help=__doc__)


def _percentiles(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values)
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p95": round(float(np.percentile(arr, 95)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "mean": round(float(arr.mean()), 3),
        "max": round(float(arr.max()), 3),
    }


def _history_length(model: UVAESSM, config: ControllerConfig) -> int:
    """Readings per window: as many as the tracking controllers read at the bedside (encoder + fit)."""
    return MPCController("srbf", model, replace(config, cost_mode="tracking")).history_length


def _windows(
    record: SubjectRecord, start_min: float, n: int, history: int
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    first = round(start_min / 0.1)
    last = first + n
    if first < history or last > record.map_mmhg.shape[0]:
        fail(
            f"--start-min/--steps leave the record (needs {history} <= step and end <= {record.map_mmhg.shape[0]})"
        )
    return [
        (
            record.map_mmhg[k - history + 1 : k + 1],
            record.infusion_ml_min[k - history : k],
            float(record.infusion_ml_min[k - 1]),
        )
        for k in range(first, last)
    ]


def _run(
    solver: Any, windows: list[tuple[np.ndarray, np.ndarray, float]]
) -> tuple[list[ControlResult], list[float]]:
    results, cpu_ms = [], []
    for y, u, prev in windows:
        t0 = time.thread_time()
        results.append(solver.solve(y, u, prev))
        cpu_ms.append((time.thread_time() - t0) * 1e3)
    return results, cpu_ms


def _summary(results: list[ControlResult], cpu_ms: list[float]) -> dict[str, Any]:
    statuses: dict[str, int] = {}
    for r in results:
        statuses[r.solver_status] = statuses.get(r.solver_status, 0) + 1
    return {
        "n": len(results),
        "solve_ms": _percentiles([r.solve_ms for r in results]),
        "cpu_ms": _percentiles(cpu_ms),
        "iterations_mean": round(float(np.mean([r.iterations for r in results])), 2),
        "status": statuses,
        "constraint_satisfied_pct": round(
            100.0 * float(np.mean([r.constraint_satisfied for r in results])), 1
        ),
        "mean_rate_ml_min": round(float(np.mean([r.rate_ml_min for r in results])), 2),
    }


def _propagation_check(
    model: NumpyUVAESSM, windows: list[tuple[np.ndarray, np.ndarray, float]], plans: list[np.ndarray]
) -> dict[str, Any]:
    """Sigma points vs Monte Carlo (T = 50, five seeds, and a 4000-draw reference) along the chosen plans."""
    rel_t50, rel_ref, mean_err, spread_share, sigmas = [], [], [], [], []
    for (y, u, _), plan in zip(windows, plans, strict=True):
        mu_x, std_x = model.encode(y, u)
        ut = unscented_moments(model, mu_x, std_x, plan, with_jacobian=False)
        sigmas.append(ut.sigma_mmhg)
        # how much of the variance the encoder posterior's spread contributes (the rest: decoder sigma)
        decoder_sigma = model.rollout(mu_x, plan, with_jacobian=False).sigma_mmhg[0]
        spread_share.append(np.clip(1.0 - decoder_sigma**2 / ut.sigma_mmhg**2, 0.0, 1.0))
        ref_mean, ref_sigma = monte_carlo_moments(model, mu_x, std_x, plan, n_draws=4000, seed=12345)
        rel_ref.append(np.abs(ut.sigma_mmhg - ref_sigma) / ref_sigma)
        mean_err.append(np.abs(ut.mean_mmhg - ref_mean))
        for seed in range(5):
            _, mc_sigma = monte_carlo_moments(model, mu_x, std_x, plan, n_draws=50, seed=seed)
            rel_t50.append(np.abs(ut.sigma_mmhg - mc_sigma) / mc_sigma)

    def stats(parts: list[np.ndarray], upper: str = "max") -> dict[str, float]:
        values = np.concatenate(parts)
        top = np.percentile(values, 95) if upper == "p95" else values.max()
        return {"median": round(float(np.median(values)), 4), upper: round(float(top), 4)}

    return {
        "windows": len(windows),
        "sigma_rel_err_vs_mc50": stats(rel_t50, "p95"),
        "sigma_rel_err_vs_mc4000": stats(rel_ref),
        "mean_abs_err_vs_mc4000_mmhg": stats(mean_err),
        "encoder_spread_share_of_variance": stats(spread_share),
        "sigma_mmhg": {"min": round(float(np.concatenate(sigmas).min()), 3), **stats(sigmas)},
    }


@app.command()
def main(
    json_output: bool = typer.Option(False, "--json", help="print the figures as JSON"),
    steps: int = typer.Option(300, help="consecutive steps per controller"),
    baseline_steps: int = typer.Option(40, help="consecutive steps for the slow finite-difference baseline"),
    subject: str = typer.Option(
        "held_out:0", help="cohort subject as split:index, e.g. held_out:0 or train:3"
    ),
    start_min: float = typer.Option(
        30.0, help="time of the first window (controller activation in the paper)"
    ),
    checkpoint: Path | None = typer.Option(None, help="UVAE-SSM checkpoint (default: the shipped one)"),
    pin: bool = typer.Option(True, help="pin the process to one CPU core"),
    horizon_min: float = typer.Option(2.0, help="prediction horizon in minutes (RBF count scaled: 5 per minute)"),
) -> None:
    if steps < 10 or baseline_steps < 1:
        fail("--steps must be >= 10 and --baseline-steps >= 1")
    split, _, index = subject.partition(":")
    torch.set_num_threads(1)
    if pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    try:
        model, card = load_uvae_ssm(checkpoint)
    except (CheckpointError, OSError) as exc:
        fail(f"cannot load the UVAE-SSM checkpoint: {exc}")
    cohort = make_sheep_cohort(DEFAULT_SEED)
    try:
        record = cohort.in_split(split)[int(index or 0)]
    except (KeyError, ValueError, IndexError):
        fail(f"--subject {subject!r}: use split:index with split in {sorted(cohort.split)}")

    out: dict[str, Any] = {
        "cohort": {
            "generator": GENERATOR_VERSION,
            "seed": DEFAULT_SEED,
            "subject": record.subject_id,
            "start_min": start_min,
        },
        "model": {"version": card.version, "notes": getattr(card, "notes", "")},
        "machine": {"cpu_count": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2)},
        "controllers": {},
    }
    horizon = round(horizon_min / 0.1)
    if not 10 <= horizon <= 100:
        fail("--horizon-min must be between 1 and 10")
    n_basis = max(2, round(horizon_min * 5))
    out["horizon"] = {"minutes": horizon_min, "steps": horizon, "n_basis_srbf": n_basis}
    history = _history_length(model, ControllerConfig(horizon=horizon, n_basis=n_basis))
    windows = _windows(record, start_min, steps, history)
    plans: list[np.ndarray] = []
    fast_first: list[float] = []
    for kind, mode in (("srbf", "tracking"), ("sq", "tracking"), ("q", "tracking"), ("srbf", "paper")):
        config = ControllerConfig(horizon=horizon, n_basis=n_basis, cost_mode=mode)
        controller = make_controller(kind, model, config)
        controller.solve(*windows[0])  # compile and warm caches outside the measurement
        controller.reset()
        results, cpu = _run(controller, windows)
        out["controllers"][f"{controller.name} ({mode})"] = _summary(results, cpu)
        if kind == "srbf" and mode == "paper":
            plans = [r.planned_ml_min for r in results]
            fast_first = [r.rate_ml_min for r in results[:baseline_steps]]
    baseline = FiniteDifferenceSRBF(model, ControllerConfig(horizon=horizon, n_basis=n_basis, cost_mode="paper"))
    baseline.solve(*windows[0])
    baseline.reset()
    base_results, base_cpu = _run(baseline, windows[:baseline_steps])
    out["baseline"] = _summary(base_results, base_cpu)
    fast = out["controllers"]["sRBF-MPC (paper)"]
    out["speedup_srbf_vs_baseline"] = {
        "p50_wall": round(out["baseline"]["solve_ms"]["p50"] / fast["solve_ms"]["p50"], 1),
        "p50_cpu": round(out["baseline"]["cpu_ms"]["p50"] / fast["cpu_ms"]["p50"], 1),
        "mean_wall": round(out["baseline"]["solve_ms"]["mean"] / fast["solve_ms"]["mean"], 1),
    }
    out["agreement_srbf_vs_baseline_ml_min"] = {
        "max_abs_rate_diff": round(
            float(np.max(np.abs(np.array(fast_first) - [r.rate_ml_min for r in base_results]))), 3
        )
    }
    short = [(y[-WINDOW:], u[-WINDOW:], prev) for y, u, prev in windows[::30]]
    out["uncertainty_propagation"] = _propagation_check(NumpyUVAESSM(model), short, plans[::30])
    out["machine"]["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    if json_output:
        print_json(out)
        return
    for name, summary in [*out["controllers"].items(), ("FD baseline", out["baseline"])]:
        s = summary["solve_ms"]
        typer.echo(
            f"{name:>12}: p50 {s['p50']:.2f} ms  p95 {s['p95']:.2f}  p99 {s['p99']:.2f}  (cpu p50 {summary['cpu_ms']['p50']:.2f})  iters {summary['iterations_mean']}"
        )
    typer.echo(
        f"speed-up sRBF-MPC vs baseline (p50): {out['speedup_srbf_vs_baseline']['p50_wall']}x wall, {out['speedup_srbf_vs_baseline']['p50_cpu']}x cpu"
    )


if __name__ == "__main__":
    app()
