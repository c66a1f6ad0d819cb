"""Scenario patients: a simulated patient plus its hemorrhage schedule, behind one small protocol.

Two implementations, neither of which knows anything about controllers (the load-test client drives
them step by step too):

* ``VPGScenarioPatient``: one BNSSM weight draw (``models.ssm.bnssm.VirtualPatient``). By default
  (``bleed="input"``) the bleed is the BNSSM's hemorrhage input in ml/min, calibrated per patient like
  the cohort patient's (below). With ``bleed="latent"`` it is injected the paper's way, as a
  perturbation of the latent state (paper section IV):
  after every model step ``x' = f(x, u)`` taken while a bleed is active, the state is moved down the
  MAP gradient by minimum-norm Newton steps ``x -= (MAP(x) - target) grad MAP(x) / |grad MAP(x)|^2``
  until ``MAP(x'') = MAP(x') - rate * dt`` (to 1e-6 mmHg; the nearest point if the decoder cannot go
  that low). The perturbed state is kept, so
  the model dynamics act on it afterwards (compensation, refill), as they would on a real loss.
  The injected fall per step is therefore the scenario's rate; the net fall also contains the
  model's own response to zero infusion.
* ``CohortScenarioPatient``: a cohort-generator subject (``models.physiology.patient.PhysiologyPatient``), which
  the models never saw, for the model-separation check. Its bleed is in ml/min: for each event, the
  constant rate that, from the subject's untouched baseline with no infusion, lowers the noiseless
  MAP by ``rate_mmhg_per_min * duration`` over the event (Brent's method on the simulated fall).

Measurements: the VPG is noiseless, so a white Gaussian sensor (``sensor_noise_sd_mmhg``) is added;
the cohort patient uses the cohort generator's own measurement model (white noise + slow AR(1)).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from scipy.optimize import brentq

from models.simulation.scenarios import DT_MIN, HemorrhageEvent, Scenario, get_scenario, step_index

if TYPE_CHECKING:
    from models.ssm.bnssm import BNSSM, VirtualPatient

DEFAULT_SENSOR_NOISE_SD_MMHG = 0.5  # the revised observation model (PHYSIOLOGY.md): 0.3-0.8 mmHg, sheep
# Sheep baselines (docs PHYSIOLOGY.md: 85-105 mmHg); the VPG's start window is drawn in this range.
VPG_BASELINE_RANGE_MMHG = (88.0, 98.0)
VPG_MAX_BLEED_ML_MIN = 300.0  # calibration bracket (the training bleeds run at up to ~70 ml/min)
_INJECTION_NEWTON_ITERS = 8
_INJECTION_TOL_MMHG = 1e-6


@runtime_checkable
class ScenarioPatient(Protocol):
    """A patient with its scenario's bleed schedule, stepped at ``DT_MIN`` by whoever drives it."""

    kind: str
    scenario: Scenario

    def reset(self) -> float:
        """Start (or restart, identically) at t = 0; returns the measured MAP at t = 0."""
        ...

    def step(self, infusion_ml_min: float, dt_min: float = DT_MIN) -> float:
        """Apply ``infusion_ml_min`` (and the scheduled bleed) over one interval; measured MAP at its end."""
        ...

    @property
    def time_min(self) -> float: ...

    @property
    def map_true_mmhg(self) -> float: ...

    def hemorrhage_ml_min_at_step(self, k: int) -> float | None:
        """The bleed in ml/min over interval k, or None where the patient has no volume (the VPG)."""
        ...

    def describe(self) -> dict[str, Any]:
        """JSON-ready facts about this patient (kind, seed, baseline, bleed calibration)."""
        ...


def _check_dt(dt_min: float) -> None:
    if abs(dt_min - DT_MIN) > 1e-12:
        raise ValueError(f"scenario patients step at dt = {DT_MIN} min only, got {dt_min}")


def _check_rate(infusion_ml_min: float) -> float:
    rate = float(infusion_ml_min)
    if not np.isfinite(rate) or rate < 0.0:
        raise ValueError(f"infusion rate must be finite and >= 0 ml/min, got {infusion_ml_min}")
    return rate


@dataclass
class InjectionRecord:
    """What one latent injection achieved (for the report and the tests)."""

    requested_drop_mmhg: float
    achieved_drop_mmhg: float


