"""Reading the cohort export format for the bedside program (clients.bedside.csv_input)."""

from __future__ import annotations

import pytest

from clients.bedside.csv_input import CsvFormatError, iter_csv_readings


def _read(text: str) -> list[tuple[float, float, float]]:
    return [
        (r.time_min, r.map_mmhg, r.delivered_rate_ml_min) for r in iter_csv_readings(text.splitlines(True))
    ]


def test_cohort_export_rate_is_shifted_to_the_rate_delivered_before_each_reading() -> None:
    text = (
        "time_min,map_mmhg,infusion_ml_min,hemorrhage_ml_min,map_true_mmhg\n"
        "0.0,90.0,0.0,50.0,90.1\n"
        "0.1,88.0,20.0,50.0,88.2\n"
        "0.2,86.5,35.0,0.0,86.4\n"
    )
    # Row k's infusion runs over [t_k, t_k+1): the reading at t_k+1 reports it as delivered.
    assert _read(text) == [(0.0, 90.0, 0.0), (0.1, 88.0, 0.0), (0.2, 86.5, 20.0)]


def test_delivered_rate_column_is_taken_as_it_is_and_comments_are_skipped() -> None:
    text = "# exported by a monitor\ntime_min,map_mmhg,delivered_rate_ml_min\n\n0.0,70,5\n0.1,71,6\n"
    assert _read(text) == [(0.0, 70.0, 5.0), (0.1, 71.0, 6.0)]


def test_missing_rate_column_means_no_infusion() -> None:
    assert _read("map_mmhg,time_min\n72.5,0.0\n") == [(0.0, 72.5, 0.0)]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("time,map\n0,70\n", "lacks time_min, map_mmhg"),
        ("time_min,map_mmhg\n0.0,abc\n", "line 2: map_mmhg is not a number"),
        ("time_min,map_mmhg\n0.0,nan\n", "not finite"),
        ("time_min,map_mmhg\n0.0\n", "missing column map_mmhg"),
        ("time_min,map_mmhg\n0.1,70\n0.1,71\n", "line 3: time_min 0.1 does not increase"),
        ("time_min,map_mmhg,infusion_ml_min\n0.0,70,-1\n", "negative"),
    ],
)
def test_bad_input_names_the_line_and_the_problem(text: str, message: str) -> None:
    with pytest.raises(CsvFormatError, match=message):
        _read(text)
