"""`python -m models safety ...`: the fault-injection suite over a simulated closed-loop stream."""

from __future__ import annotations

from typing import Annotated

import typer

from models.cli.common import check_seed, fail, print_json

app = typer.Typer(
    help="Safety layer: fault injection through the real signal checks, caps and fallbacks.",
    no_args_is_help=True,
)

CONTROLLERS = ("srbf", "sq", "q")


@app.command("faults")
def faults(
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the simulated subject and its sensor noise.")
    ] = 0,
    controller: Annotated[str, typer.Option("--controller", help="srbf | sq | q")] = "srbf",
    fault_samples: Annotated[
        int,
        typer.Option("--fault-samples", help="Length of the long faults (missing, bias, stuck, repeated)."),
    ] = 30,
    recovery_samples: Annotated[
        int,
        typer.Option("--recovery-samples", help="Samples after each fault still checked against the caps."),
    ] = 20,
    scenarios: Annotated[
        bool,
        typer.Option(
            "--scenarios/--no-scenarios",
            help="Also run the clinical scenarios (profound hypotension, bad fine-tune).",
        ),
    ] = True,
) -> None:
    """Inject each sensor fault into a simulated stream; report detection, rates and fallbacks.

    Exit status 1 when a fault is neither detected nor harmless (rate within the caps), a session
    clock stays locked after a time fault, or a clinical scenario fails.
    """
    check_seed(seed)
    if controller not in CONTROLLERS:
        fail(f"--controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if fault_samples < 10:
        fail(f"--fault-samples must be >= 10 (the flat-line check needs 10 readings), got {fault_samples}")
    if recovery_samples < 0:
        fail(f"--recovery-samples must be >= 0, got {recovery_samples}")

    from models.safety.faults import run_fault_suite
    from models.safety.scenarios import SCENARIOS
    from models.ssm.checkpoints import CheckpointError

    try:
        report = run_fault_suite(
            seed=seed,
            controller_kind=controller,
            long_fault_samples=fault_samples,
            recovery_samples=recovery_samples,
            scenarios=tuple(SCENARIOS) if scenarios else (),
        )
    except (CheckpointError, FileNotFoundError) as exc:
        fail(f"cannot load the UVAE-SSM checkpoint for the controller: {exc}")
    if as_json:
        print_json(report.to_dict())
    else:
        _print_table(report)
    if not report.all_passed:
        raise typer.Exit(1)


@app.command("screen")
def screen(
    as_json: Annotated[bool, typer.Option("--json", help="Print the scores as JSON.")] = False,
    seed: Annotated[
        int | None, typer.Option("--seed", help="Cohort seed (default: the shipped cohorts').")
    ] = None,
) -> None:
    """Run the signal-quality checks over the synthetic cohorts; score them against the injected artefacts."""
    from models.physiology.cohort import DEFAULT_SEED
    from models.safety.screening import screen_cohorts

    result = screen_cohorts(check_seed(DEFAULT_SEED if seed is None else seed))
    if as_json:
        print_json(result)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Signal quality on {result['generator_version']} seed {result['seed']}")
    for column in (
        "cohort",
        "subjects",
        "artefact samples",
        "held out",
        "sensitivity %",
        "clean samples",
        "held out",
        "false hold %",
        "codes on clean",
    ):
        table.add_column(column)
    for r in result["cohorts"]:
        table.add_row(
            r["cohort"],
            str(r["subjects"]),
            str(r["artefact_samples"]),
            str(r["artefact_held_out"]),
            f"{r['sensitivity_pct']:.1f}",
            str(r["clean_samples"]),
            str(r["clean_held_out"]),
            f"{r['false_hold_pct']:.3f}",
            ", ".join(f"{k} {v}" for k, v in r["held_out_codes"].items()),
        )
    Console().print(table)


def _print_table(report) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=(
            f"Fault injection: {report.controller} on {report.model_version}; synthetic sheep from "
            f"{report.generator_version} seed {report.seed} ({report.subject_weight_kg} kg, bled "
            f"{report.bleed_ml_per_kg:g} ml/kg), faults at {report.fault_start_min:g} min"
        )
    )
    for column in (
        "fault",
        "samples",
        "detected",
        "after readings",
        "by",
        "rate before",
        "max rate ml/min",
        "no-fault max",
        "fallback",
        "harmless",
        "pass",
    ):
        table.add_column(column)
    yes = lambda flag: "[green]yes[/]" if flag else "[red]no[/]"  # noqa: E731
    for o in report.outcomes:
        table.add_row(
            o.fault,
            str(o.fault_samples),
            yes(o.detected),
            "-" if o.readings_to_detection is None else str(o.readings_to_detection),
            ", ".join(o.detected_by) or "-",
            f"{o.rate_before_fault_ml_min:.1f}",
            f"{o.max_rate_during_fault_ml_min:.1f}",
            f"{o.reference_max_rate_ml_min:.1f}",
            "yes" if o.fallback_engaged else "no",
            yes(o.harmless),
            yes(o.passed),
        )
    console = Console()
    console.print(table)
    if report.scenarios:
        scenario_table = Table(title="Clinical scenarios")
        for column in ("scenario", "detected", "pass", "details"):
            scenario_table.add_column(column)
        for sc in report.scenarios:
            details = ", ".join(f"{k} {v}" for k, v in sc.details.items())
            scenario_table.add_row(sc.name, yes(sc.detected), yes(sc.passed), details)
        console.print(scenario_table)
    caps = report.caps
    console.print(
        f"caps: ceiling {caps['ceiling_ml_min']:g} ml/min, +{caps['max_step_increase_ml_min']:g} ml/min per step, "
        f"{caps['volume_cap_ml']:g} ml per {caps['volume_period_min']:g} min; "
        f"{'all faults detected or harmless' if report.all_passed else 'SOME FAULTS FAILED'}"
    )
