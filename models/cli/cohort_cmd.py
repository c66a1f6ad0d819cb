"""`python -m models cohort ...` commands."""

from __future__ import annotations

import typer

app = typer.Typer(help="cohort commands", no_args_is_help=True)