class VPGScenarioPatient:
    """One BNSSM virtual patient with the scenario's bleeds injected into its latent state."""

    kind = "vpg"

    def __init__(
        self,
        virtual_patient: VirtualPatient,
        scenario: Scenario | str,
        *,
        seed: int,
        window: int = 20,
        sensor_noise_sd_mmhg: float = DEFAULT_SENSOR_NOISE_SD_MMHG,
        baseline_map_mmhg: float | None = None,
        bleed: str = "input",
    ) -> None:
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if bleed not in ("input", "latent"):
            raise ValueError(f"bleed must be 'input' or 'latent', got {bleed!r}")
        self.bleed_mode = bleed
        self.bleeds: tuple[CalibratedBleed, ...] = ()
        self.vp = virtual_patient
        self.scenario = get_scenario(scenario)
        self.seed = seed
        self.window = window
        self.sensor_noise_sd_mmhg = sensor_noise_sd_mmhg
        self._baseline_override = baseline_map_mmhg
        self.baseline_map_mmhg = float("nan")
        self.injections: list[InjectionRecord] = []
        self._k = 0
        self._map_true = float("nan")
        self._rng = np.random.default_rng(seed)
        # Set by make_scenario_patient when the draw came from the plausible population (None: raw draw).
        self.screening: dict[str, Any] | None = None

    @property
    def time_min(self) -> float:
        return self._k * DT_MIN

    @property
    def map_true_mmhg(self) -> float:
        return self._map_true

    def _measure(self, map_true: float) -> float:
        return map_true + self.sensor_noise_sd_mmhg * float(self._rng.standard_normal())

    def reset(self) -> float:
        # A fresh generator on every reset makes a restarted patient repeat itself exactly.
        self._rng = np.random.default_rng(self.seed)
        low, high = VPG_BASELINE_RANGE_MMHG
        baseline = self._baseline_override
        if baseline is None:
            baseline = float(self._rng.uniform(low, high))
        self.baseline_map_mmhg = baseline
        # Pre-roll: a steady, noisy baseline with no infusion, as a monitor would show before the bleed.
        map_window = baseline + self.sensor_noise_sd_mmhg * self._rng.standard_normal(self.window)
        self._map_true = float(self.vp.reset(map_window, np.zeros(self.window)))
        self._k = 0
        self.injections = []
        if self.bleed_mode == "input":
            start = copy.deepcopy(self.vp)
            self.bleeds = tuple(
                calibrate_bleed(event, lambda: copy.deepcopy(start), _vp_step, _vp_map, VPG_MAX_BLEED_ML_MIN)
                for event in self.scenario.hemorrhage
            )
        return self._measure(self._map_true)

    def inject_drop(self, drop_mmhg: float) -> InjectionRecord:
        """Move the latent state down the MAP gradient until the decoded MAP is ``drop_mmhg`` lower.

        Minimum-norm Newton steps ``x -= (MAP(x) - target) g / |g|^2`` (each along the current
        gradient), so the state moves the least distance that produces the drop; the closest point
        found is kept if the decoder cannot go that low.
        """
        x = np.asarray(self.vp.state, dtype=np.float64).copy()
        map0 = float(self.vp.map_of(x))
        target = map0 - drop_mmhg
        best_x, best_err = x, abs(drop_mmhg)
        if drop_mmhg > 0.0:
            for _ in range(_INJECTION_NEWTON_ITERS):
                err = float(self.vp.map_of(x)) - target
                if abs(err) < best_err:
                    best_x, best_err = x, abs(err)
                if abs(err) < _INJECTION_TOL_MMHG:
                    break
                g = np.asarray(self.vp.map_gradient(x), dtype=np.float64)
                g_sq = float(g @ g)
                if not np.isfinite(g_sq) or g_sq < 1e-12:
                    break  # the decoder is flat here: no latent direction lowers MAP
                x = x - (err / g_sq) * g
            err = abs(float(self.vp.map_of(x)) - target)
            if err < best_err:
                best_x = x
            self.vp.state = best_x
        record = InjectionRecord(drop_mmhg, map0 - float(self.vp.map_of(best_x)))
        self.injections.append(record)
        return record

    def step(self, infusion_ml_min: float, dt_min: float = DT_MIN) -> float:
        _check_dt(dt_min)
        rate = _check_rate(infusion_ml_min)
        if self.bleed_mode == "input":
            self._map_true = float(self.vp.step(rate, self.hemorrhage_ml_min_at_step(self._k) or 0.0))
            self._k += 1
            return self._measure(self._map_true)
        fall_rate = self.scenario.hemorrhage_rate_mmhg_per_min(self._k, dt_min)
        self._map_true = float(self.vp.step(rate))
        if fall_rate > 0.0:
            self.inject_drop(fall_rate * dt_min)
            self._map_true = float(self.vp.map_of(self.vp.state))
        self._k += 1
        return self._measure(self._map_true)

    def hemorrhage_ml_min_at_step(self, k: int) -> float | None:
        """The bleed in ml/min (input mode), None in latent mode (the VPG then has no volume)."""
        if self.bleed_mode == "latent":
            return None
        return _bleed_at(self.bleeds, k)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "seed": self.seed,
            "baseline_map_mmhg": round(self.baseline_map_mmhg, 3),
            "sensor_noise_sd_mmhg": self.sensor_noise_sd_mmhg,
            "hemorrhage": [
                {"start_min": e.start_min, "end_min": e.end_min, "rate_mmhg_per_min": e.rate_mmhg_per_min}
                for e in self.scenario.hemorrhage
            ],
            "bleed": self.bleed_mode,
            "injection": (
                "BNSSM hemorrhage input in ml/min, calibrated per patient to the scenario's MAP fall"
                if self.bleed_mode == "input"
                else "latent Newton steps along -grad MAP, per-step drop rate*dt"
            ),
            "bleeds_ml_min": [round(b.rate_ml_min, 3) for b in self.bleeds],
            "screening": self.screening or "raw posterior draw (no plausibility screen)",
        }


