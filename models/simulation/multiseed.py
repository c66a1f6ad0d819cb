"""The multi-seed closed-loop report: paired runs against PI titration and their statistics.

Design (docs/closed_loop.md, "Multi-seed protocol"): for every patient family, scenario and seed
``s`` in ``0..N-1`` one patient is drawn (``scenario_patient_seed(s, scenario)``) and every
controller, PI included, is run on that same patient (paired design). Per (family, scenario,
controller) the report gives the mean and sd over seeds of each metric and, for every controller but
PI, the paired difference "controller minus PI" per seed with a 95 % confidence interval from the t
distribution with N - 1 degrees of freedom. Jobs are (family, seed, scenario, controller); they are
independent, so they can run in a process pool; each job is a pure function of its spec, so the pool
gives the same numbers as a single process.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from scipy import stats

from models.simulation.engine import FineTuneSettings, run_closed_loop
from models.simulation.patients import make_scenario_patient
from models.simulation.report import run_metrics, scenario_patient_seed
from models.simulation.scenarios import get_scenario

if TYPE_CHECKING:
    from models.control import MPCController
    from models.ssm.bnssm import BNSSM
    from models.ssm.uvae_ssm import UVAESSM

REFERENCE_KIND = "pi"
# Metric key in the report -> (label for tables, unit)
REPORT_METRICS: dict[str, tuple[str, str]] = {
    "rmse": ("RMSE", "%"),
    "mdpe": ("MDPE", "%"),
    "mdape": ("MDAPE", "%"),
    "wobble": ("wobble", "%"),
    "time_to_target_min": ("to 75 mmHg", "min"),
    "overshoot_pct": ("overshoot", "%"),
    "max_map_mmhg": ("max MAP", "mmHg"),
    "infusion_ml": ("volume", "ml"),
    "b60": ("B60", "%"),
    "solve_ms": ("solve", "ms"),
}
PATIENT_FAMILIES = ("vpg", "cohort", "baroreflex")

JobProgress = Callable[[int, int], None]


@dataclass(frozen=True)
class JobSpec:
    """One closed-loop run of the multi-seed report."""

    family: str
    seed: int
    scenario: str
    controller: str  # kind: "pi" | "srbf" | "sq" | "q"
    cost_mode: str = "tracking"
    fine_tune: bool = True
    duration_min: float | None = None
    horizon_min: float = 2.0  # the MPCs' prediction horizon; sRBF-MPC uses 5 Gaussians per minute

    def controller_config(self) -> Any:
        from models.control import ControllerConfig

        steps = round(self.horizon_min / 0.1)
        return ControllerConfig(
            cost_mode=self.cost_mode, horizon=steps, n_basis=max(2, round(5 * self.horizon_min))
        )


@dataclass(frozen=True)
class JobOutcome:
    spec: JobSpec
    controller_name: str
    patient_seed: int
    metrics: dict[str, float]
    patient: dict[str, Any]
    # the run's fine-tunes: how many were tried, accepted, and which gate checks refused them
    fine_tunes: dict[str, Any] = field(default_factory=dict)


def fine_tune_tally(events: Sequence[Any]) -> dict[str, Any]:
    """``{"attempted", "accepted", "refused_by": {check: count}}`` of one run's fine-tune events."""
    refused: Counter[str] = Counter()
    for event in events:
        if not event.accepted:
            refused.update(event.failed_checks or ("other",))
    return {
        "attempted": len(events),
        "accepted": sum(1 for e in events if e.accepted),
        "refused_by": dict(sorted(refused.items())),
    }


def job_metrics(run: Any) -> dict[str, float]:
    """The report's metrics of one run (floats; NaN where undefined, e.g. target never reached)."""
    base = run_metrics(run)
    out = {key: float(base[key]) for key in REPORT_METRICS if key in base and key != "solve_ms"}
    out["solve_ms"] = float(base["solve_ms"][0])
    out["max_map_mmhg"] = float(np.max(run.map_true_mmhg[run.active]))
    return out


