"""`python -m models train` and `python -m models evaluate`: the UVAE-SSM / BNSSM curriculum and report."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from models.cli.common import check_seed, fail, print_json, writable_dir


def _progress_display(enabled: bool) -> tuple[Any, Any]:
    """A rich progress bar (on stderr, so --json output stays clean) and its per-epoch callback."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[train]:.4f} val {task.fields[val]:.4f} lr {task.fields[lr]:.1e}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )
    tasks: dict[tuple[str, str], Any] = {}

    def on_epoch(event: Any) -> None:
        key = (event.model, event.stage)
        if key not in tasks:
            tasks[key] = progress.add_task(
                f"{event.model} {event.stage}", total=event.epochs, train=0.0, val=0.0, lr=0.0
            )
        progress.update(
            tasks[key], completed=event.epoch, train=event.train_loss, val=event.val_loss, lr=event.lr
        )

    return progress, on_epoch


def _train_one(
    kind: str, seed: int, quick: bool, threads: int, events: Any
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Train one model from scratch (runs in a worker process when --jobs 2)."""
    import torch

    from models.physiology.cohort import DEFAULT_SEED, make_sheep_cohort
    from models.ssm.curriculum import train_bnssm, train_uvae_ssm
    from models.ssm.train_config import default_config
    from models.ssm.windows import series_from_records

    torch.set_num_threads(threads)
    cfg = default_config(kind, seed, quick=quick)
    records = make_sheep_cohort(DEFAULT_SEED).in_split("train")
    series = series_from_records(records, rest_baseline_min=cfg.rest_baseline_min, seed=seed)
    trainer = train_uvae_ssm if kind == "uvae_ssm" else train_bnssm
    model, report = trainer(series, cfg, progress=None if events is None else events.put)
    return model, report.to_dict(), cfg.to_dict()


def _train_both(
    seed: int, quick: bool, threads: int, jobs: int, on_epoch: Any
) -> dict[str, tuple[Any, dict[str, Any], dict[str, Any]]]:
    kinds = ("uvae_ssm", "bnssm")
    if jobs == 1:
        queue: Any = type("Direct", (), {"put": staticmethod(on_epoch)})()
        return {kind: _train_one(kind, seed, quick, threads, queue) for kind in kinds}
    import multiprocessing as mp
    import queue as queue_module
    from concurrent.futures import ProcessPoolExecutor

    context = mp.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        events = manager.Queue()
        futures = {kind: pool.submit(_train_one, kind, seed, quick, threads, events) for kind in kinds}
        while not all(f.done() for f in futures.values()):
            with contextlib.suppress(queue_module.Empty):
                on_epoch(events.get(timeout=0.2))
        while not events.empty():
            on_epoch(events.get())
        return {kind: f.result() for kind, f in futures.items()}


def train(
    out: Annotated[
        Path | None, typer.Option(help="Checkpoint folder (default: the shipped models/checkpoints).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Training seed (weights init, batches, validation animals).")] = 0,
    quick: Annotated[
        bool, typer.Option(help="A short curriculum for smoke runs (not the shipped weights).")
    ] = False,
    jobs: Annotated[
        int, typer.Option(help="1: train the two models one after the other; 2: in two processes.")
    ] = 2,
    threads: Annotated[int, typer.Option(help="torch threads per training process.")] = 1,
    progress: Annotated[bool, typer.Option(help="Show a progress display on stderr.")] = True,
) -> None:
    """Run the three-stage curriculum for the UVAE-SSM and the BNSSM from scratch and write checkpoints."""
    check_seed(seed)
    if threads < 1:
        fail(f"--threads must be at least 1, got {threads}")
    if jobs not in (1, 2):
        fail(f"--jobs must be 1 or 2, got {jobs}")
    import torch

    from models.physiology.cohort import DEFAULT_SEED, make_sheep_cohort
    from models.ssm.checkpoints import DEFAULT_DIR, save_model

    directory = writable_dir(out or DEFAULT_DIR)
    started = time.perf_counter()
    cohort = make_sheep_cohort(DEFAULT_SEED)
    display, on_epoch = _progress_display(progress)
    with display:
        trained = _train_both(seed, quick, threads, jobs, on_epoch)
    wall = time.perf_counter() - started
    provenance = {"name": cohort.name, "generator_version": cohort.version, "seed": cohort.seed}
    split = {
        "train": cohort.split["train"],
        "held_out": cohort.split["held_out"],
        "human_evaluation": make_human_split(),
    }
    machine = {
        "torch_threads": threads,
        "jobs": jobs,
        "torch_version": torch.__version__,
        "total_wall_s": round(wall, 1),
        "quick": quick,
    }
    # the UVAE-SSM's per-step sigma calibration on the validation animals (training subjects never fitted)
    from models.ssm.sigma_calibration import fit_sigma_scale
    from models.ssm.windows import series_from_records, split_validation

    uvae_model, uvae_report, uvae_cfg = trained["uvae_ssm"]
    records = cohort.in_split("train")
    series = series_from_records(records, seed=seed)
    _, validation = split_validation(series, uvae_cfg["n_validation_subjects"], uvae_cfg["seed"])
    validation_ids = {s.subject_id for s in validation}
    calibration_started = time.perf_counter()
    calibration = fit_sigma_scale(uvae_model, [r for r in records if r.subject_id in validation_ids])
    calibration["seconds"] = round(time.perf_counter() - calibration_started, 1)
    uvae_report["sigma_calibration"] = calibration
    from models.ssm.bnssm import posterior_summary

    trained["bnssm"][1]["posterior"] = posterior_summary(trained["bnssm"][0])
    wall = time.perf_counter() - started
    machine["total_wall_s"] = round(wall, 1)
    seconds = {}
    for kind, (model, report, cfg) in trained.items():
        save_model(
            model,
            directory,
            cohort=provenance,
            split=split,
            hyperparameters=cfg,
            training={**report, **machine},
        )
        seconds[kind] = report["seconds"]
    typer.echo(
        f"trained UVAE-SSM in {seconds['uvae_ssm']:.1f} s and BNSSM in {seconds['bnssm']:.1f} s "
        f"({'in parallel' if jobs == 2 else 'one after the other'}); total wall time {wall:.1f} s; "
        f"checkpoints in {directory}"
    )


def make_human_split() -> list[str]:
    from models.physiology.cohort import DEFAULT_SEED, make_human_cohort

    return make_human_cohort(DEFAULT_SEED).split["evaluation"]


def evaluate(
    json_output: Annotated[bool, typer.Option("--json", help="Print the JSON report.")] = False,
    figures: Annotated[
        Path | None, typer.Option(help="Write Figs. 4-7 analogues (PNG) into this folder.")
    ] = None,
    checkpoints: Annotated[
        Path | None, typer.Option(help="Checkpoint folder (default: the shipped one).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the Monte Carlo draws and virtual patients.")] = 0,
    record: Annotated[
        bool, typer.Option(help="Store the figures in the model card (weights untouched).")
    ] = False,
) -> None:
    """Evaluate the checkpoints on the 2 held-out sheep and the 6 human sessions (percent of measured MAP)."""
    check_seed(seed)
    import torch

    from models.evaluation.report import evaluate as run_evaluation
    from models.physiology.cohort import DEFAULT_SEED, make_human_cohort, make_sheep_cohort
    from models.ssm.checkpoints import DEFAULT_DIR, CheckpointError, load_bnssm, load_uvae_ssm, update_metrics

    torch.set_num_threads(1)
    directory = checkpoints or DEFAULT_DIR
    try:
        uvae, uvae_card = load_uvae_ssm(directory)
        bnssm, bnssm_card = load_bnssm(directory)
    except CheckpointError as exc:
        fail(str(exc))
    if figures is not None:
        writable_dir(figures)
    started = time.perf_counter()
    report = run_evaluation(
        uvae,
        bnssm,
        make_sheep_cohort(DEFAULT_SEED),
        make_human_cohort(DEFAULT_SEED),
        figures_dir=figures,
        seed=seed,
    )
    report["checkpoints"] = {"uvae_ssm": uvae_card.version, "bnssm": bnssm_card.version}
    trained_on = uvae_card.cohort.get("generator_version")
    if trained_on and trained_on != report["cohort"]["animal"]["generator_version"]:
        report["warning"] = (
            f"the checkpoints were trained on cohort generator {trained_on}, this evaluation uses "
            f"{report['cohort']['animal']['generator_version']}: retrain with `python -m models train`"
        )
    report["seconds"] = round(time.perf_counter() - started, 1)
    if record:
        update_metrics(
            directory,
            "uvae_ssm",
            {
                **report["uvae_ssm"],
                "noise_floor": report["noise_floor"],
                "coverage_lower95_by_step": report["coverage_lower95_by_step"],
                "free_rollout": report["free_rollout"]["uvae_ssm"],
                "lumped_population": report.get("lumped_population", {}),
                "ratios": report["ratios"],
                "cohort": report["cohort"],
                "protocol": report["protocol"],
            },
        )
        update_metrics(
            directory,
            "bnssm",
            {
                **report["vpg"],
                "vpg_band_coverage_pct": report["vpg_band_coverage_pct"],
                "free_rollout": report["free_rollout"]["vpg"],
                "free_rollout_nominal": report["free_rollout"]["vpg_nominal"],
                "rest_drift_mmhg": report["rest_drift_mmhg"],
                "cohort": report["cohort"],
                "protocol": report["protocol"],
            },
        )
    if json_output:
        print_json(report)
        return
    _print_tables(report)


def _print_tables(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    from models.paper import paper_tables

    paper = paper_tables()
    paper_keys = {
        ("uvae_ssm", "animal"): paper["uvae_ssm_prediction"]["animal"],
        ("uvae_ssm", "human"): paper["uvae_ssm_prediction"]["human"],
        ("lumped", "animal"): paper["uvae_ssm_prediction"]["lumped_model_animal"],
        ("vpg", "animal"): paper["vpg_prediction"]["animal"],
        ("vpg", "human"): paper["vpg_prediction"]["human"],
    }
    console = Console()
    for (model, group), published in paper_keys.items():
        table = Table(title=f"{model} / {group} (ours | paper), percent of measured MAP")
        for column in ("subject", "RMSE", "MAE", "MDAPE", "cover 2s"):
            table.add_column(column)
        for name, ours in report.get(model, {}).get(group, {}).items():
            ref = published.get(name, {})
            cells = [f"{ours[m]:.2f} | {ref.get(m, float('nan')):.2f}" for m in ("rmse", "mae", "mdape")]
            cover = ours.get("coverage_2sigma")
            table.add_row(name, *cells, "" if cover is None else f"{cover:.1f}")
        console.print(table)
    console.print(report["protocol"])


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("train")(train)
    app.command("evaluate")(evaluate)
