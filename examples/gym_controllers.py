"""Run a PI titration and the sRBF-MPC through ``rdss/FluidResuscitation-v0`` on the same seeds.

    .venv/bin/python -m examples.gym_controllers [--seeds 0 1 2] [--scenario 1] [--kind vpg|cohort]
                                               [--duration-min 180] [--json]

Prints each controller's episode return (the env's documented reward, summed) per seed; the same seed
gives both controllers the same patient, bleed and sensor noise. The sRBF-MPC runs on the shipped
UVAE-SSM with the paper's settings (no online fine-tuning here: the env is the plant only).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from models.gym_env import ENV_ID, MPCPolicy, split_observation


@dataclass
class PITitration:
    """A bedside-style PI titration on the latest measured MAP, with anti-windup by clamping.

    rate = kp * e + ki * integral(e dt), e = target - MAP, clipped to [0, u_max]; the integral only
    grows while the rate is not saturated in the same direction.
    """

    target_mmhg: float = 80.0
    kp: float = 4.0  # ml/min per mmHg
    ki: float = 2.0  # ml/min per mmHg*min
    u_max_ml_min: float = 100.0
    dt_min: float = 0.1
    history: int = 20

    def reset(self) -> None:
        self.integral = 0.0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        maps, _ = split_observation(obs, self.history)
        error = self.target_mmhg - float(maps[-1])
        raw = self.kp * error + self.ki * (self.integral + error * self.dt_min)
        pushing_past_max = raw >= self.u_max_ml_min and error > 0
        pushing_below_zero = raw <= 0.0 and error < 0
        if not (pushing_past_max or pushing_below_zero):  # anti-windup: no integration into a limit
            self.integral += error * self.dt_min
        rate = float(np.clip(self.kp * error + self.ki * self.integral, 0.0, self.u_max_ml_min))
        return np.array([rate], dtype=np.float32)


def episode_return(
    env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], seed: int, scenario: str
) -> dict:
    policy.reset()  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed, options={"scenario": scenario})
    total, steps, below, done = 0.0, 0, 0, False
    started = time.perf_counter()
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        total += float(reward)
        steps += 1
        below += info["map_true_mmhg"] < 60.0
        done = terminated or truncated
    return {
        "seed": seed,
        "patient_seed": info["patient_seed"],
        "return": round(total, 3),
        "steps": steps,
        "minutes_below_floor": round(below * 0.1, 1),
        "volume_ml": round(info["volume_ml"], 1),
        "final_map_mmhg": round(info["map_true_mmhg"], 2),
        "wall_s": round(time.perf_counter() - started, 2),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--scenario", default="1", help="the paper's scenario, 1-4")
    parser.add_argument("--kind", default="vpg", choices=["vpg", "cohort"])
    parser.add_argument("--duration-min", type=float, default=180.0)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)

    from models.control import make_controller
    from models.ssm.checkpoints import load_uvae_ssm

    env = gym.make(ENV_ID, kind=args.kind, duration_min=args.duration_min)
    model, card = load_uvae_ssm()
    policies = {
        "PI titration": PITitration(),
        "sRBF-MPC": MPCPolicy(make_controller("srbf", model)),
    }
    results = {
        name: [episode_return(env, policy, seed, args.scenario) for seed in args.seeds]
        for name, policy in policies.items()
    }
    report = {
        "env": ENV_ID,
        "scenario": args.scenario,
        "kind": args.kind,
        "duration_min": args.duration_min,
        "model_version": card.version,
        "results": results,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return report
    print(f"{ENV_ID}: scenario {args.scenario}, {args.kind} patients, control 30-{args.duration_min:g} min")
    print(f"{'controller':<14} {'seed':>4} {'return':>10} {'min<floor':>9} {'volume ml':>9} {'final MAP':>9}")
    for name, rows in results.items():
        for row in rows:
            print(
                f"{name:<14} {row['seed']:>4} {row['return']:>10.2f} {row['minutes_below_floor']:>9.1f}"
                f" {row['volume_ml']:>9.0f} {row['final_map_mmhg']:>9.1f}"
            )
        print(f"{name:<14} {'mean':>4} {np.mean([r['return'] for r in rows]):>10.2f}")
    return report


if __name__ == "__main__":
    main()
