"""Training throughput on MultiTaskQuad-v0 at the shipped hyperparameters, per algorithm.

    python benchmarks/bench_training.py [--warmup 8000] [--steps 4000] [--repeats 3]
    python benchmarks/bench_training.py --algos sac tqc crossq

Unlike bench_updates.py (random transitions), this times real ``learn()`` calls on the
environment with the shipped yaml settings (4 envs, one gradient step per 2 env steps), so it
includes the simulator, the rollouts and the numerics of a trained representation. Each model
first learns ``--warmup`` steps (past learning_starts, so updates run); then the algorithms are
timed in turn, ``--steps`` env steps each, repeated; the median is reported with its ratio to
SAC. One torch thread. Every algorithm of the registry by default (``--algos`` picks some; SAC
is always timed, as the reference).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_repmt import algorithms
from sb3_repmt.zoo import model_settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--warmup", type=int, default=8_000)
    parser.add_argument("--steps", type=int, default=4_000)
    parser.add_argument("--repeats", type=int, default=3)
    names = algorithms.names()
    parser.add_argument("--algos", nargs="+", default=names, choices=names)
    args = parser.parse_args()
    th.set_num_threads(1)
    algos = ["sac", *[a for a in args.algos if a != "sac"]]
    models = {}
    for algo in algos:
        settings = model_settings(algo)
        spec = algorithms.get(algo)
        env = make_vec_env(
            "MultiTaskQuad-v0",
            n_envs=settings["n_envs"],
            seed=0,
            env_kwargs=settings["env_kwargs"],
            wrapper_class=spec.env_wrapper(),
        )
        model = spec.algorithm_class()(
            settings["policy"], env, seed=0, device="cpu", **settings["model_kwargs"]
        )
        model.learn(args.warmup)
        models[algo] = model
    times: dict[str, list[float]] = {algo: [] for algo in algos}
    updates: dict[str, list[int]] = {algo: [] for algo in algos}
    for _ in range(args.repeats):
        for algo, model in models.items():
            n_updates = model._n_updates
            start = time.perf_counter()
            model.learn(args.steps, reset_num_timesteps=False)
            times[algo].append(time.perf_counter() - start)
            updates[algo].append(model._n_updates - n_updates)
    base = statistics.median(times["sac"])
    print(f"{'algorithm':<10} {'env steps/s':>12} {'updates/s':>10} {'wall x SAC':>11}")
    for algo in algos:
        wall = statistics.median(times[algo])
        per_update = statistics.median(updates[algo]) / wall
        print(f"{algo:<10} {args.steps / wall:>12.0f} {per_update:>10.1f} {wall / base:>11.2f}")


if __name__ == "__main__":
    main()
