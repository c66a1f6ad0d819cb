"""The closed-loop engine: scenario patient + controller (on the UVAE-SSM only) + fine-tuning schedule.

Timeline on the 0.1-min grid (paper section II-B-2): readings ``y[0..n]`` at ``t_k = k * dt``; the
rate ``u[k]`` runs over ``[t_k, t_k+1)``. Before ``control_start_min`` (30) the rate is zero
(hemorrhage 0-15 min, then the pre-hospital pause). From 30 min, at every reading the controller
gets the encoder window ``y[k-N+1..k]``, ``u[k-N..k-1]`` and its rate is applied to the patient
(receding horizon). At each fine-tune time (60/90/120/150 min), before that step's solve, the current
UVAE-SSM's transition network is fine-tuned on the latest 30 min of measured data; if the gate
accepts it, the controller's model is swapped via ``update_model``. Either way the event is recorded.
The controller never sees the patient's state, only the measured MAP and the rates it gave.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from models.simulation.patients import ScenarioPatient
from models.simulation.scenarios import DT_MIN, step_index

if TYPE_CHECKING:
    from models.control import ControlResult, MPCController
    from models.ssm.fine_tune import FineTuneResult
    from models.ssm.uvae_ssm import UVAESSM

FineTuner = Callable[..., "FineTuneResult"]
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class FineTuneSettings:
    """The paper's online personalisation: 12 epochs of Adam at lr 2e-4 on the latest 30 min."""

    enabled: bool = True
    epochs: int = 12
    lr: float = 2e-4
    holdback_fraction: float = 0.2


@dataclass
class FineTuneEvent:
    time_min: float
    step: int
    accepted: bool
    rmse_before_mmhg: float
    rmse_after_mmhg: float
    n_windows: int
    epochs_run: int
    reason: str
    duration_s: float
    gain_before_mmhg: float = float("nan")
    gain_after_mmhg: float = float("nan")
    gain_reference_mmhg: float = float("nan")
    failed_checks: tuple[str, ...] = ()  # the gate's checks that refused the update (FineTuneResult.checks)

    def as_dict(self) -> dict[str, Any]:
        def rounded(value: float) -> float | None:
            return round(value, 4) if np.isfinite(value) else None

        return {
            "gain_before_mmhg": rounded(self.gain_before_mmhg),
            "gain_after_mmhg": rounded(self.gain_after_mmhg),
            "gain_reference_mmhg": rounded(self.gain_reference_mmhg),
            "time_min": self.time_min,
            "accepted": self.accepted,
            "rmse_before_mmhg": rounded(self.rmse_before_mmhg),
            "rmse_after_mmhg": rounded(self.rmse_after_mmhg),
            "n_windows": self.n_windows,
            "epochs_run": self.epochs_run,
            "reason": self.reason,
            "duration_s": round(self.duration_s, 3),
            "failed_checks": list(self.failed_checks),
        }


@dataclass
class ClosedLoopRun:
    """Everything one closed-loop run produced. Arrays have one entry per reading ``t_0..t_n``;
    rates (infusion, hemorrhage) at index k apply over ``[t_k, t_k+1)``, so their last entry is 0."""

    scenario: str
    controller: str
    seed: int
    patient: dict[str, Any]
    control_start_min: float
    fine_tune_times_min: tuple[float, ...]
    time_min: np.ndarray
    map_measured_mmhg: np.ndarray
    map_true_mmhg: np.ndarray
    infusion_ml_min: np.ndarray
    hemorrhage_mmhg_per_min: np.ndarray
    hemorrhage_ml_min: np.ndarray  # NaN for the VPG patient (it has no blood volume)
    control_steps: np.ndarray  # reading index k of each solve
    control_results: list[ControlResult] = field(default_factory=list)
    fine_tunes: list[FineTuneEvent] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def active(self) -> np.ndarray:
        """Mask of readings at or after controller activation (the metrics' window)."""
        return self.time_min >= self.control_start_min - 1e-9

    @property
    def solve_ms(self) -> np.ndarray:
        return np.array([r.solve_ms for r in self.control_results], dtype=np.float64)


