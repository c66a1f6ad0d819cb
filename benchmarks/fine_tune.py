"""Fine-tuning within budget: the cost of one fine-tune job and what it does to the recommendation latency.

    python benchmarks/fine_tune.py --json [--repeats 5] [--solves 100] [--rounds 4] [--subject held_out:0]
                                          [--job-process] [--job-nice N] [--skip-job-cpu]

1. **Job CPU.** The service's fine-tune (``app/services/finetune.py`` calls
   ``models.ssm.fine_tune.fine_tune_transition`` in its job thread with a private copy of the session's
   model, the session's last 30 min of readings, 12 epochs, the shipped model as reference) on 30 min
   (300 readings) of a cohort subject's record, with the shipped weights. The CPU time of the calling
   thread (torch runs the threads the service sets, one by default) over ``--repeats`` runs; a 0-epoch
   run in the same process (data windows, gate checks, no training) splits it into fixed cost and cost
   per epoch. Target: <= 1 s CPU.
2. **Recommendation p99 with a job running.** The sRBF-MPC solve as the service makes it
   (``make_controller("srbf", model, ControllerConfig(...))`` with the session defaults, consecutive
   receding-horizon windows of the same record, warm start kept) in one thread, back to back, while
   another thread runs fine-tune jobs one after another, as the job worker would; against the same
   solves with no job, in alternating rounds in the same process (the machine's load drifts). The
   figure is the ratio of wall-clock p99 solve times with / without. Target: <= 1.20.

Nothing passes or fails on a time; the script measures and prints, targets beside the figures.
"""

from __future__ import annotations

import copy
import multiprocessing
import os
import statistics
import threading
import time
from typing import Any

import numpy as np
import torch
import typer

from models.cli.common import fail, print_json
from models.control import ControllerConfig, make_controller
from models.physiology.cohort import DEFAULT_SEED, GENERATOR_VERSION, SubjectRecord, make_sheep_cohort
from models.ssm.checkpoints import CheckpointError, load_uvae_ssm
from models.ssm.fine_tune import fine_tune_transition
from models.ssm.uvae_ssm import UVAESSM

JOB_READINGS = 300  # 30 min at one reading per 6 s (the service's default fine_tune.window_min)
EPOCHS = 12  # the service's default fine_tune.epochs (the paper's)
JOB_SEED = 1234
TARGET_JOB_CPU_S = 1.0
TARGET_P99_RATIO = 1.20
HISTORY = (
    50  # solve window: encoder window + the disturbance estimate's fit stretch (as benchmarks/solver.py)
)
MIN_EXCITATION_ML_MIN = 10.0  # the fine-tune gate's default: a flatter window is refused before training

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


def job_window(record: SubjectRecord, from_min: float) -> tuple[int, np.ndarray, np.ndarray]:
    """The first 30-min stretch from ``from_min`` whose trained part moves the infusion by >= 10 ml/min
    (else the gate refuses before training and the job costs nothing): (first index, MAP, infusion)."""
    n = record.map_mmhg.shape[0]
    trained = JOB_READINGS - round(0.2 * JOB_READINGS)
    for first in range(round(from_min / 0.1), n - JOB_READINGS + 1, 10):
        u = record.infusion_ml_min[first : first + JOB_READINGS]
        if float(np.ptp(u[:trained])) >= MIN_EXCITATION_ML_MIN:
            return first, record.map_mmhg[first : first + JOB_READINGS], u
    fail(f"{record.subject_id}: no 30-min stretch with >= {MIN_EXCITATION_ML_MIN} ml/min of infusion range")


def run_job(
    model: UVAESSM, y: np.ndarray, u: np.ndarray, epochs: int, stop: threading.Event | None = None
) -> Any:
    """One job as ``app.services.finetune._run`` makes it (the private copy is taken before, untimed)."""
    base = copy.deepcopy(model).eval()
    return fine_tune_transition(
        base, y, u, epochs=epochs, seed=JOB_SEED, should_stop=stop.is_set if stop else None,
        artefact_mask=None, reference=model, disturbance_ml_min=None,
    )  # fmt: skip


def _timed_job(model: UVAESSM, y: np.ndarray, u: np.ndarray, epochs: int) -> tuple[float, float, Any]:
    wall0, cpu0 = time.perf_counter(), time.thread_time()
    result = run_job(model, y, u, epochs)
    return time.thread_time() - cpu0, time.perf_counter() - wall0, result