def execute_job(spec: JobSpec, uvae: UVAESSM, bnssm: BNSSM | None) -> JobOutcome:
    """Run one job in this process with the given models (the controller gets a fresh copy's state)."""
    from models.control import make_controller

    scenario = get_scenario(spec.scenario)
    if spec.duration_min is not None:
        scenario = scenario.shortened(spec.duration_min)
    patient_seed = scenario_patient_seed(spec.seed, scenario.name)
    patient = make_scenario_patient(scenario, spec.family, seed=patient_seed, bnssm=bnssm)
    controller = make_controller(spec.controller, uvae, spec.controller_config())
    # PI has no model to personalise: its runs skip the fine-tunes (they would change nothing).
    fine_tune = FineTuneSettings(enabled=spec.fine_tune and spec.controller != REFERENCE_KIND)
    # The engine is typed for the MPC; any controller with solve/reset/update_model/name runs in it.
    run = run_closed_loop(
        patient, cast("MPCController", controller), uvae, seed=spec.seed, fine_tune=fine_tune
    )
    return JobOutcome(
        spec, controller.name, patient_seed, job_metrics(run), run.patient, fine_tune_tally(run.fine_tunes)
    )


# --- process pool: each worker loads the checkpoints once ------------------------------------------
_WORKER_MODELS: dict[str, Any] = {}


def _init_worker(checkpoints: str | None, need_bnssm: bool) -> None:
    import torch

    from models.ssm.checkpoints import load_bnssm, load_uvae_ssm

    torch.set_num_threads(1)
    folder = Path(checkpoints) if checkpoints is not None else None
    _WORKER_MODELS["uvae"] = load_uvae_ssm(folder)[0]
    _WORKER_MODELS["bnssm"] = load_bnssm(folder)[0] if need_bnssm else None


def _worker_job(spec: JobSpec) -> JobOutcome:
    return execute_job(spec, _WORKER_MODELS["uvae"], _WORKER_MODELS["bnssm"])


def run_jobs(
    specs: Sequence[JobSpec],
    *,
    uvae: UVAESSM | None,
    bnssm: BNSSM | None,
    workers: int = 1,
    checkpoints: Path | None = None,
    progress: JobProgress | None = None,
) -> list[JobOutcome]:
    """Outcomes in the order of ``specs``; ``workers > 1`` uses a process pool (spawned workers)."""
    outcomes: list[JobOutcome] = []
    if workers <= 1:
        if uvae is None:
            raise ValueError("workers=1 needs the UVAE-SSM loaded in this process")
        for i, spec in enumerate(specs):
            outcomes.append(execute_job(spec, uvae, bnssm))
            if progress is not None:
                progress(i + 1, len(specs))
        return outcomes
    import multiprocessing

    need_bnssm = any(s.family == "vpg" for s in specs)
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),  # no forked torch/OpenMP state
        initializer=_init_worker,
        initargs=(str(checkpoints) if checkpoints is not None else None, need_bnssm),
    ) as pool:
        for i, outcome in enumerate(pool.map(_worker_job, specs)):
            outcomes.append(outcome)
            if progress is not None:
                progress(i + 1, len(specs))
    return outcomes


def plan_jobs(
    families: Sequence[str],
    scenarios: Sequence[str],
    controller_kinds: Sequence[str],
    n_seeds: int,
    *,
    cost_mode: str = "tracking",
    fine_tune: bool = True,
    duration_min: float | None = None,
    horizon_min: float = 2.0,
) -> list[JobSpec]:
    """Every (family, seed, scenario, controller) job; PI is always included, first."""
    kinds = [REFERENCE_KIND] + [k for k in controller_kinds if k != REFERENCE_KIND]
    return [
        JobSpec(family, seed, scenario, kind, cost_mode, fine_tune, duration_min, horizon_min)
        for family in families
        for seed in range(n_seeds)
        for scenario in scenarios
        for kind in kinds
    ]


# --- statistics -------------------------------------------------------------------------------------
def _finite(values: Sequence[float]) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    return arr[np.isfinite(arr)]


def mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample sd (ddof 1) over the finite values; sd None below two values."""
    arr = _finite(values)
    if arr.size == 0:
        return None, None
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def paired_difference(values: Sequence[float], reference: Sequence[float]) -> dict[str, Any]:
    """Mean of ``values - reference`` over the pairs where both are finite, with a t-based 95 % CI."""
    a = np.asarray(values, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    both = np.isfinite(a) & np.isfinite(b)
    d = a[both] - b[both]
    n = int(d.size)
    if n == 0:
        return {"diff": None, "ci95": None, "n": 0}
    mean = float(d.mean())
    if n < 2:
        return {"diff": mean, "ci95": None, "n": n}
    half = float(stats.t.ppf(0.975, n - 1)) * float(d.std(ddof=1)) / math.sqrt(n)
    return {"diff": mean, "ci95": [mean - half, mean + half], "n": n}


def _round(value: Any, digits: int = 3) -> Any:
    if value is None:
        return None
    if isinstance(value, list):
        return [_round(v, digits) for v in value]
    return round(float(value), digits)


def summarise(outcomes: Sequence[JobOutcome], digits: int = 3) -> dict[str, Any]:
    """``{family: {scenario: {controller: {"n", "seeds", "mean", "sd", "median", "per_seed", "paired_vs_pi",
    "paper"}}}}``."""
    from models.paper import paper_tables

    paper = paper_tables()["closed_loop"]["results"]
    # (family, scenario, controller name) -> seed -> metrics
    table: dict[tuple[str, str, str], dict[int, dict[str, float]]] = {}
    tallies: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    names: dict[str, str] = {}
    for o in outcomes:
        table.setdefault((o.spec.family, o.spec.scenario, o.controller_name), {})[o.spec.seed] = o.metrics
        tallies.setdefault((o.spec.family, o.spec.scenario, o.controller_name), []).append(o.fine_tunes)
        names[o.spec.controller] = o.controller_name
    reference_name = names.get(REFERENCE_KIND)
    out: dict[str, Any] = {}
    for (family, scenario, name), per_seed in table.items():
        seeds = sorted(per_seed)
        entry: dict[str, Any] = {
            "n": len(seeds),
            "seeds": seeds,
            "mean": {},
            "sd": {},
            "median": {},
            "n_finite": {},
            "per_seed": {},  # in the order of "seeds": other reports pair against these (e.g. fine-tune off)
        }
        for key in REPORT_METRICS:
            values = [per_seed[i][key] for i in seeds]
            m, s = mean_sd(values)
            entry["mean"][key], entry["sd"][key] = _round(m, digits), _round(s, digits)
            finite = _finite(values)
            entry["median"][key] = _round(float(np.median(finite)) if finite.size else None, digits)
            entry["per_seed"][key] = [_round(v, digits) if math.isfinite(v) else None for v in values]
            # e.g. time to target is NaN for a seed that never reached it: the mean is over the rest
            entry["n_finite"][key] = int(np.isfinite(np.asarray(values, dtype=np.float64)).sum())
        reference = table.get((family, scenario, reference_name or ""), {})
        if reference_name is not None and name != reference_name:
            paired: dict[str, Any] = {}
            for key in REPORT_METRICS:
                common = [i for i in seeds if i in reference]
                p = paired_difference([per_seed[i][key] for i in common], [reference[i][key] for i in common])
                paired[key] = {
                    "diff": _round(p["diff"], digits),
                    "ci95": _round(p["ci95"], digits),
                    "n": p["n"],
                }
            entry["paired_vs_pi"] = paired
        entry["paper"] = paper.get(scenario, {}).get(name)
        entry["fine_tunes"] = _sum_tallies(tallies.get((family, scenario, name), []))
        out.setdefault(family, {}).setdefault(scenario, {})[name] = entry
    return out


def _sum_tallies(tallies: Sequence[dict[str, Any]]) -> dict[str, Any]:
    refused: Counter[str] = Counter()
    for t in tallies:
        refused.update(t.get("refused_by", {}))
    return {
        "attempted": sum(int(t.get("attempted", 0)) for t in tallies),
        "accepted": sum(int(t.get("accepted", 0)) for t in tallies),
        "refused_by": dict(sorted(refused.items())),
    }


def fine_tune_line(scenarios: dict[str, Any]) -> str | None:
    """One family's fine-tunes over all scenarios and controllers, for the report (None if none ran)."""
    total = _sum_tallies(
        [e["fine_tunes"] for s in scenarios.values() for e in s.values() if "fine_tunes" in e]
    )
    if total["attempted"] == 0:
        return None
    refused = ", ".join(f"{check} {n}" for check, n in total["refused_by"].items()) or "none"
    return (
        f"Fine-tunes: {total['accepted']} of {total['attempted']} accepted by the gate; the refused ones "
        f"failed (a refusal may fail several checks): {refused}."
    )


