"""``python -m models closed-loop``: the paper's closed-loop report (Table IV and Fig. 8 analogues)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from models.cli.common import check_seed, fail, print_json, writable_dir

SCENARIO_CHOICES = ("1", "2", "3", "4")


def _parse_scenarios(value: str) -> list[str]:
    if value == "all":
        return list(SCENARIO_CHOICES)
    names = [v.strip() for v in value.split(",") if v.strip()]
    bad = [n for n in names if n not in SCENARIO_CHOICES]
    if not names or bad:
        fail(
            f"--scenario must be 'all' or one of {', '.join(SCENARIO_CHOICES)} (comma-separated), got {value!r}"
        )
    return list(dict.fromkeys(names))


def _parse_controllers(value: str) -> list[str]:
    from models.simulation.report import CONTROLLER_KINDS

    kinds = [v.strip().lower() for v in value.split(",") if v.strip()]
    bad = [k for k in kinds if k not in CONTROLLER_KINDS]
    if not kinds or bad:
        fail(f"--controllers takes a comma-separated subset of {', '.join(CONTROLLER_KINDS)}, got {value!r}")
    # Table order: Q-MPC, sQ-MPC, sRBF-MPC.
    return [k for k in CONTROLLER_KINDS if k in kinds]


def _parse_families(value: str) -> list[str]:
    from models.simulation.multiseed import PATIENT_FAMILIES

    families = [v.strip().lower() for v in value.split(",") if v.strip()]
    bad = [f for f in families if f not in PATIENT_FAMILIES]
    if not families or bad:
        fail(f"--patient must be one of {', '.join(PATIENT_FAMILIES)} (comma-separated), got {value!r}")
    return list(dict.fromkeys(families))


def closed_loop(
    scenario: Annotated[str, typer.Option("--scenario", help="all, or 1/2/3/4 (comma-separated)")] = "all",
    as_json: Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout")] = False,
    figures: Annotated[
        Path | None, typer.Option("--figures", help="folder for the Fig. 8 analogue PNG")
    ] = None,
    patient: Annotated[
        str,
        typer.Option("--patient", help="vpg (BNSSM virtual patients), cohort or baroreflex; --seeds: a list"),
    ] = "vpg",
    seed: Annotated[
        int, typer.Option("--seed", help="run seed (patient draws, sensor noise, fine-tunes)")
    ] = 0,
    seeds: Annotated[
        int | None,
        typer.Option("--seeds", help="multi-seed report over seeds 0..N-1, paired against PI (N >= 2)"),
    ] = None,
    controllers: Annotated[
        str, typer.Option("--controllers", help="subset of pi,srbf,sq,q (--seeds always adds pi)")
    ] = "srbf,sq,q",
    cost: Annotated[
        str,
        typer.Option(
            "--cost", help="MPC cost mode: tracking (offset-free, the default) or paper (the paper's Q, R, S)"
        ),
    ] = "tracking",
    workers: Annotated[int, typer.Option("--workers", help="processes for the --seeds jobs")] = 1,
    horizon_min: Annotated[
        float,
        typer.Option("--horizon-min", help="MPC prediction horizon, min (2, 5 or 10; sRBF: 5 RBFs per min)"),
    ] = 2.0,
    markdown: Annotated[
        Path | None, typer.Option("--markdown", help="write the --seeds tables as markdown to FILE")
    ] = None,
    no_fine_tune: Annotated[bool, typer.Option("--no-fine-tune", help="keep the nominal UVAE-SSM")] = False,
    duration_min: Annotated[
        float | None, typer.Option("--duration-min", help="stop each run early (quick checks; default 180)")
    ] = None,
    checkpoints: Annotated[
        Path | None, typer.Option("--checkpoints", help="checkpoint folder (default: the shipped one)")
    ] = None,
) -> None:
    """Run scenarios 1-4 with the MPCs (and PI) in closed loop (paper section IV, Table IV).

    With ``--seeds N``: every controller and PI on the same patients of seeds 0..N-1, mean ± sd and the
    paired difference to PI with a 95 % t interval (docs/closed_loop.md, "Multi-seed protocol").
    """
    from models.control.config import COST_MODES

    names = _parse_scenarios(scenario)
    kinds = _parse_controllers(controllers)
    check_seed(seed)
    if cost not in COST_MODES:
        fail(f"--cost must be one of {', '.join(COST_MODES)}, got {cost!r}")
    if duration_min is not None and not (30.0 < duration_min <= 180.0):
        fail(f"--duration-min must be in (30, 180], got {duration_min}")
    if not 1.0 <= horizon_min <= 10.0:
        fail(f"--horizon-min must be in [1, 10], got {horizon_min}")
    if seeds is not None:
        if seeds < 2:
            fail(f"--seeds must be >= 2 (a paired interval needs two seeds), got {seeds}")
        if not 1 <= workers <= 64:
            fail(f"--workers must be in 1..64, got {workers}")
        _multi_seed(
            names,
            kinds,
            _parse_families(patient),
            n_seeds=seeds,
            cost_mode=cost,
            workers=workers,
            markdown=markdown,
            fine_tune=not no_fine_tune,
            duration_min=duration_min,
            horizon_min=horizon_min,
            checkpoints=checkpoints,
            as_json=as_json,
        )
        return
    if patient not in ("vpg", "cohort", "baroreflex"):
        fail(f"--patient must be 'vpg', 'cohort' or 'baroreflex', got {patient!r}")
    if markdown is not None:
        fail("--markdown needs --seeds N")
    if figures is not None:
        writable_dir(figures)

    import torch

    from models.control import ControllerConfig
    from models.physiology import cohort
    from models.simulation.engine import FineTuneSettings
    from models.simulation.patients import DEFAULT_SENSOR_NOISE_SD_MMHG
    from models.simulation.report import (
        floor_recovery,
        observed_bleeds,
        plot_fig8,
        rounded,
        run_metrics,
        run_scenarios,
    )
    from models.ssm.checkpoints import CheckpointError, load_bnssm, load_uvae_ssm

    torch.set_num_threads(1)
    try:
        uvae, uvae_card = load_uvae_ssm(checkpoints)
        bnssm, bnssm_card = load_bnssm(checkpoints) if patient == "vpg" else (None, None)
    except CheckpointError as exc:
        fail(str(exc))

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    started = time.perf_counter()
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=as_json,
    ) as bar:
        tasks: dict[tuple[str, str], Any] = {}

        def on_step(s: str, c: str, step: int, n: int) -> None:
            key = (s, c)
            if key not in tasks:
                tasks[key] = bar.add_task(f"scenario {s} {c}", total=n)
            if step % 50 == 0 or step == n:
                bar.update(tasks[key], completed=step)

        results = run_scenarios(
            names,
            kinds,
            patient_kind=patient,
            seed=seed,
            uvae=uvae,
            bnssm=bnssm,
            fine_tune=FineTuneSettings(enabled=not no_fine_tune),
            duration_min=duration_min,
            progress=on_step,
            config=ControllerConfig(cost_mode=cost),
        )
    wall_s = time.perf_counter() - started

    table: dict[str, Any] = {}
    details: dict[str, Any] = {}
    for res in results:
        table[res.scenario] = {name: rounded(run_metrics(run)) for name, run in res.runs.items()}
        first = next(iter(res.runs.values()))
        details[res.scenario] = {
            "patient": first.patient,
            "bleeds_observed": {name: observed_bleeds(run) for name, run in res.runs.items()},
            "floor_recovery": {name: floor_recovery(run) for name, run in res.runs.items()},
            # Identical for every controller: same patient, no infusion before activation.
            "map_true_mmhg_at_min": {
                f"{t:g}": round(float(first.map_true_mmhg[round(t / 0.1)]), 2) for t in (0.0, 15.0, 30.0)
            },
            "fine_tunes": {name: [e.as_dict() for e in run.fine_tunes] for name, run in res.runs.items()},
            "constraint_unmet_steps": {
                name: int(
                    sum(
                        1 for r in run.control_results if r.constraint_enforced and not r.constraint_satisfied
                    )
                )
                for name, run in res.runs.items()
            },
            "wall_s": {name: round(run.wall_s, 2) for name, run in res.runs.items()},
        }
    cohort_info = uvae_card.cohort  # the cohort (generator version, seed) the models were trained on
    meta: dict[str, Any] = {
        "patient": patient,
        "seed": seed,
        "uvae_ssm": uvae_card.version,
        "bnssm": bnssm_card.version if bnssm_card is not None else None,
        "training_cohort": cohort_info,
        "cohort_generator": cohort.GENERATOR_VERSION if patient == "cohort" else None,
        "patient_generator": _family_generator(patient, bnssm_card.version if bnssm_card else None),
        "fine_tune": not no_fine_tune,
        "cost_mode": cost,
        "sensor_noise_sd_mmhg": DEFAULT_SENSOR_NOISE_SD_MMHG
        if patient == "vpg"
        else "the patient model's own",
        "metrics_on": "noiseless patient MAP at t >= 30 min, percent of the 80 mmHg target",
        "duration_min": duration_min or 180.0,
        "wall_s": round(wall_s, 1),
        "scenarios": details,
    }
    provenance = (
        f"patient={patient} seed={seed}; UVAE-SSM {uvae_card.version}"
        + f", patients {_family_generator(patient, bnssm_card.version if bnssm_card else None)}"
        + "; trained on "
        + (" ".join(f"{k}={v}" for k, v in cohort_info.items()) or "a cohort the model card does not name")
    )
    if figures is not None:
        png = plot_fig8(results, figures / f"closed_loop_{patient}_seed{seed}.png", provenance=provenance)
        meta["figure"] = str(png)
    if as_json:
        print_json({**table, "meta": meta})
        return
    _print_table(table, meta, provenance)


def _family_generator(family: str, bnssm_version: str | None) -> str:
    """Which generator produced a patient family (every figure names it)."""
    from models.physiology import cohort
    from models.simulation import circulation

    if family == "vpg":
        from models.simulation.virtual_population import PlausibilityCriteria

        c = PlausibilityCriteria()
        return (
            f"BNSSM draws ({bnssm_version}) screened for plausibility (models.simulation.virtual_population, "
            f"acceptance in the JSON meta's vpg_screen: stable within +-{c.rest_band_mmhg:g} mmHg over {c.rest_minutes:g} min at rest, fluid rise >= "
            f"{c.responsive_rise_mmhg:g} mmHg after {c.responsive_minutes:g} min at "
            f"{c.responsive_rate_ml_min:g} ml/min)"
        )
    if family == "cohort":
        return f"cohort generator {cohort.GENERATOR_VERSION} (sheep)"
    return f"baroreflex circulation {circulation.GENERATOR_VERSION} (sheep)"


def _multi_seed(
    names: list[str],
    kinds: list[str],
    families: list[str],
    *,
    n_seeds: int,
    cost_mode: str,
    workers: int,
    markdown: Path | None,
    fine_tune: bool,
    duration_min: float | None,
    checkpoints: Path | None,
    as_json: bool,
    horizon_min: float = 2.0,
) -> None:
    import torch

    from models.simulation.multiseed import plan_jobs, render_markdown, run_jobs, summarise
    from models.ssm.checkpoints import CheckpointError, load_bnssm, load_uvae_ssm

    torch.set_num_threads(1)
    try:
        uvae, uvae_card = load_uvae_ssm(checkpoints)
        bnssm, bnssm_card = load_bnssm(checkpoints) if "vpg" in families else (None, None)
    except CheckpointError as exc:
        fail(str(exc))
    specs = plan_jobs(
        families,
        names,
        kinds,
        n_seeds,
        cost_mode=cost_mode,
        fine_tune=fine_tune,
        duration_min=duration_min,
        horizon_min=horizon_min,
    )
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    started = time.perf_counter()
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=as_json,
    ) as bar:
        task = bar.add_task("closed-loop runs", total=len(specs))
        outcomes = run_jobs(
            specs,
            uvae=uvae if workers == 1 else None,
            bnssm=bnssm if workers == 1 else None,
            workers=workers,
            checkpoints=checkpoints,
            progress=lambda done, _n: bar.update(task, completed=done),
        )
    summary = summarise(outcomes)
    bnssm_version = bnssm_card.version if bnssm_card is not None else None
    vpg_screen: dict[str, Any] | None = None
    if bnssm is not None:
        from models.simulation.virtual_population import VirtualPopulationScreen
        from models.ssm.bnssm import VirtualPatientGenerator

        # The filter is never hidden: every VPG report carries its acceptance rate over 100 raw draws.
        vpg_screen = VirtualPopulationScreen(VirtualPatientGenerator(bnssm)).acceptance(100, seed=0)
    meta: dict[str, Any] = {
        "n_seeds": n_seeds,
        "seeds": list(range(n_seeds)),
        "design": "paired: per (family, seed, scenario) one patient, run with every controller",
        "reference": "PI",
        "paired_vs_pi": "per seed controller minus PI; mean and 95 % CI from the t distribution, n - 1 df",
        "patient_generators": {f: _family_generator(f, bnssm_version) for f in families},
        "patient_seed": "SeedSequence([seed, ord(c) for c in scenario]) (models.simulation.report)",
        "uvae_ssm": uvae_card.version,
        "bnssm": bnssm_version,
        "training_cohort": uvae_card.cohort,
        "cost_mode": cost_mode,
        "horizon_min": horizon_min,
        "vpg_bleed": "BNSSM hemorrhage input in ml/min, calibrated per patient to the scenario's MAP fall",
        "vpg_screen": vpg_screen,
        "fine_tune": fine_tune,
        "pi_fine_tune": False,
        "metrics_on": "noiseless patient MAP at t >= 30 min, percent of the 80 mmHg target",
        "duration_min": duration_min or 180.0,
        "workers": workers,
        "wall_s": round(time.perf_counter() - started, 1),
        "provenance": (
            f"controller model UVAE-SSM {uvae_card.version} trained on "
            + " ".join(f"{k}={v}" for k, v in uvae_card.cohort.items())
        ),
    }
    if markdown is not None:
        markdown.parent.mkdir(parents=True, exist_ok=True)
        markdown.write_text(render_markdown(summary, meta))
        meta["markdown"] = str(markdown)
    if as_json:
        print_json({"families": summary, "meta": meta})
        return
    typer.echo(render_markdown(summary, meta))


def _print_table(table: dict[str, Any], meta: dict[str, Any], provenance: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from models.paper import paper_tables

    paper = paper_tables()["closed_loop"]["results"]
    out = Table(title=f"Closed loop vs paper Table IV ({provenance})")
    for col in (
        "scenario",
        "controller",
        "RMSE %",
        "MAE %",
        "MDAPE %",
        "B60 %",
        "infusion ml",
        "solve ms",
        "paper RMSE/B60",
    ):
        out.add_column(col)
    for name, rows in table.items():
        for controller, m in rows.items():
            ref = paper.get(name, {}).get(controller, {})
            out.add_row(
                name,
                controller,
                f"{m['rmse']:.2f}",
                f"{m['mae']:.2f}",
                f"{m['mdape']:.2f}",
                f"{m['b60']:.1f}",
                f"{m['infusion_ml']:.0f}",
                f"{m['solve_ms'][0]:.1f} ± {m['solve_ms'][1]:.1f}",
                f"{ref.get('rmse', float('nan')):.2f} / {ref.get('b60', float('nan')):.1f}",
            )
    console = Console(width=150)  # the table is wide; keep it readable when piped
    console.print(out)
    console.print(f"wall time {meta['wall_s']} s")


def tune_pi(
    as_json: Annotated[bool, typer.Option("--json", help="print the chosen gains as JSON on stdout")] = False,
    cohort_seed: Annotated[
        int, typer.Option("--cohort-seed", help="sheep cohort seed (training split)")
    ] = 2004,
    grid: Annotated[int, typer.Option("--grid", help="grid points per gain before Nelder-Mead")] = 4,
    max_evals: Annotated[
        int, typer.Option("--max-evals", help="Nelder-Mead evaluations (0: grid only)")
    ] = 12,
    duration_min: Annotated[
        float | None, typer.Option("--duration-min", help="stop each run early (quick checks; default 180)")
    ] = None,
) -> None:
    """Tune the PI titration's (kp, ki) on closed-loop runs of the training sheep (docs/control.md)."""
    check_seed(cohort_seed)
    if grid < 2 or max_evals < 0:
        fail(f"--grid must be >= 2 and --max-evals >= 0, got {grid} and {max_evals}")
    if duration_min is not None and not (30.0 < duration_min <= 180.0):
        fail(f"--duration-min must be in (30, 180], got {duration_min}")
    from models.simulation.pi_tuning import tune_pi as run_tuning

    started = time.perf_counter()
    result = run_tuning(cohort_seed=cohort_seed, grid=grid, max_evals=max_evals, duration_min=duration_min)
    payload = {**result.as_dict(), "wall_s": round(time.perf_counter() - started, 1)}
    if as_json:
        print_json(payload)
        return
    typer.echo(
        f"kp={payload['kp']} ki={payload['ki']} score={payload['score']} "
        f"(RMSE {payload['mean_rmse_pct']} %, overshoot {payload['mean_overshoot_pct']} %, "
        f"{payload['n_runs']} runs, {payload['evaluations']} evaluations)"
    )


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("closed-loop")(closed_loop)
    app.command("tune-pi")(tune_pi)
