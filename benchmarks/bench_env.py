"""Environment steps per second of MultiTaskQuad-v0, one process (one core).

    python benchmarks/bench_env.py [--steps 20000] [--repeats 5] [--render-markers]

Steps with small random actions (resets included, as in training), per action mode; prints the
median over repeats and each repeat. The policy is not timed: actions are drawn beforehand.
``--render-markers`` also times the default mode with the 101 render-only bodies in the world,
as every training env built by SB3's ``make_vec_env`` (``render_mode="rgb_array"``) had them
before they were placed at the first ``render()``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import sb3_repmt  # noqa: F401  (registers MultiTaskQuad-v0)
from multitask_quad.env import ACTION_MODES


def steps_per_second(action_mode: str, steps: int, seed: int, markers: bool = False) -> float:
    """Time ``steps`` env steps (with the resets they need) and return steps per second;
    ``markers``: with the render-only bodies in the world (placed as a render would)."""
    env = gym.make("MultiTaskQuad-v0", action_mode=action_mode)
    actions = np.random.default_rng(seed).uniform(-0.2, 0.2, (steps, 4)).astype(np.float32)
    env.reset(seed=seed)
    if markers:
        env.unwrapped._place_markers()  # as the first render() does
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()  # moves the markers, once placed, as every reset did before
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--render-markers", action="store_true")
    args = parser.parse_args()
    variants = [(mode, mode, False) for mode in ACTION_MODES]
    if args.render_markers:
        variants.append(("thrust_rates+markers", ACTION_MODES[0], True))
    results: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    for r in range(args.repeats):  # interleave the variants so machine noise hits all alike
        for name, mode, markers in variants:
            results[name].append(steps_per_second(mode, args.steps, seed=r, markers=markers))
    for mode, values in results.items():
        runs = ", ".join(f"{v:,.0f}" for v in values)
        print(f"{mode:<21} median {statistics.median(values):8,.0f} env steps/s   ({runs})")


if __name__ == "__main__":
    main()
