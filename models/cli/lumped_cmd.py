"""`python -m models lumped ...`: the lumped hemodynamic baseline on the held-out and evaluation subjects."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from models.cli.common import check_seed, fail, print_json
from models.physiology.cohort import DEFAULT_SEED, make_human_cohort, make_sheep_cohort, report_names

app = typer.Typer(help="Lumped hemodynamic baseline (after Bighamian et al. 2018).", no_args_is_help=True)


@app.command("evaluate")
def evaluate(
    as_json: Annotated[bool, typer.Option("--json", help="Print the scores as JSON.")] = False,
    subject: Annotated[
        str | None, typer.Option("--subject", help="Only this report name, e.g. Subject1 (animal and human).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Cohort seed (non-negative integer).")] = DEFAULT_SEED,
) -> None:
    """Score the lumped model two ways (percent of measured MAP), with the noise floor beside it.

    In-sample (best case): each subject fitted on its own record with its hemorrhage known, open loop.
    Population: one parameter set fitted on the 14 training sheep; on the held-out subjects only the
    measured MAP and the infusion are known; protocol A (2-min-ahead from a Kalman-filtered state, as the
    UVAE-SSM) and protocol B (free run from the start, infusion only).
    Animal: the 2 held-out sheep; human: the 6 evaluation sessions ("Subject1".."Subject6").
    """
    from models.physiology.lumped_population import lumped_report

    check_seed(seed)
    sheep, human = make_sheep_cohort(seed), make_human_cohort(seed)
    known = sorted(set(report_names(sheep)) | set(report_names(human)))
    if subject is not None and subject not in known:
        fail(f"unknown subject {subject!r}; choose one of {', '.join(known)}")
    report = lumped_report(sheep, human, subject)
    if as_json:
        print_json(report)
        return
    provenance = report["cohort"]
    table = Table(
        title=f"Lumped model prediction, RMSE / MAE / MDAPE % of measured MAP "
        f"({provenance['generator_version']}, seed {seed})"
    )
    columns = (
        "cohort",
        "subject",
        "in-sample (best case)",
        "population A (2 min ahead)",
        "population B (free)",
        "noise floor",
    )
    for column in columns:
        table.add_column(column)

    def cell(scores: dict[str, float]) -> str:
        return f"{scores['rmse']:.2f} / {scores['mae']:.2f} / {scores['mdape']:.2f}"

    population = report["population"]
    for group in ("animal", "human"):
        for name, scores in report[group].items():
            pop = population[group][name]
            table.add_row(
                group,
                name,
                cell(scores),
                cell(pop["ahead"]),
                cell(pop["free"]),
                cell(report["noise_floor"][group][name]),
            )
    Console(width=160).print(table)
