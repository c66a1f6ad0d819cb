"""Readings from a CSV file or standard input, in the cohort export format.

The header must name ``time_min`` and ``map_mmhg``. The rate column is optional (0 when absent) and
comes in one of two conventions:

* ``infusion_ml_min``, as in the cohort export (``python -m models cohort export``): row k holds the
  rate applied over ``[t_k, t_k+1)``, so the rate *delivered before* reading k is row k-1's (0 for the
  first row). The service wants the latter, so the column is shifted by one row.
* ``delivered_rate_ml_min``: already the rate delivered since the previous reading; taken as it is.

Other columns (``hemorrhage_ml_min``, ``map_true_mmhg``, ...) are ignored, so a cohort export streams
as it is. Blank lines and lines starting with ``#`` are skipped.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

REQUIRED_COLUMNS = ("time_min", "map_mmhg")
APPLIED_RATE_COLUMN = "infusion_ml_min"  # rate over [t_k, t_k+1)
DELIVERED_RATE_COLUMN = "delivered_rate_ml_min"  # rate over (t_k-1, t_k]


class CsvFormatError(ValueError):
    """The CSV input does not have the expected columns or a value cannot be read."""


@dataclass(frozen=True)
class CsvReading:
    line: int
    time_min: float
    map_mmhg: float
    delivered_rate_ml_min: float


def iter_csv_readings(lines: Iterable[str]) -> Iterator[CsvReading]:
    """Yield one ``CsvReading`` per data row, lazily (so standard input streams as it arrives)."""
    rows = csv.reader(line for line in lines if line.strip() and not line.lstrip().startswith("#"))
    try:
        header = [name.strip() for name in next(rows)]
    except StopIteration:
        raise CsvFormatError("the CSV input is empty (expected a header with time_min,map_mmhg)") from None
    missing = [name for name in REQUIRED_COLUMNS if name not in header]
    if missing:
        raise CsvFormatError(
            f"the CSV header lacks {', '.join(missing)}; found {', '.join(header) or 'nothing'}"
        )
    i_time = header.index("time_min")
    i_map = header.index("map_mmhg")
    shift = DELIVERED_RATE_COLUMN not in header
    rate_column = APPLIED_RATE_COLUMN if shift else DELIVERED_RATE_COLUMN
    i_rate = header.index(rate_column) if rate_column in header else None
    previous_time = -math.inf
    applied_before = 0.0  # the applied-rate column's previous row
    for line_no, row in enumerate(rows, start=2):
        time_min = _number(row, i_time, "time_min", line_no)
        map_mmhg = _number(row, i_map, "map_mmhg", line_no)
        value = _number(row, i_rate, rate_column, line_no) if i_rate is not None else 0.0
        if value < 0:
            raise CsvFormatError(f"line {line_no}: {rate_column} is negative: {value}")
        if shift:
            rate, applied_before = applied_before, value
        else:
            rate = value
        if time_min <= previous_time:
            raise CsvFormatError(
                f"line {line_no}: time_min {time_min} does not increase (previous {previous_time})"
            )
        previous_time = time_min
        yield CsvReading(line_no, time_min, map_mmhg, rate)


def _number(row: list[str], index: int, name: str, line_no: int) -> float:
    try:
        value = float(row[index])
    except IndexError:
        raise CsvFormatError(f"line {line_no}: missing column {name}") from None
    except ValueError:
        raise CsvFormatError(f"line {line_no}: {name} is not a number: {row[index]!r}") from None
    if not math.isfinite(value):
        raise CsvFormatError(f"line {line_no}: {name} is not finite: {row[index]!r}")
    return value
