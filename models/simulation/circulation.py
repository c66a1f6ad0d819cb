"""A third patient family of another structure: a lumped circulation with a baroreflex (sheep).

Neither the cohort generator (a logistic pressure-volume curve with a lag) nor the BNSSM (a learnt
latent model): MAP here comes out of a mechanistic loop (docs/closed_loop.md, "Baroreflex patients").

Volumes (ml): red cells ``V_rbc``, plasma ``V_p`` (blood ``V = V_rbc + V_p``), interstitium ``V_i``,
plasma protein ``M`` (relative to baseline). Circulation, quasi-steady on the 0.1-min grid (the
arterial time constant R C_a is ~1 s):

    stressed volume      V_s = V - V_u                          (V_u: unstressed volume, venous tone)
    Frank-Starling       SV  = SV_max (1 - exp(-P_v / P_sat)),  CO = HR SV
    arterial side        P_a = P_v + CO R,  V_a = C_a P_a
    venous side          P_v = (V_s - V_a) / C_v                (solved for P_v: monotone, Newton)

Baroreflex: the MAP sensed (first-order lag ``tau_sensor``) ``delay`` readings ago drives ``a = tanh((P_set - P_sensed) / width)``
(positive when pressure is low); heart rate, resistance and unstressed volume follow their targets
``HR0 (1 + g_hr a)``, ``R0 (1 + g_r a)``, ``V_u0 (1 - g_v a)`` through first-order lags.

Transcapillary filtration (plasma -> interstitium), Starling with protein dilution:

    J = K_f [(P_c - P_i) - (pi_p - pi_i)],  P_c = P_v + f_c (P_a - P_v),
    pi_p = pi_p0 M / (V_p / V_p0),  P_i = P_i0 + (V_i - V_i0) / C_i,

zero at baseline (``pi_i`` is set so), so infused crystalloid (into plasma) partly leaks out, and
after a bleed (whole blood at the current haematocrit, protein with the plasma) fluid refills the
plasma. Sensor: white Gaussian noise. Everything is drawn from the seed (``draw_circulation_params``).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from typing import Any

import numpy as np

from models.simulation.patients import CalibratedBleed, calibrate_bleed
from models.simulation.scenarios import DT_MIN, HemorrhageEvent, Scenario, get_scenario

GENERATOR_VERSION = "baroreflex-1.0.0"
SUBSTEPS = 4  # Euler substeps of the slow states per 0.1-min reading (fastest lag 0.4 min)

# name -> (low, high): uniform draws per seed, sheep ranges (docs/closed_loop.md lists the sources).
CIRCULATION_RANGES: dict[str, tuple[float, float]] = {
    "weight_kg": (35.0, 45.0),
    "blood_volume_ml_kg": (58.0, 66.0),  # ~62 ml/kg in sheep
    "haematocrit": (0.27, 0.35),
    "map_baseline_mmhg": (85.0, 105.0),
    "cvp_baseline_mmhg": (4.0, 8.0),
    "heart_rate_bpm": (90.0, 120.0),
    "cardiac_index_ml_min_kg": (90.0, 130.0),
    "stressed_fraction": (0.30, 0.36),  # stressed / total blood volume at baseline
    "arterial_compliance_ml_mmhg_kg": (0.02, 0.03),
    "sv_reserve": (1.4, 1.8),  # SV_max / SV0
    "capillary_fraction": (0.25, 0.35),  # f_c
    "filtration_ml_min_mmhg_kg": (0.02, 0.04),  # K_f per kg
    "plasma_oncotic_mmhg": (20.0, 26.0),
    "interstitial_compliance_ml_mmhg_kg": (8.0, 15.0),
    "interstitial_volume_ml_kg": (150.0, 200.0),
    "baro_width_mmhg": (30.0, 45.0),
    "baro_gain_hr": (0.3, 0.6),
    "baro_gain_resistance": (0.3, 0.5),
    "baro_gain_venous": (0.2, 0.3),
    "tau_sensor_min": (0.3, 0.5),  # receptor / central smoothing before the delay
    "tau_hr_min": (0.4, 0.8),
    "tau_resistance_min": (0.5, 1.0),
    "tau_venous_min": (1.0, 2.0),
    "sensor_noise_sd_mmhg": (0.4, 0.6),
}
BARO_DELAY_READINGS = (1, 3)  # 6-18 s between the baroreceptors and the effectors


def draw_circulation_params(seed: int) -> dict[str, float]:
    """One animal's parameters, uniform in ``CIRCULATION_RANGES``; a pure function of ``seed``."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBA60]))
    params = {name: float(rng.uniform(low, high)) for name, (low, high) in CIRCULATION_RANGES.items()}
    params["baro_delay_readings"] = float(rng.integers(BARO_DELAY_READINGS[0], BARO_DELAY_READINGS[1] + 1))
    return params


