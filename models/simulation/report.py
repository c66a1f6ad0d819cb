"""The closed-loop report: scenarios x controllers, Table IV metrics and the Fig. 8 analogue.

Metrics (``models.metrics``, percent of the 80 mmHg target) are computed on the patient's noiseless MAP
over the readings at or after controller activation (t >= 30 min), as in the paper's Table IV note.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from models import metrics
from models.simulation.engine import ClosedLoopRun, FineTuneSettings, derive_seed, run_closed_loop
from models.simulation.patients import DEFAULT_SENSOR_NOISE_SD_MMHG, ScenarioPatient, make_scenario_patient
from models.simulation.scenarios import DT_MIN, get_scenario

if TYPE_CHECKING:
    from models.control import ControllerConfig, MPCController
    from models.ssm.bnssm import BNSSM
    from models.ssm.uvae_ssm import UVAESSM

# Table order: the PI reference, then Q-MPC, sQ-MPC, sRBF-MPC.
CONTROLLER_KINDS: dict[str, str] = {"pi": "PI", "q": "Q-MPC", "sq": "sQ-MPC", "srbf": "sRBF-MPC"}
TARGET_MMHG = 80.0
FLOOR_MMHG = 60.0
DEFAULT_SEED = 0

# (scenario, controller name, step, n_steps) -> None
ReportProgress = Callable[[str, str, int, int], None]


def scenario_patient_seed(seed: int, scenario: str) -> int:
    """The patient of ``scenario`` under run ``seed``: one draw per scenario, shared by all controllers."""
    return derive_seed(seed, *(ord(c) for c in scenario))


def run_metrics(
    run: ClosedLoopRun, target_mmhg: float = TARGET_MMHG, floor_mmhg: float = FLOOR_MMHG
) -> dict[str, Any]:
    """Table IV's columns plus Varvel-style figures for one run (noiseless MAP, t >= activation)."""
    mask = run.active
    map_on = run.map_true_mmhg[mask]
    start = run.control_start_min
    solve = run.solve_ms
    return {
        "rmse": metrics.rmse_pct(map_on, target_mmhg),
        "mae": metrics.mae_pct(map_on, target_mmhg),
        "mdape": metrics.mdape_pct(map_on, target_mmhg),
        "b60": metrics.b60_pct(run.map_true_mmhg, run.time_min, start_min=start, floor_mmhg=floor_mmhg),
        "infusion_ml": metrics.total_infusion_ml(run.infusion_ml_min[:-1], DT_MIN),
        "solve_ms": [float(solve.mean()), float(solve.std())] if solve.size else [0.0, 0.0],
        "mdpe": metrics.mdpe_pct(map_on, target_mmhg),
        "wobble": metrics.wobble_pct(map_on, target_mmhg),
        "time_to_target_min": metrics.time_to_target_min(
            run.map_true_mmhg, run.time_min, target_mmhg, start_min=start
        ),
        "overshoot_pct": metrics.overshoot_pct(run.map_true_mmhg, run.time_min, target_mmhg, start_min=start),
    }


def observed_bleeds(run: ClosedLoopRun) -> list[dict[str, float]]:
    """Per bleed: the requested rate and the net MAP fall rate the run actually showed (noiseless MAP).

    The net rate includes the patient's own response (compensation, refill, any infusion running).
    """
    scenario = get_scenario(run.scenario)
    out = []
    for event in scenario.hemorrhage:
        i0, i1 = round(event.start_min / DT_MIN), round(event.end_min / DT_MIN)
        if i1 >= run.time_min.size:
            continue
        fall = float(run.map_true_mmhg[i0] - run.map_true_mmhg[i1])
        out.append(
            {
                "start_min": event.start_min,
                "end_min": event.end_min,
                "requested_mmhg_per_min": event.rate_mmhg_per_min,
                "net_observed_mmhg_per_min": round(fall / event.duration_min, 3),
            }
        )
    return out


def floor_recovery(run: ClosedLoopRun, floor_mmhg: float = FLOOR_MMHG) -> dict[str, float | None]:
    """Split B60 into the unavoidable part and the rest.

    A patient below the floor at activation needs time to be lifted (no controller can beat u_max);
    ``recovery_min`` is the minutes from activation to the first MAP >= floor, and
    ``b60_after_recovery_pct`` is B60 counted over the samples after that (in percent of all samples
    after activation, so the two parts add up to B60).
    """
    mask = run.active
    map_on = run.map_true_mmhg[mask]
    above = np.flatnonzero(map_on >= floor_mmhg)
    if above.size == 0:
        return {"recovery_min": None, "b60_after_recovery_pct": None}
    first = int(above[0])
    return {
        "recovery_min": round(first * DT_MIN, 2),
        "b60_after_recovery_pct": round(float(100.0 * np.sum(map_on[first:] < floor_mmhg) / map_on.size), 3),
    }


def rounded(values: dict[str, Any], digits: int = 3) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, list):
            out[key] = [round(float(v), digits) for v in value]
        elif value is None or (isinstance(value, float) and not np.isfinite(value)):
            out[key] = None
        else:
            out[key] = round(float(value), digits)
    return out


@dataclass
class ScenarioResult:
    scenario: str
    patient_seed: int
    runs: dict[str, ClosedLoopRun]  # controller name -> run


