"""A Gymnasium environment over the scenario patients: ``rdss/FluidResuscitation-v0``.

Importing this module registers the id (``import models`` does not import it, nor gymnasium)::

    import gymnasium as gym
    import models.gym_env  # noqa: F401  (registers rdss/FluidResuscitation-v0)
    env = gym.make("rdss/FluidResuscitation-v0", kind="cohort")
    obs, info = env.reset(seed=3, options={"scenario": "2"})

Episode (the paper's closed-loop protocol, section IV): a patient from
``models.simulation.patients.make_scenario_patient`` (``kind`` "vpg": one BNSSM virtual patient;
"cohort": one cohort-generator subject the models never saw) bleeds by its scenario (1-4). The first
``control_start_min`` (30 min: bleed, then the pre-hospital pause) run inside ``reset`` with no
infusion, as in the protocol; the agent then sets the rate every 0.1 min until ``duration_min``
(180), when the episode is truncated (there is no terminal state).

Observation (float32, shape ``(2 * history,)``): the last ``history`` measured MAP readings in mmHg
(oldest first, clipped to [0, 400]) followed by the ``history`` rates that ran before each of them in
ml/min: with the default ``history=20`` exactly the UVAE-SSM encoder window an MPC solves on
(``y[k-19..k]``, ``u[k-20..k-1]``), so ``MPCPolicy`` below is a function of the observation alone.

Action (float32, shape ``(1,)``): the infusion rate in ml/min, clipped to [0, u_max].

Reward per 0.1-min step, on the patient's true (noise-free) MAP ``y`` after the step and the rate ``u``:
``-((y - target) / 10)^2 - 0.1 (u / u_max)^2 - 5 [y < floor]``: squared distance to the target in units
of 10 mmHg (the MPC's tracking term), a small fluid cost (its rate term), and a fixed penalty for every
step under the floor (what the chance constraint guards against). Higher is better; 0 is perfect.

Seeding: ``reset(seed=s)`` seeds ``np_random``, from which the patient's seed is drawn, so the same
seed gives the same patient, bleed and sensor noise whatever the policy: two controllers compared on
the same seeds face identical patients. ``options``: ``scenario`` ("1".."4"), ``kind``,
``duration_min`` (shorter episodes for tests), ``patient_seed`` (use this patient seed directly).
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from models.simulation.patients import ScenarioPatient, make_scenario_patient
from models.simulation.scenarios import DT_MIN, get_scenario, step_index

if TYPE_CHECKING:
    from models.control import MPCController
    from models.ssm.bnssm import BNSSM

ENV_ID = "rdss/FluidResuscitation-v0"
MAP_BOUNDS_MMHG = (0.0, 400.0)
KINDS = ("vpg", "cohort")
FLOOR_PENALTY = 5.0
RATE_COST = 0.1
TRACKING_SCALE_MMHG = 10.0


@cache
def _shipped_bnssm() -> BNSSM:
    # One load per process: every VPG episode draws its patient from the same shipped BNSSM.
    from models.ssm.checkpoints import load_bnssm

    model, _ = load_bnssm()
    return model


class FluidResuscitationEnv(gym.Env[np.ndarray, np.ndarray]):
    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium declares it a plain attribute)

    def __init__(
        self,
        scenario: str = "1",
        kind: str = "vpg",
        *,
        history: int = 20,
        target_mmhg: float = 80.0,
        floor_mmhg: float = 60.0,
        u_max_ml_min: float = 100.0,
        duration_min: float | None = None,
    ) -> None:
        super().__init__()
        _check_kind(kind)
        get_scenario(scenario)  # fail early on an unknown scenario
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        if not floor_mmhg < target_mmhg:
            raise ValueError("floor_mmhg must be below target_mmhg")
        if u_max_ml_min <= 0:
            raise ValueError("u_max_ml_min must be > 0")
        self.scenario_name, self.kind, self.history = str(scenario), kind, history
        self.target_mmhg, self.floor_mmhg, self.u_max_ml_min = target_mmhg, floor_mmhg, u_max_ml_min
        self.duration_min = duration_min
        low = np.concatenate([np.full(history, MAP_BOUNDS_MMHG[0]), np.zeros(history)]).astype(np.float32)
        high = np.concatenate([np.full(history, MAP_BOUNDS_MMHG[1]), np.full(history, u_max_ml_min)])
        self.observation_space = spaces.Box(low, high.astype(np.float32), dtype=np.float32)
        self.action_space = spaces.Box(0.0, np.float32(u_max_ml_min), shape=(1,), dtype=np.float32)
        self._patient: ScenarioPatient | None = None
        self._maps: list[float] = []
        self._rates: list[float] = []
        self._k = 0
        self._k_end = 0
        self._volume_ml = 0.0
        self._episode: tuple[str, str, int] = (self.scenario_name, kind, 0)

    # ------------------------------------------------------------------ gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        scenario = get_scenario(str(options.pop("scenario", self.scenario_name)))
        kind = str(options.pop("kind", self.kind))
        _check_kind(kind)
        duration = float(options.pop("duration_min", self.duration_min or scenario.duration_min))
        patient_seed = options.pop("patient_seed", None)
        if options:
            raise ValueError(f"unknown reset options: {', '.join(sorted(options))}")
        if patient_seed is None:
            patient_seed = int(self.np_random.integers(0, 2**31 - 1))
        k_on = step_index(scenario.control_start_min)
        if k_on < self.history or step_index(duration) <= k_on:
            raise ValueError("the episode must end after the control start, which must follow one history")
        bnssm = _shipped_bnssm() if kind == "vpg" else None
        self._patient = make_scenario_patient(scenario, kind, seed=int(patient_seed), bnssm=bnssm)
        self._maps = [self._patient.reset()]
        self._rates = []
        for _ in range(k_on):  # the protocol's uncontrolled part: bleed and pause, no infusion
            self._rates.append(0.0)
            self._maps.append(self._patient.step(0.0))
        self._k, self._k_end, self._volume_ml = k_on, step_index(duration), 0.0
        self._episode = (scenario.name, kind, int(patient_seed))
        info = self._info(*self._episode)
        return self._observation(), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._patient is None:
            raise RuntimeError("call reset() before step()")
        if self._k >= self._k_end:
            raise RuntimeError("the episode is over; call reset()")
        rate = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], 0.0, self.u_max_ml_min))
        if not np.isfinite(rate):
            raise ValueError(f"the action must be a finite rate, got {action!r}")
        self._rates.append(rate)
        self._maps.append(self._patient.step(rate))
        self._volume_ml += rate * DT_MIN
        self._k += 1
        true_map = float(self._patient.map_true_mmhg)
        reward = self.reward(true_map, rate)
        truncated = self._k >= self._k_end
        info = self._info(*self._episode)
        return self._observation(), reward, False, truncated, info

    # ------------------------------------------------------------------ pieces

    def reward(self, map_mmhg: float, rate_ml_min: float) -> float:
        tracking = ((map_mmhg - self.target_mmhg) / TRACKING_SCALE_MMHG) ** 2
        fluid = RATE_COST * (rate_ml_min / self.u_max_ml_min) ** 2
        below = FLOOR_PENALTY if map_mmhg < self.floor_mmhg else 0.0
        return float(-(tracking + fluid + below))

    def _observation(self) -> np.ndarray:
        maps = np.clip(np.asarray(self._maps[-self.history :]), *MAP_BOUNDS_MMHG)
        rates = np.asarray(self._rates[-self.history :])
        return np.concatenate([maps, rates]).astype(np.float32)

    def _info(self, scenario: str, kind: str, patient_seed: int) -> dict[str, Any]:
        assert self._patient is not None
        return {
            "time_min": self._k * DT_MIN,
            "map_measured_mmhg": float(self._maps[-1]),
            "map_true_mmhg": float(self._patient.map_true_mmhg),
            "volume_ml": self._volume_ml,
            "scenario": scenario,
            "kind": kind,
            "patient_seed": patient_seed,
        }


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")


def split_observation(obs: np.ndarray, history: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(MAP window, rate window) of an observation, as float64 arrays."""
    obs = np.asarray(obs, dtype=np.float64)
    return obs[:history].copy(), obs[history : 2 * history].copy()


class MPCPolicy:
    """An MPC controller (``models.control.make_controller``) as a policy on this env's observations."""

    def __init__(self, controller: MPCController, history: int = 20) -> None:
        self.controller, self.history = controller, history

    def reset(self) -> None:
        self.controller.reset()  # drop the warm start of the previous episode

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        maps, rates = split_observation(obs, self.history)
        result = self.controller.solve(maps, rates, float(rates[-1]))
        return np.array([result.rate_ml_min], dtype=np.float32)


gym.register(id=ENV_ID, entry_point="models.gym_env:FluidResuscitationEnv")