@dataclass(frozen=True)
class CalibratedBleed:
    event: HemorrhageEvent
    rate_ml_min: float
    requested_fall_mmhg: float
    achieved_fall_mmhg: float  # from the untouched baseline, no infusion


def _vp_step(patient: Any, bleed_ml_min: float) -> float:
    return float(patient.step(0.0, bleed_ml_min))  # a virtual patient's MAP is noiseless


def _vp_map(patient: Any) -> float:
    return float(patient.map_of(patient.state))


def _bleed_at(bleeds: tuple[CalibratedBleed, ...], k: int) -> float:
    for bleed in bleeds:
        if bleed.event.active_at_step(k):
            return bleed.rate_ml_min
    return 0.0


def calibrate_bleed(
    event: HemorrhageEvent,
    fresh: Callable[[], Any],
    step: Callable[[Any, float], float],
    true_map: Callable[[Any], float],
    upper_ml_min: float,
) -> CalibratedBleed:
    """The constant ml/min over ``event`` that lowers the true MAP by the event's mmHg/min x duration,
    from a fresh copy of the patient at baseline with no infusion (Brent's method on the simulated fall)."""
    n_steps = step_index(event.end_min) - step_index(event.start_min)
    wanted = event.rate_mmhg_per_min * event.duration_min

    def fall(rate_ml_min: float) -> float:
        probe = fresh()
        start = true_map(probe)
        for _ in range(n_steps):
            step(probe, rate_ml_min)
        return start - true_map(probe)

    if wanted <= 0.0:
        return CalibratedBleed(event, 0.0, 0.0, 0.0)
    fall_high = fall(upper_ml_min)
    if fall_high <= wanted:
        return CalibratedBleed(event, upper_ml_min, wanted, fall_high)
    rate = float(brentq(lambda h: fall(h) - wanted, 0.0, upper_ml_min, xtol=1e-3))
    return CalibratedBleed(event, rate, wanted, fall(rate))


