"""The physiology of one synthetic subject: ``PhysiologyPatient`` steps it one interval at a time.

Model, per subject (all volumes in ml, times in min):

* Volume kinetics after Bighamian, Reisner & Hahn (2016), two channels, each
  ``dV/dt = w - K (V - r)``, ``dr/dt = w / (1 + alpha)``: the infusion channel is driven by the
  infused rate minus urine, the hemorrhage channel by minus the bleeding rate.  In steady state
  ``1/(1+alpha)`` of a net input stays intravascular.  Both channels are discretised exactly by a
  zero-order hold (a forward-Euler version of this recursion oscillates).
* Fluid distribution slows when MAP is low (Hahn 2021: MAP 110 -> 60 mmHg cuts distribution ~75 %).
* Urine: clearance times the dilution of plasma by retained infusate, suppressed as blood volume falls.
* Relative blood volume ``b = 1 + (V_u + V_h) / V0`` is mapped to MAP by a compensated-then-decompensated
  logistic curve, followed by a first-order lag.
* True MAP = the lagged hemodynamic MAP + slow AR(1) physiological variation (0.5-1.5 mmHg, time
  constant 1-5 min): the variation is part of the state a model may follow, not measurement noise.
* Measurement (cohort-2, the revised observation model of PHYSIOLOGY.md): the 6-s MAP is a mean over
  6-10 beats, so beat-to-beat variability averages down to white noise of 0.3-0.8 mmHg (sheep) and
  0.2-0.5 mmHg (humans); plus rare flush (high) and sampling/damping (low) artefacts.

The parameters come from ``models.physiology.params``; ``docs/cohort.md`` documents them.
"""

from __future__ import annotations

import math

import numpy as np

DT_MIN = 0.1

# Artefacts: ~0.3 % of ICU MAP values are artefacts; an episode lasts a few samples.
ARTEFACT_SAMPLE_FRACTION = 0.003
ARTEFACT_MEAN_SAMPLES = 4.0


def _logistic(x: float) -> float:
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def static_map_mmhg(relative_blood_volume: float, params: dict[str, float]) -> float:
    """Steady-state MAP at relative blood volume ``b`` (1 = baseline), before the first-order lag.

    Compensated-then-decompensated logistic in the loss fraction ``1 - b``, anchored so that b = 1 gives
    the baseline MAP; volume above baseline raises MAP a little (``overload_gain_mmhg`` per unit b).
    """
    half, width, depth = params["loss_half"], params["loss_width"], params["map_depth_mmhg"]
    loss = 1.0 - relative_blood_volume
    fall = depth * (_logistic((loss - half) / width) - _logistic(-half / width))
    overload = params["overload_gain_mmhg"] * max(-loss, 0.0)
    return params["map_baseline_mmhg"] - fall + overload


def zoh_coefficients(k_per_min: float, alpha: float, dt_min: float) -> tuple[float, float, float]:
    """Exact zero-order-hold step of dV/dt = w - K (V - r), dr/dt = w / (1 + alpha).

    Returns (a, bv, br): V' = a V + (1 - a) r + bv w,  r' = r + br w.
    """
    a = math.exp(-k_per_min * dt_min)
    br = dt_min / (1.0 + alpha)
    bv = (1.0 - a) / k_per_min * alpha / (1.0 + alpha) + br
    return a, bv, br


