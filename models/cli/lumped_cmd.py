"""`python -m models lumped ...` commands."""

from __future__ import annotations

import typer

app = typer.Typer(help="lumped commands", no_args_is_help=True)
