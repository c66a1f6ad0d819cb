"""Shared CLI helpers: one way to fail cleanly (message, non-zero exit, no traceback)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, NoReturn

import typer

EXIT_USAGE = 2


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (never a traceback)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def check_seed(seed: int) -> int:
    if seed < 0:
        fail(f"--seed must be a non-negative integer, got {seed}")
    return seed


def writable_dir(path: Path) -> Path:
    """Create ``path`` if needed and prove it is writable, or fail with a clear message."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        fail(f"cannot write to folder {str(path)!r}: {exc.strerror or exc}")
    return path


def print_json(payload: Any) -> None:
    json.dump(payload, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")
