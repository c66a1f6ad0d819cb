"""Command-line helpers of the client programs: one way to fail cleanly, one way to print JSON.

The same conventions as ``models.cli.common`` (message on stderr, exit 2, no traceback), kept here so
that a client program does not load the science commands (numpy, the closed-loop code) to print an
error.
"""

from __future__ import annotations

import json
import sys
from typing import Any, NoReturn

import typer

EXIT_USAGE = 2


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (never a traceback)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def print_json(payload: Any) -> None:
    """``payload`` as indented JSON on stdout (NaN and infinity refused)."""
    json.dump(payload, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")
