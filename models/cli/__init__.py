"""Typer application behind ``python -m models``; each area registers its own commands."""

from __future__ import annotations

import typer

from models.cli import closed_loop_cmd, cohort_cmd, lumped_cmd, modeling_cmd, safety_cmd

app = typer.Typer(
    name="models",
    help="Synthetic cohorts, patient models, controllers and their reports (no server needed).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(cohort_cmd.app, name="cohort")
app.add_typer(lumped_cmd.app, name="lumped")
app.add_typer(safety_cmd.app, name="safety")
modeling_cmd.register(app)
closed_loop_cmd.register(app)


def main() -> None:
    app()
