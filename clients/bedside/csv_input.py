"""Readings from a CSV file or standard input, in the cohort export format.

The header must name ``time_min`` and ``map_mmhg``; ``infusion_ml_min`` (the rate that was running
during the interval that ended at the reading) is optional and taken as 0 when absent. Other
columns (``hemorrhage_ml_min``, ``map_true_mmhg``, ...) are ignored, so a cohort export streams as it is.
Blank lines and lines starting with ``#`` are skipped.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

REQUIRED_COLUMNS = ("time_min", "map_mmhg")
RATE_COLUMNS = ("infusion_ml_min", "delivered_rate_ml_min")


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
    i_rate = next((header.index(name) for name in RATE_COLUMNS if name in header), None)
    previous_time = -math.inf
    for line_no, row in enumerate(rows, start=2):
        time_min = _number(row, i_time, "time_min", line_no)
        map_mmhg = _number(row, i_map, "map_mmhg", line_no)
        rate = _number(row, i_rate, header[i_rate], line_no) if i_rate is not None else 0.0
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