def derive_seed(*parts: int) -> int:
    """A reproducible 31-bit seed from integer parts (independent streams per scenario / event)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint32)[0] >> 1)


def _default_fine_tuner() -> FineTuner:
    from models.ssm.fine_tune import fine_tune_transition

    return fine_tune_transition


def run_closed_loop(
    patient: ScenarioPatient,
    controller: MPCController,
    model: UVAESSM,
    *,
    seed: int,
    fine_tune: FineTuneSettings | None = None,
    fine_tuner: FineTuner | None = None,
    progress: ProgressCallback | None = None,
) -> ClosedLoopRun:
    """Run one scenario to its end. ``model`` must be the model the controller was built with.

    ``seed`` feeds the fine-tunes only (the patient carries its own seed), so a run is a pure function
    of (patient, controller kind, model, seed).
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    settings = fine_tune or FineTuneSettings()
    scenario = patient.scenario
    n = step_index(scenario.duration_min)
    k_on = step_index(scenario.control_start_min)
    window = int(getattr(model, "window", 20))
    if k_on < window:
        raise ValueError(f"control must start after one encoder window ({window} readings)")
    ft_steps: dict[int, float] = {}
    if settings.enabled:
        ft_steps = {step_index(t): t for t in scenario.fine_tune_times_min if k_on < step_index(t) < n}
    ft_len = step_index(scenario.fine_tune_window_min)
    tuner = fine_tuner or (_default_fine_tuner() if ft_steps else None)
    history = max(int(getattr(controller, "history_length", window)), window)

    y = np.zeros(n + 1)
    y_true = np.zeros(n + 1)
    u = np.zeros(n + 1)
    bleed_mmhg = np.zeros(n + 1)
    bleed_ml = np.full(n + 1, np.nan)
    disturbance = np.zeros(n + 1)  # the controller's disturbance estimate at each reading
    results: list[ControlResult] = []
    steps: list[int] = []
    events: list[FineTuneEvent] = []

    started = time.perf_counter()
    y[0] = patient.reset()
    y_true[0] = patient.map_true_mmhg
    controller.reset()
    current = model
    for k in range(n):
        if k in ft_steps and tuner is not None:
            lo = max(k - ft_len, 0)
            t0 = time.perf_counter()
            # The latest 30 min as (reading, rate) pairs: rate u[j] ran over [t_j, t_j+1).
            outcome = tuner(
                current,
                y[lo:k].copy(),
                u[lo:k].copy(),
                epochs=settings.epochs,
                lr=settings.lr,
                holdback_fraction=settings.holdback_fraction,
                seed=derive_seed(seed, k),
                reference=model,
                # the controller's estimates, when it solved at every reading of the window (as the service)
                disturbance_ml_min=disturbance[lo:k].copy() if lo >= k_on else None,
            )
            events.append(
                FineTuneEvent(
                    time_min=ft_steps[k],
                    step=k,
                    accepted=bool(outcome.accepted),
                    rmse_before_mmhg=float(outcome.rmse_before_mmhg),
                    rmse_after_mmhg=float(outcome.rmse_after_mmhg),
                    n_windows=int(outcome.n_windows),
                    epochs_run=int(outcome.epochs_run),
                    reason=str(outcome.reason),
                    duration_s=time.perf_counter() - t0,
                    gain_before_mmhg=float(getattr(outcome, "gain_before_mmhg", float("nan"))),
                    gain_after_mmhg=float(getattr(outcome, "gain_after_mmhg", float("nan"))),
                    gain_reference_mmhg=float(getattr(outcome, "gain_reference_mmhg", float("nan"))),
                    failed_checks=tuple(
                        name
                        for name, check in (getattr(outcome, "checks", None) or {}).items()
                        if isinstance(check, dict) and check.get("passed") is False
                    ),
                )
            )
            if outcome.accepted:
                current = outcome.model
                controller.update_model(current)
        if k >= k_on:
            span = min(history, k)  # y[k-span+1..k] with u[k-span..k-1]
            result = controller.solve(y[k - span + 1 : k + 1].copy(), u[k - span : k].copy(), float(u[k - 1]))
            u[k] = result.rate_ml_min
            disturbance[k] = getattr(result, "disturbance_ml_min", 0.0)
            results.append(result)
            steps.append(k)
        bleed_mmhg[k] = scenario.hemorrhage_rate_mmhg_per_min(k)
        ml = patient.hemorrhage_ml_min_at_step(k)
        if ml is not None:
            bleed_ml[k] = ml
        y[k + 1] = patient.step(float(u[k]))
        y_true[k + 1] = patient.map_true_mmhg
        if progress is not None:
            progress(k + 1, n)
    if not np.isnan(bleed_ml[:-1]).all():
        bleed_ml[n] = 0.0

    return ClosedLoopRun(
        scenario=scenario.name,
        controller=controller.name,
        seed=seed,
        patient=patient.describe(),
        control_start_min=scenario.control_start_min,
        fine_tune_times_min=tuple(ft_steps.values()),
        time_min=np.arange(n + 1) * DT_MIN,
        map_measured_mmhg=y,
        map_true_mmhg=y_true,
        infusion_ml_min=u,
        hemorrhage_mmhg_per_min=bleed_mmhg,
        hemorrhage_ml_min=bleed_ml,
        control_steps=np.asarray(steps, dtype=np.int64),
        control_results=results,
        fine_tunes=events,
        wall_s=time.perf_counter() - started,
    )
