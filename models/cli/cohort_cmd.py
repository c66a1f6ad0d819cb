"""`python -m models cohort ...`: export the synthetic cohorts and check them against published facts."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from models.cli.common import check_seed, fail, print_json, writable_dir
from models.physiology.cohort import (
    DEFAULT_SEED,
    DURATION_MIN,
    GENERATOR_VERSION,
    Cohort,
    SubjectRecord,
    make_human_cohort,
    make_sheep_cohort,
)
from models.physiology.noise_floor import noise_floor_scores
from models.physiology.params import HUMAN_DISTRIBUTIONS, PARAM_CORRELATIONS, SHEEP_DISTRIBUTIONS
from models.physiology.patient import DT_MIN

app = typer.Typer(help="Synthetic sheep and human cohorts: export them, validate them.", no_args_is_help=True)

CSV_COLUMNS = (
    "time_min",
    "map_mmhg",
    "infusion_ml_min",
    "hemorrhage_ml_min",
    "map_true_mmhg",
    "blood_volume_ml",
)
SeedOption = Annotated[int, typer.Option("--seed", help="Cohort seed (non-negative integer).")]


def _write_csv(record: SubjectRecord, path: Path) -> None:
    columns = [getattr(record, name) for name in CSV_COLUMNS]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for row in zip(*columns, strict=True):
            writer.writerow([f"{row[0]:.1f}", *(f"{value:.4f}" for value in row[1:])])


def _subject_card(record: SubjectRecord) -> dict[str, Any]:
    infused_ml = float(np.sum(record.infusion_ml_min[:-1]) * DT_MIN)
    bled_ml = float(np.sum(record.hemorrhage_ml_min[:-1]) * DT_MIN)
    n_artefacts = 0 if record.artefact_mask is None else int(record.artefact_mask.sum())
    floor = noise_floor_scores(record)
    return {
        "file": f"{record.subject_id}.csv",
        "species": record.species,
        "condition": record.condition,
        "weight_kg": round(record.weight_kg, 3),
        "infused_ml": round(infused_ml, 1),
        "bled_ml": round(bled_ml, 1),
        "artefact_samples": n_artefacts,
        "noise_floor_pct": {name: round(value, 3) for name, value in floor.items()},
        "params": {name: round(value, 6) for name, value in record.params.items()},
    }


def _distribution_card(specs: dict[str, tuple[str, float, float, float, float]]) -> dict[str, dict[str, Any]]:
    return {
        name: {"kind": kind, "centre": centre, "spread": spread, "low": low, "high": high}
        for name, (kind, centre, spread, low, high) in specs.items()
    }


OBSERVATION_MODEL = {
    "true_state": (
        "map_true_mmhg = lagged hemodynamic MAP + slow AR(1) physiological variation (SD ar_sd_mmhg "
        "0.5-1.5 sheep / 0.5-1.2 human, time constant ar_tau_min 1-5 min): part of the true state, not "
        "measurement noise"
    ),
    "measurement": (
        "map_mmhg = map_true_mmhg + white noise of SD white_sd_mmhg (the 6-s mean over 6-10 beats: "
        "0.3-0.8 mmHg sheep, 0.2-0.5 mmHg human)"
    ),
    "artefacts": (
        "episodes of 2-6 samples, ~0.3 % of samples, half flush (180-300 mmHg), half sampling / closed "
        "stopcock (0-25 mmHg); flagged in the data card's artefact count and excluded from scoring"
    ),
    "noise_floor": (
        "every error table states its noise floor: map_true_mmhg scored as a prediction of map_mmhg "
        "(models.physiology.noise_floor.noise_floor_scores)"
    ),
}


def data_card(cohorts: list[Cohort], *, noise: bool, artefacts: bool) -> dict[str, Any]:
    return {
        "generator_version": GENERATOR_VERSION,
        "seed": cohorts[0].seed,
        "noise": noise,
        "artefacts": artefacts,
        "dt_min": DT_MIN,
        "duration_min": DURATION_MIN,
        "columns": list(CSV_COLUMNS),
        "note": "synthetic data from models/physiology/; not the Rafie 2004 or Drobin & Hahn 1999 records",
        "observation_model": OBSERVATION_MODEL
        if noise
        else {"measurement": "noise off: map_mmhg = map_true_mmhg"},
        "distributions": {
            "sheep": _distribution_card(SHEEP_DISTRIBUTIONS),
            "human": _distribution_card(HUMAN_DISTRIBUTIONS),
            "correlations": [list(item) for item in PARAM_CORRELATIONS],
        },
        "cohorts": {
            cohort.name: {
                "split": cohort.split,
                "subjects": {record.subject_id: _subject_card(record) for record in cohort.subjects},
            }
            for cohort in cohorts
        },
    }


def data_card_markdown(card: dict[str, Any]) -> str:
    lines = [
        "# Synthetic cohort data card",
        "",
        f"- generator version: `{card['generator_version']}`",
        f"- seed: {card['seed']}; noise: {card['noise']}; artefacts: {card['artefacts']}",
        f"- sampling: every {card['dt_min']} min for {card['duration_min']:.0f} min; columns: {', '.join(card['columns'])}",
        f"- {card['note']}",
        "",
        "## Observation model",
        "",
        *(f"- **{key}**: {text}" for key, text in card["observation_model"].items()),
        "",
    ]
    for name, cohort in card["cohorts"].items():
        lines += [f"## {name}", ""]
        for split_name, ids in cohort["split"].items():
            lines.append(f"- **{split_name}** ({len(ids)}): {', '.join(ids)}")
        subjects = cohort["subjects"]
        param_names = list(next(iter(subjects.values()))["params"])
        lines += [
            "",
            "| subject | condition | infused ml | bled ml | artefact samples | noise floor RMSE / MDAPE % | "
            + " | ".join(param_names)
            + " |",
        ]
        lines.append("|" + "---|" * (6 + len(param_names)))
        for subject_id, entry in subjects.items():
            values = " | ".join(f"{entry['params'][p]:.4g}" for p in param_names)
            lines.append(
                f"| {subject_id} | {entry['condition']} | {entry['infused_ml']:.0f} | {entry['bled_ml']:.0f} | "
                f"{entry['artefact_samples']} | {entry['noise_floor_pct']['rmse']:.2f} / "
                f"{entry['noise_floor_pct']['mdape']:.2f} | {values} |"
            )
        lines.append("")
    lines += [
        "## Parameter distributions",
        "",
        "| species | parameter | kind | centre | spread | low | high |",
        "|---|---|---|---|---|---|---|",
    ]
    for species in ("sheep", "human"):
        for name, d in card["distributions"][species].items():
            lines.append(
                f"| {species} | {name} | {d['kind']} | {d['centre']} | {d['spread']} | {d['low']} | {d['high']} |"
            )
    lines += [
        "",
        "Correlations of the underlying standard normals: "
        + "; ".join(f"{a}-{b} {r}" for a, b, r in card["distributions"]["correlations"]),
        "",
    ]
    return "\n".join(lines)


@app.command("export")
def export(
    out: Annotated[Path, typer.Option("--out", help="Folder to write the CSV files and the data card into.")],
    seed: SeedOption = DEFAULT_SEED,
    no_noise: Annotated[
        bool, typer.Option("--no-noise", help="Record the noiseless MAP as measured.")
    ] = False,
    no_artefacts: Annotated[
        bool, typer.Option("--no-artefacts", help="Leave out flush/sampling artefacts.")
    ] = False,
) -> None:
    """Write every sheep and human session as CSV plus a data card (data_card.json, data_card.md)."""
    check_seed(seed)
    folder = writable_dir(out)
    noise, artefacts = not no_noise, not no_artefacts
    cohorts = [
        make_sheep_cohort(seed, noise=noise, artefacts=artefacts),
        make_human_cohort(seed, noise=noise, artefacts=artefacts),
    ]
    try:
        for cohort in cohorts:
            for record in cohort.subjects:
                _write_csv(record, folder / f"{record.subject_id}.csv")
        card = data_card(cohorts, noise=noise, artefacts=artefacts)
        (folder / "data_card.json").write_text(json.dumps(card, indent=2) + "\n")
        (folder / "data_card.md").write_text(data_card_markdown(card))
    except OSError as exc:
        fail(f"cannot write the cohort to {str(folder)!r}: {exc.strerror or exc}")
    n = sum(len(c.subjects) for c in cohorts)
    typer.echo(f"wrote {n} subjects and data_card.json/.md to {folder} ({GENERATOR_VERSION}, seed {seed})")


@app.command("validate")
def validate(
    as_json: Annotated[bool, typer.Option("--json", help="Print the facts as a JSON list.")] = False,
    seed: SeedOption = DEFAULT_SEED,
) -> None:
    """Measure the published calibration facts on the cohort; exit 1 if any falls outside its range."""
    from models.physiology.calibration import validate as measure

    check_seed(seed)
    facts = measure(seed)
    if as_json:
        print_json([fact.as_dict() for fact in facts])
    else:
        table = Table(title=f"Calibration facts ({GENERATOR_VERSION}, seed {seed}, noiseless physiology)")
        for column in ("fact", "value", "published range", "within", "source"):
            table.add_column(column, overflow="fold")
        for fact in facts:
            table.add_row(
                fact.fact,
                f"{fact.value:.3f}",
                f"{fact.low:.3f} - {fact.high:.3f}",
                "yes" if fact.within else "NO",
                fact.source,
            )
        Console(width=160).print(table)
    if not all(fact.within for fact in facts):
        raise typer.Exit(1)
