"""Stepping many simulated patients at once for the load generator.

``CohortBatch`` is ``models.physiology.patient.PhysiologyPatient`` (through
``models.simulation.patients.CohortScenarioPatient``: the same calibrated bleeds) written over numpy
arrays, one element per patient: the same volume kinetics, urine, pressure curve, lag, AR(1) variation
and white sensor noise, each patient drawing its noise from its own generator in the same order as the
scalar model (AR innovation, then measurement), so a batch step equals the scalar steps to rounding
(``tests/test_loadtest.py`` holds it to that). Any subset of patients can step at a time (``idx``):
each keeps its own step count. Artefacts are not modelled (the scenario patients have none).

``ScalarBatch`` steps any ``ScenarioPatient`` (VPG draws too) one by one behind the same interface.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from models.simulation.patients import CohortScenarioPatient, ScenarioPatient
from models.simulation.scenarios import DT_MIN, step_index

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

_NOISE_BLOCK = 128  # steps of noise drawn per patient at a time (two normals a step)


class PatientBatch(Protocol):
    """Patients stepped together; ``idx`` selects which (an index array into the batch)."""

    n: int
    control_start_min: FloatArray

    def reset(self) -> FloatArray:
        """Restart every patient at t = 0; returns the measured MAP of each."""
        ...

    def step(self, idx: IntArray, infusion_ml_min: FloatArray) -> FloatArray:
        """One interval for the patients ``idx`` under their rates; their measured MAP at its end."""
        ...

    def map_true_mmhg(self, idx: IntArray) -> FloatArray: ...


def _logistic(x: FloatArray) -> FloatArray:
    """The scalar model's overflow-free logistic, element-wise (same branch formulas)."""
    e = np.exp(-np.abs(x))
    return np.where(x >= 0.0, 1.0 / (1.0 + e), e / (1.0 + e))