def _same_weights(a: UVAESSM, b: UVAESSM) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def measure_job(model: UVAESSM, y: np.ndarray, u: np.ndarray, repeats: int) -> dict[str, Any]:
    runs = [_timed_job(model, y, u, EPOCHS) for _ in range(repeats)]
    fixed = [_timed_job(model, y, u, 0)[0] for _ in range(repeats)]
    cpu = [c for c, _, _ in runs]
    result = runs[0][2]
    median_cpu, median_fixed = statistics.median(cpu), statistics.median(fixed)
    return {
        "epochs": EPOCHS,
        "readings": int(y.size),
        "torch_threads": torch.get_num_threads(),
        "cpu_s": {"median": round(median_cpu, 4), "min": round(min(cpu), 4), "max": round(max(cpu), 4)},
        "wall_s_median": round(statistics.median(w for _, w, _ in runs), 4),
        "fixed_cpu_s_median (0 epochs: windows, gate, no training)": round(median_fixed, 4),
        "cpu_s_per_epoch": round((median_cpu - median_fixed) / EPOCHS, 4),
        "accepted": bool(result.accepted),
        "epochs_run": int(result.epochs_run),
        "reason": str(result.reason),
        "identical_results": all(_same_weights(r.model, result.model) for _, _, r in runs),
        "target_cpu_s_max": TARGET_JOB_CPU_S,
        "within_target": bool(median_cpu <= TARGET_JOB_CPU_S),
    }


def _solve_windows(record: SubjectRecord, first: int, n: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    first = max(first, HISTORY)
    if first + n > record.map_mmhg.shape[0]:
        fail(f"--solves {n}: the record is too short")
    return [
        (record.map_mmhg[k - HISTORY + 1 : k + 1], record.infusion_ml_min[k - HISTORY : k],
         float(record.infusion_ml_min[k - 1]))
        for k in range(first, first + n)
    ]  # fmt: skip


def _solve_block(
    controller: Any, windows: list[tuple[np.ndarray, np.ndarray, float]]
) -> tuple[list[float], list[float]]:
    controller.reset()
    wall, cpu = [], []
    for y, u, prev in windows:
        t0, c0 = time.perf_counter(), time.thread_time()
        controller.solve(y, u, prev)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return wall, cpu


def _job_process(y: np.ndarray, u: np.ndarray, torch_threads: int, stop: Any, started: Any) -> None:
    """Fine-tune jobs one after another in a process of their own, until ``stop`` is set."""
    torch.set_num_threads(torch_threads)
    model, _ = load_uvae_ssm(None)
    run_job(model, y, u, 1)  # warm up (imports, kernels) before the measured block starts
    started.set()
    while not stop.is_set():
        run_job(model, y, u, EPOCHS, stop)


def lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's nice value by ``increment`` (Linux: a thread is a task of its own)."""
    tid = threading.get_native_id()
    os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))


def measure_concurrency(
    model: UVAESSM,
    record: SubjectRecord,
    y: np.ndarray,
    u: np.ndarray,
    first: int,
    solves: int,
    rounds: int,
    job_nice: int = 0,
    job_process: bool = False,
) -> dict[str, Any]:
    config = ControllerConfig()  # the session defaults: tracking cost, target 80, floor 60, 95 %, u_max 100
    controller = make_controller("srbf", copy.deepcopy(model).eval(), config)
    windows = _solve_windows(record, first, solves)
    controller.solve(*windows[0])  # compile and warm caches outside the measurement
    alone_wall: list[float] = []
    alone_cpu: list[float] = []
    busy_wall: list[float] = []
    busy_cpu: list[float] = []
    jobs_done = 0
    job_threads: set[int] = set()
    for _ in range(rounds):
        wall, cpu = _solve_block(controller, windows)
        alone_wall += wall
        alone_cpu += cpu
        if job_process:
            ctx = multiprocessing.get_context("spawn")
            pstop, started = ctx.Event(), ctx.Event()
            proc = ctx.Process(target=_job_process, args=(y, u, torch.get_num_threads(), pstop, started))
            proc.start()
            started.wait(120)
            wall, cpu = _solve_block(controller, windows)
            busy_wall += wall
            busy_cpu += cpu
            pstop.set()
            proc.join(60)
            continue
        stop = threading.Event()
        done: list[int] = []

        def jobs(stop: threading.Event = stop, done: list[int] = done) -> None:
            # as the service's job thread: no torch.set_num_threads of its own (the process setting holds)
            job_threads.add(torch.get_num_threads())
            if job_nice:
                lower_thread_priority(job_nice)
            while not stop.is_set():
                result = run_job(model, y, u, EPOCHS, stop)
                if not result.cancelled:
                    done.append(1)

        worker = threading.Thread(target=jobs, name="rdss-job-bench", daemon=True)
        worker.start()
        time.sleep(0.05)  # the job is past its setup and training
        wall, cpu = _solve_block(controller, windows)
        busy_wall += wall
        busy_cpu += cpu
        stop.set()
        worker.join()
        jobs_done += len(done)
    alone, busy = _percentiles(alone_wall), _percentiles(busy_wall)
    ratio = busy["p99"] / alone["p99"]
    return {
        "controller": "sRBF-MPC (tracking), session defaults",
        "solves_per_block": solves,
        "rounds": rounds,
        "fine_tune_jobs_completed_during_busy_blocks": jobs_done,
        "torch_threads_seen_in_the_job_thread": sorted(job_threads),
        "job_thread_nice_increment": job_nice,
        "job_runs_in": "a process of its own"
        if job_process
        else "a thread of the solving process (as the service)",
        "without_job": {"wall_ms": alone, "cpu_ms": _percentiles(alone_cpu)},
        "with_job": {"wall_ms": busy, "cpu_ms": _percentiles(busy_cpu)},
        "p99_ratio_with_over_without": round(ratio, 3),
        "p50_ratio_with_over_without": round(busy["p50"] / alone["p50"], 3),
        "target_p99_ratio_max": TARGET_P99_RATIO,
        "within_target": bool(ratio <= TARGET_P99_RATIO),
    }