def run_scenarios(
    scenarios: Iterable[str],
    controller_kinds: Iterable[str],
    *,
    patient_kind: str,
    seed: int,
    uvae: UVAESSM,
    bnssm: BNSSM | None = None,
    fine_tune: FineTuneSettings | None = None,
    sensor_noise_sd_mmhg: float = DEFAULT_SENSOR_NOISE_SD_MMHG,
    duration_min: float | None = None,
    progress: ReportProgress | None = None,
    config: ControllerConfig | None = None,
) -> list[ScenarioResult]:
    """Every (scenario, controller) run; within a scenario all controllers face the same patient draw.

    ``config`` (e.g. the cost mode) goes to every controller; PI runs skip the fine-tunes (no model).
    """
    from models.control import make_controller

    results = []
    kinds = list(controller_kinds)
    for name in scenarios:
        scenario = get_scenario(name)
        if duration_min is not None:
            scenario = scenario.shortened(duration_min)
        patient_seed = scenario_patient_seed(seed, scenario.name)
        runs: dict[str, ClosedLoopRun] = {}
        for kind in kinds:
            patient: ScenarioPatient = make_scenario_patient(
                scenario,
                patient_kind,
                seed=patient_seed,
                bnssm=bnssm,
                sensor_noise_sd_mmhg=sensor_noise_sd_mmhg,
            )
            controller = make_controller(kind, uvae, config)
            label = CONTROLLER_KINDS[kind]
            settings = FineTuneSettings(enabled=False) if kind == "pi" else fine_tune

            def report(step: int, n: int, _s: str = scenario.name, _c: str = label) -> None:
                if progress is not None:
                    progress(_s, _c, step, n)

            # The engine is typed for the MPC; any controller with solve/reset/update_model/name runs in it.
            runs[controller.name] = run_closed_loop(
                patient,
                cast("MPCController", controller),
                uvae,
                seed=seed,
                fine_tune=settings,
                progress=report,
            )
        results.append(ScenarioResult(scenario.name, patient_seed, runs))
    return results


COLOURS = {"PI": "tab:gray", "Q-MPC": "tab:blue", "sQ-MPC": "tab:orange", "sRBF-MPC": "tab:green"}


def plot_fig8(results: list[ScenarioResult], path: Path, *, provenance: str) -> Path:
    """Fig. 8 analogue: per scenario a MAP panel over an infusion panel, with the paper's markings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec, GridSpecFromSubplotSpec

    n = len(results)
    cols = 1 if n == 1 else 2
    rows = int(np.ceil(n / cols))
    fig = plt.figure(figsize=(8.0 * cols, 6.0 * rows))
    outer = GridSpec(rows, cols, figure=fig, hspace=0.35, wspace=0.18)
    for i, res in enumerate(results):
        inner = GridSpecFromSubplotSpec(2, 1, subplot_spec=outer[i], height_ratios=[2.0, 1.0], hspace=0.08)
        ax_map = fig.add_subplot(inner[0])
        ax_u = fig.add_subplot(inner[1], sharex=ax_map)
        scenario = get_scenario(res.scenario)
        any_run = next(iter(res.runs.values()))
        for ax in (ax_map, ax_u):
            for event in scenario.hemorrhage:
                ax.axvspan(event.start_min, event.end_min, color="red", alpha=0.12, lw=0)
            first_end = min(e.end_min for e in scenario.hemorrhage)
            ax.axvspan(first_end, any_run.control_start_min, color="gold", alpha=0.15, lw=0)
            ax.axvline(any_run.control_start_min, color="black", ls=":", lw=1.2)
            for t in any_run.fine_tune_times_min:
                ax.axvline(t, color="purple", ls="--", lw=1.0, alpha=0.8)
        for name, run in res.runs.items():
            colour = COLOURS.get(name)
            ax_map.plot(run.time_min, run.map_true_mmhg, color=colour, lw=1.3, label=name)
            ax_u.plot(
                run.time_min[:-1], run.infusion_ml_min[:-1], color=colour, lw=1.0, drawstyle="steps-post"
            )
        ax_map.axhline(TARGET_MMHG, color="gray", ls="--", lw=1.0, label="target 80")
        ax_map.axhline(FLOOR_MMHG, color="red", ls="--", lw=1.0, label="floor 60")
        ax_map.set_ylabel("MAP (mmHg)")
        ax_map.set_title(f"Scenario {res.scenario} ({_bleed_text(res.scenario)})", fontsize=10)
        ax_map.tick_params(labelbottom=False)
        ax_u.set_ylabel("infusion (ml/min)")
        ax_u.set_xlabel("time (min)")
        ax_u.set_xlim(0.0, float(any_run.time_min[-1]))
        if i == 0:
            ax_map.legend(loc="best", fontsize=8, ncol=2, framealpha=0.8)
    fig.suptitle(f"Closed-loop MAP regulation (Fig. 8 analogue). {provenance}", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _bleed_text(name: str) -> str:
    return ", ".join(
        f"{e.rate_mmhg_per_min:g} mmHg/min {e.start_min:g}-{e.end_min:g} min"
        for e in get_scenario(name).hemorrhage
    )