class CohortBatch:
    """Cohort-generator scenario patients as arrays (see the module docstring)."""

    def __init__(self, patients: Sequence[CohortScenarioPatient]) -> None:
        if not patients:
            raise ValueError("need at least one patient")
        self.patients = list(patients)
        self.n = len(self.patients)
        templates = [p._template for p in self.patients]
        if any(t.artefacts or not t.noise for t in templates):
            raise ValueError("CohortBatch models noisy patients without artefacts only")

        def param(name: str, default: float | None = None) -> FloatArray:
            values = [t.params[name] if default is None else t.params.get(name, default) for t in templates]
            return np.asarray(values, dtype=np.float64)

        dt = DT_MIN
        self.k_u, self.alpha_u = param("k_u_per_min"), param("alpha_u")
        self.coupling = param("map_distribution_coupling")
        k_h, alpha_h = param("k_h_per_min"), param("alpha_h")
        self.a_h = np.exp(-k_h * dt)
        self.br_h = dt / (1.0 + alpha_h)
        self.bv_h = (1.0 - self.a_h) / k_h * alpha_h / (1.0 + alpha_h) + self.br_h
        self.lag = 1.0 - np.exp(-dt / param("lag_min"))
        self.ar = np.exp(-dt / param("ar_tau_min"))
        self.ar_innovation = param("ar_sd_mmhg") * np.sqrt(1.0 - self.ar * self.ar)
        self.white_sd = param("white_sd_mmhg")
        memory_min = param("urine_memory_min", 0.0)
        self.has_memory = memory_min > 0.0
        self.memory_gain = np.where(
            self.has_memory, 1.0 - np.exp(-dt / np.where(self.has_memory, memory_min, 1.0)), 0.0
        )
        self.v0 = param("blood_volume_ml")
        self.plasma_ml = self.v0 * param("plasma_fraction")
        self.urine_b50, self.urine_width = param("urine_b50"), param("urine_width", 0.015)
        self.clearance = param("clearance_ml_min")
        self.half, self.width = param("loss_half"), param("loss_width")
        self.depth, self.overload_gain = param("map_depth_mmhg"), param("overload_gain_mmhg")
        self.map_baseline = param("map_baseline_mmhg")
        self.logistic0 = _logistic(-self.half / self.width)
        self.control_start_min = np.asarray([p.scenario.control_start_min for p in self.patients])
        # Bleeds: per patient up to E events [start, end) on the step grid; the first active one counts.
        n_events = max(len(p.bleeds) for p in self.patients)
        self.bleed_start = np.full((n_events, self.n), -1, dtype=np.intp)
        self.bleed_end = np.full((n_events, self.n), -1, dtype=np.intp)
        self.bleed_rate = np.zeros((n_events, self.n))
        for i, p in enumerate(self.patients):
            for e, bleed in enumerate(p.bleeds):
                self.bleed_start[e, i] = step_index(bleed.event.start_min)
                self.bleed_end[e, i] = step_index(bleed.event.end_min)
                self.bleed_rate[e, i] = bleed.rate_ml_min
        self.reset()

    def reset(self) -> FloatArray:
        starts = [copy.deepcopy(p._template) for p in self.patients]
        self.vu = np.asarray([s._vu for s in starts], dtype=np.float64)
        self.ru = np.asarray([s._ru for s in starts], dtype=np.float64)
        self.vh = np.asarray([s._vh for s in starts], dtype=np.float64)
        self.rh = np.asarray([s._rh for s in starts], dtype=np.float64)
        self.volume_memory = np.asarray([s._volume_memory for s in starts], dtype=np.float64)
        self.map_hem = np.asarray([s.map_hemodynamic_mmhg for s in starts], dtype=np.float64)
        self.ar_mmhg = np.asarray([s._ar_mmhg for s in starts], dtype=np.float64)
        self.k = np.zeros(self.n, dtype=np.intp)
        self._rngs: list[np.random.Generator] = [s._rng for s in starts]
        self._noise = np.empty((self.n, _NOISE_BLOCK, 2))
        for i in range(self.n):
            self._noise[i] = self._rngs[i].standard_normal((_NOISE_BLOCK, 2))
        self._noise_pos = np.zeros(self.n, dtype=np.intp)
        return np.asarray([s.map_mmhg for s in starts], dtype=np.float64)

    def hemorrhage_ml_min(self, idx: IntArray) -> FloatArray:
        k = self.k[idx]
        rate = np.zeros(len(idx))
        for e in range(self.bleed_rate.shape[0] - 1, -1, -1):  # reversed: the first active event wins
            active = (self.bleed_start[e, idx] <= k) & (k < self.bleed_end[e, idx])
            rate = np.where(active, self.bleed_rate[e, idx], rate)
        return rate

    def _draw(self, idx: IntArray) -> tuple[FloatArray, FloatArray]:
        pos = self._noise_pos[idx]
        for j in np.flatnonzero(pos >= _NOISE_BLOCK):  # refill the few patients whose block ran out
            i = int(idx[j])
            self._noise[i] = self._rngs[i].standard_normal((_NOISE_BLOCK, 2))
            pos[j] = 0
        z = self._noise[idx, pos]
        self._noise_pos[idx] = pos + 1
        return z[:, 0], z[:, 1]

    def step(self, idx: IntArray, infusion_ml_min: FloatArray) -> FloatArray:
        infusion = np.asarray(infusion_ml_min, dtype=np.float64)
        if not (np.all(np.isfinite(infusion)) and np.all(infusion >= 0.0)):
            raise ValueError("infusion rates must be finite and >= 0 ml/min")
        hem = self.hemorrhage_ml_min(idx)
        dt = DT_MIN
        map_hem = self.map_hem[idx]
        map_factor = np.minimum(np.maximum((map_hem - 60.0) / 50.0, 0.0), 1.0)
        k_u = self.k_u[idx] * (1.0 - self.coupling[idx] * (1.0 - map_factor))
        a_u = np.exp(-k_u * dt)
        alpha_u = self.alpha_u[idx]
        br_u = dt / (1.0 + alpha_u)
        bv_u = (1.0 - a_u) / k_u * alpha_u / (1.0 + alpha_u) + br_u
        vu, ru, vh, rh, v0 = self.vu[idx], self.ru[idx], self.vh[idx], self.rh[idx], self.v0[idx]
        b = (v0 + vu + vh) / v0
        memory = self.volume_memory[idx]
        memory = np.where(
            self.has_memory[idx], np.minimum(b, memory + self.memory_gain[idx] * (b - memory)), memory
        )
        self.volume_memory[idx] = memory
        b = np.where(self.has_memory[idx], memory, b)
        dilution = np.maximum(vu, 0.0) / self.plasma_ml[idx]
        suppression = _logistic((b - self.urine_b50[idx]) / self.urine_width[idx])
        urine = self.clearance[idx] * dilution * suppression
        w_u = infusion - urine
        vu, ru = a_u * vu + (1.0 - a_u) * ru + bv_u * w_u, ru + br_u * w_u
        a_h, w_h = self.a_h[idx], -hem
        vh, rh = a_h * vh + (1.0 - a_h) * rh + self.bv_h[idx] * w_h, rh + self.br_h[idx] * w_h
        # static_map_mmhg of the new relative blood volume
        loss = 1.0 - (v0 + vu + vh) / v0
        fall = self.depth[idx] * (_logistic((loss - self.half[idx]) / self.width[idx]) - self.logistic0[idx])
        target = self.map_baseline[idx] - fall + self.overload_gain[idx] * np.maximum(-loss, 0.0)
        map_hem = map_hem + self.lag[idx] * (target - map_hem)
        z_ar, z_white = self._draw(idx)
        ar = self.ar[idx] * self.ar_mmhg[idx] + self.ar_innovation[idx] * z_ar
        self.vu[idx], self.ru[idx], self.vh[idx], self.rh[idx] = vu, ru, vh, rh
        self.map_hem[idx], self.ar_mmhg[idx] = map_hem, ar
        self.k[idx] += 1
        return map_hem + ar + self.white_sd[idx] * z_white

    def map_true_mmhg(self, idx: IntArray) -> FloatArray:
        return self.map_hem[idx] + self.ar_mmhg[idx]


class ScalarBatch:
    """Any scenario patients, stepped one at a time (VPG draws, or the reference for ``CohortBatch``)."""

    def __init__(self, patients: Sequence[ScenarioPatient]) -> None:
        if not patients:
            raise ValueError("need at least one patient")
        self.patients = list(patients)
        self.n = len(self.patients)
        self.control_start_min = np.asarray([p.scenario.control_start_min for p in self.patients])

    def reset(self) -> FloatArray:
        return np.asarray([p.reset() for p in self.patients], dtype=np.float64)

    def step(self, idx: IntArray, infusion_ml_min: FloatArray) -> FloatArray:
        rates = np.asarray(infusion_ml_min, dtype=np.float64)
        return np.asarray(
            [self.patients[int(i)].step(float(r)) for i, r in zip(idx, rates, strict=True)], dtype=np.float64
        )

    def map_true_mmhg(self, idx: IntArray) -> FloatArray:
        return np.asarray([self.patients[int(i)].map_true_mmhg for i in idx], dtype=np.float64)


def make_batch(patients: Sequence[Any]) -> PatientBatch:
    """``CohortBatch`` when every patient is a cohort scenario patient, else ``ScalarBatch``."""
    if all(isinstance(p, CohortScenarioPatient) for p in patients):
        return CohortBatch(patients)
    return ScalarBatch(patients)