class BaroreflexCirculation:
    """The physiology; ``step(infusion, hemorrhage)`` advances one 0.1-min interval (noiseless)."""

    def __init__(self, params: dict[str, float]) -> None:
        p = self.params = dict(params)
        w = p["weight_kg"]
        self.v0 = w * p["blood_volume_ml_kg"]
        self.v_rbc = self.v0 * p["haematocrit"]
        self.v_p0 = self.v0 - self.v_rbc
        self.v_p = self.v_p0
        self.protein = 1.0
        self.v_i0 = w * p["interstitial_volume_ml_kg"]
        self.v_i = self.v_i0
        map0, cvp0 = p["map_baseline_mmhg"], p["cvp_baseline_mmhg"]
        co0 = w * p["cardiac_index_ml_min_kg"]
        self.hr0 = p["heart_rate_bpm"]
        self.sv_max = p["sv_reserve"] * co0 / self.hr0
        # Frank-Starling through the baseline point: SV(P_v0) = SV0.
        self.p_sat = cvp0 / -math.log(1.0 - 1.0 / p["sv_reserve"])
        self.r0 = (map0 - cvp0) / co0
        self.c_a = w * p["arterial_compliance_ml_mmhg_kg"]
        stressed0 = p["stressed_fraction"] * self.v0
        self.c_v = (stressed0 - self.c_a * map0) / cvp0
        self.v_u0 = self.v0 - stressed0
        self.k_f = w * p["filtration_ml_min_mmhg_kg"]
        self.c_i = w * p["interstitial_compliance_ml_mmhg_kg"]
        self.p_i0 = 0.0
        self.pi_p0 = p["plasma_oncotic_mmhg"]
        p_c0 = cvp0 + p["capillary_fraction"] * (map0 - cvp0)
        self.pi_i = self.pi_p0 - (p_c0 - self.p_i0)  # no net filtration at baseline
        self.set_point = map0
        self.hr, self.resistance, self.v_u = self.hr0, self.r0, self.v_u0
        self.p_v = cvp0
        self.map_mmhg = map0
        delay = int(p["baro_delay_readings"])
        self.sensed_mmhg = map0
        self._sensed: deque[float] = deque([map0] * (delay + 1), maxlen=delay + 1)
        self.filtration_ml_min = 0.0

    @property
    def blood_volume_ml(self) -> float:
        return self.v_rbc + self.v_p

    def _solve_pressures(self) -> None:
        """P_v from C_v P_v + C_a (P_v + HR SV(P_v) R) = V_s (increasing in P_v; Newton, then clip)."""
        v_s = self.blood_volume_ml - self.v_u
        hr_r = self.hr * self.resistance
        x = max(self.p_v, 1e-3)
        for _ in range(30):
            e = math.exp(-x / self.p_sat)
            f = self.c_v * x + self.c_a * (x + hr_r * self.sv_max * (1.0 - e)) - v_s
            df = self.c_v + self.c_a * (1.0 + hr_r * self.sv_max * e / self.p_sat)
            step = f / df
            x_new = x - step
            if x_new <= 0.0:
                x_new = 0.5 * x  # stay in P_v > 0 (an empty venous side only approaches zero)
            if abs(x_new - x) < 1e-9:
                x = x_new
                break
            x = x_new
        self.p_v = x
        self.map_mmhg = x + self.hr * self.sv_max * (1.0 - math.exp(-x / self.p_sat)) * self.resistance

    def step(self, infusion_ml_min: float, hemorrhage_ml_min: float) -> float:
        p = self.params
        h = DT_MIN / SUBSTEPS
        self.sensed_mmhg += (1.0 - math.exp(-DT_MIN / p["tau_sensor_min"])) * (
            self.map_mmhg - self.sensed_mmhg
        )
        self._sensed.append(self.sensed_mmhg)
        a = math.tanh((self.set_point - self._sensed[0]) / p["baro_width_mmhg"])
        hr_target = self.hr0 * (1.0 + p["baro_gain_hr"] * a)
        r_target = self.r0 * (1.0 + p["baro_gain_resistance"] * a)
        vu_target = self.v_u0 * (1.0 - p["baro_gain_venous"] * a)
        for _ in range(SUBSTEPS):
            self.hr += h / p["tau_hr_min"] * (hr_target - self.hr)
            self.resistance += h / p["tau_resistance_min"] * (r_target - self.resistance)
            self.v_u += h / p["tau_venous_min"] * (vu_target - self.v_u)
            p_c = self.p_v + p["capillary_fraction"] * (self.map_mmhg - self.p_v)
            pi_p = self.pi_p0 * self.protein / (self.v_p / self.v_p0)
            p_i = self.p_i0 + (self.v_i - self.v_i0) / self.c_i
            filtration = self.k_f * ((p_c - p_i) - (pi_p - self.pi_i))
            haematocrit = self.v_rbc / self.blood_volume_ml
            plasma_loss = hemorrhage_ml_min * (1.0 - haematocrit)
            self.protein -= h * plasma_loss / self.v_p * self.protein
            self.v_rbc -= h * hemorrhage_ml_min * haematocrit
            self.v_p += h * (infusion_ml_min - plasma_loss - filtration)
            self.v_i += h * filtration
            self.v_p = max(self.v_p, 0.05 * self.v_p0)
            self.filtration_ml_min = filtration
            self._solve_pressures()
        return self.map_mmhg