class PhysiologyPatient:
    """Step-wise simulator of one subject (closed-loop use and cohort generation).

    ``step`` applies the given rates over one interval and returns the measured MAP at its end.
    The subject starts at baseline volume (no deficit) and baseline MAP.
    """

    def __init__(
        self, params: dict[str, float], *, seed: int, noise: bool = True, artefacts: bool = False
    ) -> None:
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self.params = dict(params)
        self.weight_kg = float(params["weight_kg"])
        self.noise = noise
        self.artefacts = artefacts
        self._rng = np.random.default_rng(seed)
        self._v0 = float(params["blood_volume_ml"])
        self._plasma_ml = self._v0 * params["plasma_fraction"]
        self._vu = 0.0  # blood-volume change from the infusion channel
        self._ru = 0.0
        self._vh = 0.0  # blood-volume change from the hemorrhage channel
        self._rh = 0.0
        self.urine_ml_min = 0.0
        self._volume_memory = 1.0  # slow memory of the relative blood volume (urine suppression)
        self.map_hemodynamic_mmhg = float(params["map_baseline_mmhg"])  # the lagged pressure curve
        self._ar_mmhg = 0.0  # slow physiological variation, part of the true state
        if noise:
            self._ar_mmhg = float(self._rng.normal(0.0, params["ar_sd_mmhg"]))
        self._artefact_left = 0
        self.last_was_artefact = False
        self._artefact_level = 0.0
        self._cached_dt = -1.0
        self._coefficients: tuple[float, ...] = ()
        self.map_mmhg = self._measure()

    @property
    def blood_volume_ml(self) -> float:
        return self._v0 + self._vu + self._vh

    @property
    def plasma_dilution(self) -> float:
        """Retained infusate per plasma volume: the dilution that drives urine (Hahn's (v1 - V1) / V1)."""
        return max(self._vu, 0.0) / self._plasma_ml

    @property
    def relative_blood_volume(self) -> float:
        return self.blood_volume_ml / self._v0

    def _coefficients_for(self, dt_min: float) -> tuple[float, ...]:
        if dt_min != self._cached_dt:
            p = self.params
            hem = zoh_coefficients(p["k_h_per_min"], p["alpha_h"], dt_min)
            lag = 1.0 - math.exp(-dt_min / p["lag_min"])
            ar = math.exp(-dt_min / p["ar_tau_min"])
            self._coefficients = (*hem, lag, ar, p["ar_sd_mmhg"] * math.sqrt(1.0 - ar * ar))
            self._cached_dt = dt_min
        return self._coefficients

    def step(self, infusion_ml_min: float, hemorrhage_ml_min: float = 0.0, dt_min: float = DT_MIN) -> float:
        """Advance one interval with the rates held constant; return the measured MAP at its end."""
        if not (infusion_ml_min >= 0.0 and hemorrhage_ml_min >= 0.0 and dt_min > 0.0):
            raise ValueError(
                f"rates must be non-negative and dt positive, got infusion={infusion_ml_min}, "
                f"hemorrhage={hemorrhage_ml_min}, dt={dt_min}"
            )
        p = self.params
        a_h, bv_h, br_h, lag, ar, ar_innovation = self._coefficients_for(dt_min)
        # Distribution slows at low MAP (Hahn 2021); the infusion channel's K depends on MAP, so
        # its exact ZOH coefficients are recomputed each step with the current MAP held.
        map_factor = min(max((self.map_hemodynamic_mmhg - 60.0) / 50.0, 0.0), 1.0)
        k_u = p["k_u_per_min"] * (1.0 - p["map_distribution_coupling"] * (1.0 - map_factor))
        a_u, bv_u, br_u = zoh_coefficients(k_u, p["alpha_u"], dt_min)
        b = self.relative_blood_volume
        memory_min = p.get("urine_memory_min", 0.0)
        if memory_min > 0.0:
            # Falls are remembered at once, recovery only slowly.
            self._volume_memory = min(
                b, self._volume_memory + (1.0 - math.exp(-dt_min / memory_min)) * (b - self._volume_memory)
            )
            b = self._volume_memory
        dilution = self.plasma_dilution
        suppression = _logistic((b - p["urine_b50"]) / p.get("urine_width", 0.015))
        self.urine_ml_min = p["clearance_ml_min"] * dilution * suppression
        w_u = infusion_ml_min - self.urine_ml_min
        self._vu, self._ru = a_u * self._vu + (1.0 - a_u) * self._ru + bv_u * w_u, self._ru + br_u * w_u
        w_h = -hemorrhage_ml_min
        self._vh, self._rh = a_h * self._vh + (1.0 - a_h) * self._rh + bv_h * w_h, self._rh + br_h * w_h
        target = static_map_mmhg(self.relative_blood_volume, p)
        self.map_hemodynamic_mmhg += lag * (target - self.map_hemodynamic_mmhg)
        if self.noise:
            self._ar_mmhg = ar * self._ar_mmhg + ar_innovation * float(self._rng.standard_normal())
        self.map_mmhg = self._measure()
        return self.map_mmhg

    @property
    def map_true_mmhg(self) -> float:
        """The true MAP: hemodynamic pressure plus the slow physiological variation (no sensor noise)."""
        return self.map_hemodynamic_mmhg + self._ar_mmhg

    def _measure(self) -> float:
        value = self.map_true_mmhg
        if self.noise:
            value += self.params["white_sd_mmhg"] * float(self._rng.standard_normal())
        if self.artefacts:
            value = self._apply_artefact(value)
        return value

    def _apply_artefact(self, value: float) -> float:
        self.last_was_artefact = False
        if self._artefact_left == 0:
            if self._rng.random() < ARTEFACT_SAMPLE_FRACTION / ARTEFACT_MEAN_SAMPLES:
                self._artefact_left = int(self._rng.integers(2, 7))
                if self._rng.random() < 0.5:  # flush: the transducer sees the pressure bag
                    self._artefact_level = float(self._rng.uniform(180.0, 300.0))
                else:  # blood sampling or a closed stopcock: a damped, near-zero reading
                    self._artefact_level = float(self._rng.uniform(0.0, 25.0))
            else:
                return value
        self._artefact_left -= 1
        self.last_was_artefact = True
        return max(self._artefact_level + float(self._rng.normal(0.0, 2.0)), 0.0)
