"""The Gymnasium environment rdss/FluidResuscitation-v0 and the PI vs sRBF-MPC example."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from models.gym_env import ENV_ID, FluidResuscitationEnv

SHORT_MIN = 31.0  # control from 30 min: 10 steps per episode


def test_check_env_passes() -> None:
    env = FluidResuscitationEnv(duration_min=SHORT_MIN)
    check_env(env, skip_render_check=True)
    made = gym.make(ENV_ID, kind="cohort", duration_min=SHORT_MIN)
    check_env(made.unwrapped, skip_render_check=True)


def test_seeded_episodes_repeat_and_reward_is_the_documented_one() -> None:
    env = FluidResuscitationEnv(duration_min=SHORT_MIN)
    first, info = env.reset(seed=4, options={"scenario": "3"})
    assert first.dtype == np.float32 and first.shape == (40,) and env.observation_space.contains(first)
    assert info["time_min"] == pytest.approx(30.0) and info["scenario"] == "3"
    assert np.all(first[20:] == 0.0), "no infusion before the control start"
    again, _ = env.reset(seed=4, options={"scenario": "3"})
    np.testing.assert_array_equal(first, again)
    other, _ = env.reset(seed=5, options={"scenario": "3"})
    assert not np.array_equal(first, other)

    env.reset(seed=4, options={"scenario": "3"})
    steps, total = 0, 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.array([150.0], dtype=np.float32))  # clipped
        y = info["map_true_mmhg"]
        expected = -(((y - 80.0) / 10.0) ** 2) - 0.1 * 1.0**2 - (5.0 if y < 60.0 else 0.0)
        assert float(reward) == pytest.approx(expected)
        assert obs[-1] == 100.0 and not terminated
        steps, total = steps + 1, total + float(reward)
        if truncated:
            break
    assert steps == 10 and info["volume_ml"] == pytest.approx(100.0)
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.array([0.0], dtype=np.float32))


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="kind"):
        FluidResuscitationEnv(kind="human")
    with pytest.raises(KeyError, match="unknown scenario"):
        FluidResuscitationEnv(scenario="9")
    env = FluidResuscitationEnv(duration_min=SHORT_MIN)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"bleed": 3})
    with pytest.raises(RuntimeError, match="reset"):
        FluidResuscitationEnv().step(np.array([0.0], dtype=np.float32))


def test_importing_models_does_not_import_gymnasium() -> None:
    code = "import sys, models, models.cli; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_example_compares_pi_and_srbf_on_the_same_seeds() -> None:
    from examples.gym_controllers import main

    report = main(["--seeds", "0", "1", "--duration-min", "32", "--json"])
    pi, mpc = report["results"]["PI titration"], report["results"]["sRBF-MPC"]
    assert [r["seed"] for r in pi] == [r["seed"] for r in mpc] == [0, 1]
    assert [r["patient_seed"] for r in pi] == [r["patient_seed"] for r in mpc], "same patients"
    for row in pi + mpc:
        assert row["steps"] == 20 and np.isfinite(row["return"]) and row["return"] < 0.0