@app.command()
def main(
    json_output: bool = typer.Option(False, "--json", help="print the figures as JSON"),
    repeats: int = typer.Option(5, help="timed 12-epoch jobs (and 0-epoch runs)"),
    solves: int = typer.Option(100, help="consecutive solves per block"),
    rounds: int = typer.Option(4, help="alternating blocks without / with a job running"),
    subject: str = typer.Option("held_out:0", help="cohort subject as split:index"),
    from_min: float = typer.Option(30.0, help="earliest start of the 30-min training stretch"),
    torch_threads: int = typer.Option(1, help="torch intra-op threads (the service's RDSS_TORCH_THREADS)"),
    job_nice: int = typer.Option(0, help="raise the job thread's nice value by this much (0: as is)"),
    skip_job_cpu: bool = typer.Option(False, help="only the latency part"),
    job_process: bool = typer.Option(
        False, help="run the concurrent job in a process of its own instead of a thread (no shared GIL)"
    ),
) -> None:
    if repeats < 1 or solves < 10 or rounds < 1:
        fail("--repeats must be >= 1, --solves >= 10, --rounds >= 1")
    torch.set_num_threads(torch_threads)
    try:
        model, card = load_uvae_ssm(None)
    except (CheckpointError, OSError) as exc:
        fail(f"cannot load the UVAE-SSM checkpoint: {exc}")
    split, _, index = subject.partition(":")
    cohort = make_sheep_cohort(DEFAULT_SEED)
    try:
        record = cohort.in_split(split)[int(index or 0)]
    except (KeyError, ValueError, IndexError):
        fail(f"--subject {subject!r}: use split:index with split in {sorted(cohort.split)}")
    first, y, u = job_window(record, from_min)
    out: dict[str, Any] = {
        "cohort": {"generator": GENERATOR_VERSION, "seed": DEFAULT_SEED, "subject": record.subject_id,
                   "job_window_min": [round(first * 0.1, 1), round((first + JOB_READINGS) * 0.1, 1)]},
        "model": {"version": card.version},
        "machine": {"cpu_count": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2)},
    }  # fmt: skip
    # Warm up torch's kernels and allocator outside both measurements: a service worker's first job pays
    # this once in its lifetime (with --skip-job-cpu it would otherwise land in the first busy block).
    _timed_job(model, y, u, 1)
    if not skip_job_cpu:
        out["job"] = measure_job(model, y, u, repeats)
    out["recommendation_latency"] = measure_concurrency(
        model, record, y, u, first + JOB_READINGS, solves, rounds, job_nice, job_process
    )
    out["machine"]["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    if json_output:
        print_json(out)
        return
    job, lat = out.get("job"), out["recommendation_latency"]
    if job is not None:
        typer.echo(
            f"fine-tune job ({job['epochs']} epochs, {job['readings']} readings): CPU {job['cpu_s']['median']:.3f} s "
            f"median (min {job['cpu_s']['min']:.3f}); fixed {job['fixed_cpu_s_median (0 epochs: windows, gate, no training)']:.3f} s "
            f"+ {job['cpu_s_per_epoch']:.3f} s/epoch   [target <= {TARGET_JOB_CPU_S:g} s]"
        )
    typer.echo(
        f"recommendation solve p99: {lat['without_job']['wall_ms']['p99']:.1f} ms alone, "
        f"{lat['with_job']['wall_ms']['p99']:.1f} ms with a job running: x{lat['p99_ratio_with_over_without']:.2f}"
        f"   [target <= x{TARGET_P99_RATIO:.2f}]"
    )


if __name__ == "__main__":
    app()
