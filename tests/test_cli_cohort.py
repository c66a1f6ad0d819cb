"""`python -m models cohort ...` and `lumped ...`: outputs and clean failures on bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from typer.testing import CliRunner

from models.cli import app

runner = CliRunner()


def test_export_writes_csvs_and_a_data_card(tmp_path: Path) -> None:
    result = runner.invoke(app, ["cohort", "export", "--out", str(tmp_path), "--seed", "3", "--no-artefacts"])
    assert result.exit_code == 0, result.output
    csvs = sorted(tmp_path.glob("*.csv"))
    assert len(csvs) == 16 + 30
    with (tmp_path / "sheep-01.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == [
        "time_min",
        "map_mmhg",
        "infusion_ml_min",
        "hemorrhage_ml_min",
        "map_true_mmhg",
        "blood_volume_ml",
    ]
    assert len(rows) == 1 + 1801 and rows[-1][0] == "180.0"
    card = json.loads((tmp_path / "data_card.json").read_text())
    assert (
        card["seed"] == 3 and card["artefacts"] is False and card["generator_version"].startswith("cohort-")
    )
    assert len(card["cohorts"]["sheep-rafie"]["split"]["held_out"]) == 2
    assert "weight_kg" in card["cohorts"]["sheep-rafie"]["subjects"]["sheep-01"]["params"]
    assert "held_out" in (tmp_path / "data_card.md").read_text()


def test_validate_json_lists_facts() -> None:
    result = runner.invoke(app, ["cohort", "validate", "--json"])
    assert result.exit_code == 0, result.output
    facts = json.loads(result.stdout)
    assert len(facts) >= 7
    assert all(set(f) == {"fact", "value", "low", "high", "within", "source"} and f["within"] for f in facts)


def test_unwritable_folder_fails_cleanly(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = runner.invoke(app, ["cohort", "export", "--out", str(blocker / "sub")])
    assert result.exit_code == 2
    assert "cannot write" in result.stderr and "Traceback" not in result.output


def test_negative_seed_fails_cleanly() -> None:
    for command in (["cohort", "validate", "--seed", "-1"], ["lumped", "evaluate", "--seed", "-5"]):
        result = runner.invoke(app, command)
        assert result.exit_code == 2 and "non-negative" in result.stderr


def test_unknown_subject_fails_cleanly() -> None:
    result = runner.invoke(app, ["lumped", "evaluate", "--json", "--subject", "Subject9"])
    assert result.exit_code == 2 and "unknown subject 'Subject9'" in result.stderr


def test_lumped_evaluate_one_subject_json() -> None:
    result = runner.invoke(app, ["lumped", "evaluate", "--json", "--subject", "Subject2"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert list(payload["animal"]) == ["Subject2"] and list(payload["human"]) == ["Subject2"]
    assert payload["cohort"]["generator_version"].startswith("cohort-")
