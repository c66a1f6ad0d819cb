"""Sensitivity sweep of the tracking sRBF-MPC's weights on tuning seeds the reports never use.

    python benchmarks/tune_tracking.py --variants default,r0.1,tq5,rw1,rw8 --seeds 100,101,102 --json

Each variant changes settings of ``ControllerConfig`` (``r`` tracking_r, ``s`` tracking_s, ``tq``
terminal_q, ``conf`` confidence, ``tau`` reference_tau_min) or of the disturbance estimate (``rw`` its
random-walk sd, ml/min per reading; ``sy`` its measurement sd, mmHg; ``fit`` its window, readings; ``chg`` its change threshold, mmHg; ``rec`` its recovery threshold, mmHg);
``+`` joins several (``sy2+rw1``). Every variant and PI run on the same patients (cohort and baroreflex families, the chosen
scenarios, fine-tuning on for the MPC). The report's seeds are 0..9: tuning on seeds >= 100 keeps
the report's patients out of the choice. It measures and prints means per (family, scenario,
variant); nothing passes or fails.
"""

from __future__ import annotations

import itertools
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Annotated, Any

import numpy as np
import typer

app = typer.Typer(add_completion=False, help=__doc__)

_FIELDS = {
    "r": "tracking_r",
    "s": "tracking_s",
    "tq": "terminal_q",
    "conf": "confidence",
    "tau": "reference_tau_min",
    "ed": "estimate_disturbance",  # ed0: no disturbance estimate (d = 0)
    "up": "above_target_weight",  # up3: MAP above target weighs 3 x
}
# settings of the disturbance estimate (DisturbanceConfig), not of the controller
_DISTURBANCE_FIELDS = {
    "rw": "random_walk_sd_ml_min",
    "sy": "measurement_sd_mmhg",
    "fit": "fit_steps",
    "chg": "change_threshold_mmhg",
    "rec": "recovery_threshold_mmhg",  # rec2: a recovery restarts the fit at 2 mmHg above the prediction
}


def parse_variant(name: str) -> dict[str, float]:
    """``default`` -> {}; ``r0.1`` -> {"tracking_r": 0.1}; ``sy2+rw1`` -> both (``+`` joins settings)."""
    if name == "default":
        return {}
    out: dict[str, float] = {}
    known = {**_FIELDS, **_DISTURBANCE_FIELDS}
    for part in name.split("+"):
        for prefix in sorted(known, key=len, reverse=True):
            if part.startswith(prefix):
                try:
                    out[known[prefix]] = float(part[len(prefix) :])
                except ValueError:
                    break
                break
        else:
            raise typer.BadParameter(
                f"unknown variant {name!r}: use default or {'|'.join(known)} followed by a number, joined by +"
            )
        if known[prefix] not in out:
            raise typer.BadParameter(f"variant {name!r}: {part!r} needs a number after {prefix!r}")
    return out


def _job(args: tuple[str, str, str, int]) -> tuple[str, str, str, int, dict[str, float]]:
    variant, family, scenario, seed = args
    import torch

    from models.control import ControllerConfig, make_controller
    from models.control.disturbance import CONTROL_DISTURBANCE
    from models.simulation.engine import FineTuneSettings, run_closed_loop
    from models.simulation.multiseed import job_metrics
    from models.simulation.patients import make_scenario_patient
    from models.simulation.report import scenario_patient_seed
    from models.simulation.scenarios import get_scenario
    from models.ssm.checkpoints import load_uvae_ssm

    torch.set_num_threads(1)
    uvae, _ = load_uvae_ssm()
    sc = get_scenario(scenario)
    patient = make_scenario_patient(sc, family, seed=scenario_patient_seed(seed, sc.name))
    if variant == "pi":
        controller: Any = make_controller("pi", uvae, ControllerConfig())
        fine_tune = FineTuneSettings(enabled=False)
    else:
        overrides = parse_variant(variant)
        estimate: dict[str, Any] = {
            k: overrides.pop(k) for k in list(overrides) if k in _DISTURBANCE_FIELDS.values()
        }
        if "fit_steps" in estimate:
            estimate["fit_steps"] = int(estimate["fit_steps"])
        config: dict[str, Any] = dict(overrides)
        if "estimate_disturbance" in config:
            config["estimate_disturbance"] = bool(config["estimate_disturbance"])
        controller = make_controller("srbf", uvae, ControllerConfig(**config))
        if estimate:
            controller.disturbance_config = replace(CONTROL_DISTURBANCE, **estimate)
        fine_tune = FineTuneSettings(enabled=True)
    run = run_closed_loop(patient, controller, uvae, seed=seed, fine_tune=fine_tune)
    return variant, family, scenario, seed, job_metrics(run)


@app.command()
def main(
    variants: Annotated[
        str, typer.Option(help="comma-separated: default, r0.1, s0.1, tq5, conf0.8, rw8, ...")
    ] = ("default,r0.1,tq5,rw1,rw8"),
    seeds: Annotated[
        str, typer.Option(help="tuning seeds (keep them out of the report's 0..9)")
    ] = "100,101,102",
    scenarios: Annotated[str, typer.Option(help="comma-separated scenarios")] = "2,4",
    families: Annotated[str, typer.Option(help="comma-separated patient families")] = "cohort,baroreflex",
    workers: Annotated[int, typer.Option(help="processes")] = 2,
    as_json: Annotated[bool, typer.Option("--json", help="print the means as JSON")] = False,
) -> None:
    names = ["pi", *[v for v in variants.split(",") if v]]
    for name in names[1:]:
        parse_variant(name)
    seed_list = [int(s) for s in seeds.split(",")]
    if any(s < 10 for s in seed_list):
        raise typer.BadParameter("tuning seeds must be >= 10: seeds 0..9 are the report's patients")
    jobs = list(itertools.product(names, families.split(","), scenarios.split(","), seed_list))
    per_cell: dict[tuple[str, str, str], list[dict[str, float]]] = {}
    with ProcessPoolExecutor(workers) as pool:
        for variant, family, scenario, _seed, metrics in pool.map(_job, jobs):
            per_cell.setdefault((family, scenario, variant), []).append(metrics)
    keys = ("rmse", "mdpe", "overshoot_pct", "b60", "infusion_ml", "max_map_mmhg")
    means = {
        f"{f}|{sc}|{v}": {k: round(float(np.mean([m[k] for m in ms])), 3) for k in keys}
        for (f, sc, v), ms in sorted(per_cell.items())
    }
    if as_json:
        typer.echo(json.dumps({"seeds": seed_list, "means": means}, indent=2))
        return
    for cell, m in means.items():
        typer.echo(f"{cell:28s} " + " ".join(f"{k}={v:.2f}" for k, v in m.items()))


if __name__ == "__main__":
    app()