class BaroreflexScenarioPatient:
    """A baroreflex-circulation sheep bled in ml/min at rates calibrated to the scenario's MAP falls."""

    kind = "baroreflex"

    def __init__(self, params: dict[str, float], scenario: Scenario | str, *, seed: int) -> None:
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.params = dict(params)
        self.scenario = get_scenario(scenario)
        self.seed = seed
        self._template = BaroreflexCirculation(self.params)
        self.bleeds = tuple(self._calibrate(event) for event in self.scenario.hemorrhage)
        self._body = copy.deepcopy(self._template)
        self._rng = np.random.default_rng(seed)
        self._k = 0

    @classmethod
    def from_seed(cls, scenario: Scenario | str, *, seed: int) -> BaroreflexScenarioPatient:
        return cls(draw_circulation_params(seed), scenario, seed=seed)

    def _calibrate(self, event: HemorrhageEvent) -> CalibratedBleed:
        """As for the cohort patient: Brent's method on the simulated fall, from the untouched template;
        upper bracket half the blood volume over the event."""
        template = self._template
        return calibrate_bleed(
            event,
            lambda: copy.deepcopy(template),
            lambda body, rate: body.step(0.0, rate),
            lambda body: float(body.map_mmhg),
            0.5 * template.v0 / event.duration_min,
        )

    @property
    def time_min(self) -> float:
        return self._k * DT_MIN

    @property
    def map_true_mmhg(self) -> float:
        return float(self._body.map_mmhg)

    @property
    def body(self) -> BaroreflexCirculation:
        """The current physiology (volumes, heart rate, resistance) for checks and figures."""
        return self._body

    def hemorrhage_ml_min_at_step(self, k: int) -> float:
        for bleed in self.bleeds:
            if bleed.event.active_at_step(k):
                return bleed.rate_ml_min
        return 0.0

    def _measure(self) -> float:
        return self._body.map_mmhg + self.params["sensor_noise_sd_mmhg"] * float(self._rng.standard_normal())

    def reset(self) -> float:
        self._body = copy.deepcopy(self._template)
        self._rng = np.random.default_rng(self.seed)
        self._k = 0
        return self._measure()

    def step(self, infusion_ml_min: float, dt_min: float = DT_MIN) -> float:
        if abs(dt_min - DT_MIN) > 1e-12:
            raise ValueError(f"scenario patients step at dt = {DT_MIN} min only, got {dt_min}")
        rate = float(infusion_ml_min)
        if not math.isfinite(rate) or rate < 0.0:
            raise ValueError(f"infusion rate must be finite and >= 0 ml/min, got {infusion_ml_min}")
        self._body.step(rate, self.hemorrhage_ml_min_at_step(self._k))
        self._k += 1
        return self._measure()

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "generator": GENERATOR_VERSION,
            "seed": self.seed,
            "weight_kg": round(self.params["weight_kg"], 2),
            "blood_volume_ml": round(self._template.v0, 1),
            "baseline_map_mmhg": round(self._template.map_mmhg, 3),
            "sensor_noise_sd_mmhg": round(self.params["sensor_noise_sd_mmhg"], 3),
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
