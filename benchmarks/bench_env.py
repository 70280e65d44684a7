"""Environment steps per second of MultiTaskQuad-v0, one process (one core).

    python benchmarks/bench_env.py [--steps 20000] [--repeats 5]

Steps with small random actions (resets included, as in training), per action mode; prints the
median over repeats and each repeat. The policy is not timed: actions are drawn beforehand.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import sb3_repmt  # noqa: F401  (registers MultiTaskQuad-v0)
from multitask_quad.env import ACTION_MODES


def steps_per_second(action_mode: str, steps: int, seed: int) -> float:
    """Time ``steps`` env steps (with the resets they need) and return steps per second."""
    env = gym.make("MultiTaskQuad-v0", action_mode=action_mode)
    actions = np.random.default_rng(seed).uniform(-0.2, 0.2, (steps, 4)).astype(np.float32)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    results: dict[str, list[float]] = {mode: [] for mode in ACTION_MODES}
    for r in range(args.repeats):  # interleave the modes so machine noise hits both alike
        for mode in ACTION_MODES:
            results[mode].append(steps_per_second(mode, args.steps, seed=r))
    for mode, values in results.items():
        runs = ", ".join(f"{v:,.0f}" for v in values)
        print(f"{mode:<14} median {statistics.median(values):8,.0f} env steps/s   ({runs})")


if __name__ == "__main__":
    main()