class CohortScenarioPatient:
    """A cohort-generator subject bled in ml/min at rates calibrated to the scenario's MAP falls."""

    kind = "cohort"

    def __init__(
        self,
        params: dict[str, float],
        scenario: Scenario | str,
        *,
        seed: int,
        artefacts: bool = False,
    ) -> None:
        from models.physiology.patient import PhysiologyPatient

        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.params = dict(params)
        self.scenario = get_scenario(scenario)
        self.seed = seed
        self._template = PhysiologyPatient(self.params, seed=seed, noise=True, artefacts=artefacts)
        self.bleeds = tuple(self._calibrate(event) for event in self.scenario.hemorrhage)
        self._patient = copy.deepcopy(self._template)
        self._k = 0

    def _calibrate(self, event: HemorrhageEvent) -> CalibratedBleed:
        from models.physiology.patient import PhysiologyPatient

        # on the noiseless physiology (the slow variation is part of the true MAP in cohort-2);
        # upper bracket: half the blood volume over the event, far beyond any protocol bleed
        quiet = PhysiologyPatient(self.params, seed=self.seed, noise=False)
        high = 0.5 * float(self._template.blood_volume_ml) / event.duration_min
        return calibrate_bleed(
            event,
            lambda: copy.deepcopy(quiet),
            lambda patient, rate: patient.step(0.0, rate, DT_MIN),
            lambda patient: float(patient.map_true_mmhg),
            high,
        )

    @property
    def weight_kg(self) -> float:
        return float(self._template.weight_kg)

    @property
    def time_min(self) -> float:
        return self._k * DT_MIN

    @property
    def map_true_mmhg(self) -> float:
        return float(self._patient.map_true_mmhg)

    @property
    def map_hemodynamic_mmhg(self) -> float:
        """The true MAP without the slow physiological variation (what the bleed calibration targets)."""
        return float(self._patient.map_hemodynamic_mmhg)

    def hemorrhage_ml_min_at_step(self, k: int) -> float:
        for bleed in self.bleeds:
            if bleed.event.active_at_step(k):
                return bleed.rate_ml_min
        return 0.0

    def reset(self) -> float:
        self._patient = copy.deepcopy(self._template)
        self._k = 0
        return float(self._patient.map_mmhg)  # the generator measures once at construction (t = 0)

    def step(self, infusion_ml_min: float, dt_min: float = DT_MIN) -> float:
        _check_dt(dt_min)
        rate = _check_rate(infusion_ml_min)
        measured = float(self._patient.step(rate, self.hemorrhage_ml_min_at_step(self._k), dt_min))
        self._k += 1
        return measured

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "seed": self.seed,
            "weight_kg": round(self.weight_kg, 2),
            "baseline_map_mmhg": round(float(self._template.map_true_mmhg), 3),
            "hemorrhage": [
                {
                    "start_min": b.event.start_min,
                    "end_min": b.event.end_min,
                    "rate_mmhg_per_min": b.event.rate_mmhg_per_min,
                    "rate_ml_min": round(b.rate_ml_min, 3),
                    "requested_fall_mmhg": round(b.requested_fall_mmhg, 3),
                    "achieved_fall_mmhg": round(b.achieved_fall_mmhg, 3),
                }
                for b in self.bleeds
            ],
        }


def make_scenario_patient(
    scenario: Scenario | str,
    kind: str = "vpg",
    *,
    seed: int,
    bnssm: BNSSM | None = None,
    species: str = "sheep",
    sensor_noise_sd_mmhg: float = DEFAULT_SENSOR_NOISE_SD_MMHG,
    vpg_bleed: str = "input",
    vpg_screen: bool = True,
) -> ScenarioPatient:
    """A scenario patient, independent of any controller; call ``reset()`` then ``step(rate)``.

    ``kind="vpg"`` draws one virtual patient from the BNSSM (``bnssm`` or the shipped checkpoint) with
    ``seed``; ``kind="cohort"`` draws one cohort-generator subject of ``species`` with ``seed``.
    ``vpg_bleed``: "input" (the BNSSM's hemorrhage input in ml/min) or "latent" (the paper's injection).
    ``vpg_screen``: draw from the plausible virtual population (``models.simulation.virtual_population``:
    candidates of the seed's stream are tried until one is stable at rest and responds to fluid); False
    gives the raw posterior draw, as before the screen existed.
    """
    scenario = get_scenario(scenario)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if kind == "vpg":
        from models.ssm.bnssm import VirtualPatientGenerator

        if bnssm is None:
            from models.ssm.checkpoints import load_bnssm

            bnssm, _ = load_bnssm()
        generator = VirtualPatientGenerator(bnssm)
        screening: dict[str, Any] | None = None
        if vpg_screen:
            from models.simulation.virtual_population import VirtualPopulationScreen

            screen = VirtualPopulationScreen(generator)
            screened = screen.draw(seed)
            vp = screened.patient
            screening = {
                "criteria": screen.describe_criteria(),
                "candidate_index": screened.candidate_index,
                "rejected": len(screened.rejected),
            }
        else:
            (vp,) = generator.draw(1, seed=seed)
        window = int(getattr(bnssm, "window", 20))
        patient = VPGScenarioPatient(
            vp, scenario, seed=seed, window=window, sensor_noise_sd_mmhg=sensor_noise_sd_mmhg, bleed=vpg_bleed
        )
        patient.screening = screening
        return patient
    if kind == "cohort":
        from models.physiology.params import draw_subject_params

        params = draw_subject_params(np.random.default_rng(seed), species)
        return CohortScenarioPatient(params, scenario, seed=seed)
    if kind == "baroreflex":  # a lumped circulation with a baroreflex (models.simulation.circulation)
        from models.simulation.circulation import BaroreflexScenarioPatient

        return BaroreflexScenarioPatient.from_seed(scenario, seed=seed)
    raise ValueError(f"unknown patient kind {kind!r}; use 'vpg', 'cohort' or 'baroreflex'")