# --- markdown ---------------------------------------------------------------------------------------
MARKDOWN_MEAN_COLUMNS = ("rmse", "mdape", "b60", "infusion_ml", "overshoot_pct", "time_to_target_min")
MARKDOWN_PAIRED_COLUMNS = ("rmse", "b60", "infusion_ml")


def _pm(mean: float | None, sd: float | None, digits: int) -> str:
    if mean is None:
        return "n/a"
    return f"{mean:.{digits}f}" + ("" if sd is None else f" ± {sd:.{digits}f}")


def _paired_text(p: dict[str, Any] | None, digits: int) -> str:
    if p is None or p["diff"] is None:
        return "n/a"
    ci = p["ci95"]
    text = f"{p['diff']:+.{digits}f}"
    return text if ci is None else f"{text} [{ci[0]:+.{digits}f}, {ci[1]:+.{digits}f}]"


def render_markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """Docs tables: per family, one row per (scenario, controller): mean ± sd, paired diff vs PI [CI95]."""
    digits = {"infusion_ml": 0, "b60": 1, "time_to_target_min": 1}
    lines: list[str] = []
    for family, scenarios in summary.items():
        lines.append(f"### Patients: {family}")
        lines.append("")
        lines.append(
            f"{meta.get('n_seeds')} seeds (0..{int(meta.get('n_seeds', 1)) - 1}), cost mode "
            f"{meta.get('cost_mode')}, fine-tuning {'on' if meta.get('fine_tune') else 'off'}, "
            f"{meta.get('duration_min')} min per run, MPC horizon {meta.get('horizon_min', 2.0)} min; "
            f"{meta.get('provenance', '')}; patients: "
            f"{meta.get('patient_generators', {}).get(family, family)}"
            + (
                f"; {meta['vpg_screen']['accepted']} of {meta['vpg_screen']['candidates']} raw draws "
                f"({meta['vpg_screen']['acceptance_pct']} %) pass the screen"
                if family == "vpg" and meta.get("vpg_screen")
                else ""
            )
        )
        lines.append("")
        head = ["scen.", "controller"]
        head += [f"{REPORT_METRICS[k][0]} {REPORT_METRICS[k][1]}" for k in MARKDOWN_MEAN_COLUMNS]
        head += [f"Δ{REPORT_METRICS[k][0]} vs PI [95 % CI]" for k in MARKDOWN_PAIRED_COLUMNS]
        head += ["paper RMSE / B60"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for scenario in sorted(scenarios):
            for name, entry in scenarios[scenario].items():
                row = [scenario, name]
                for k in MARKDOWN_MEAN_COLUMNS:
                    text = _pm(entry["mean"][k], entry["sd"][k], digits.get(k, 2))
                    if entry["n_finite"][k] < entry["n"]:
                        text += f" ({entry['n_finite'][k]}/{entry['n']} seeds)"
                    row.append(text)
                paired = entry.get("paired_vs_pi")
                row += [
                    "reference" if paired is None else _paired_text(paired[k], digits.get(k, 2))
                    for k in MARKDOWN_PAIRED_COLUMNS
                ]
                ref = entry.get("paper")
                row.append("–" if not ref else f"{ref['rmse']:.2f} / {ref['b60']:.1f}")
                lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        if (tuned := fine_tune_line(scenarios)) is not None:
            lines += [tuned, ""]
    return "\n".join(lines)
