"""RepMT-SAC on a robot arm: pretrain on goals on one side, fine-tune on goals on the other.

    python examples/panda_reach.py                       # a few minutes on 2 cores
    python examples/panda_reach.py --pretrain-steps 300 --finetune-steps 200   # the API only

panda-gym's ``PandaReachDense-v3`` (``pip install "sb3-repmt[panda]"``): the task is the goal
position of the end effector. The env, its goal regions (``source``: y in [-0.15, -0.05],
``ood``: y in [0.05, 0.15]) and the fixed evaluation suites come from
:mod:`sb3_repmt.harness.panda_tasks`, the module of the benchmark
``benchmarks/panda_transfer.py``. The budgets here are a tenth
of the benchmark's or less, so the numbers printed are not the benchmark's results.
"""

from __future__ import annotations

import argparse
import time

import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_repmt import RepMTSAC, fine_tune
from sb3_repmt.harness import panda_tasks


def print_suite(label: str, metrics: dict[str, float]) -> None:
    """One line of a suite's success, return and final distance."""
    print(
        f"{label:<28} success {metrics['success_rate']:>4.0%}   return "
        f"{metrics['mean_return']:>7.2f}   final distance {metrics['mean_final_distance']:.3f} m",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pretrain-steps", type=int, default=3000)
    parser.add_argument("--finetune-steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    warmup = min(1000, args.pretrain_steps // 3)  # steps of random actions before the updates

    env = panda_tasks.make_env("source")  # {"state": 9 entries, "task": the goal, 3}
    model = RepMTSAC(
        "RepMTPolicy",
        Monitor(env),
        gamma=0.95,
        learning_rate=1e-3,
        batch_size=256,
        tau=0.05,
        learning_starts=warmup,
        policy_kwargs=env.policy_kwargs(net_arch=[256, 256]),
        seed=args.seed,
        device="cpu",
    )
    start = time.time()
    model.learn(args.pretrain_steps)
    print(
        f"pretrained on the source region for {args.pretrain_steps} steps "
        f"({time.time() - start:.0f} s)",
        flush=True,
    )

    evaluation_env = panda_tasks.make_env()
    source, ood = panda_tasks.suite_goals("source"), panda_tasks.suite_goals("ood")
    print_suite("source suite", panda_tasks.evaluate_suite(model, evaluation_env, source))
    print_suite("OOD suite, zero-shot", panda_tasks.evaluate_suite(model, evaluation_env, ood))

    # phi and mu stay as pretrained; the task heads w and the actor adapt to the new goals
    model.freeze_representation()
    start = time.time()
    fine_tune(
        model,
        Monitor(panda_tasks.make_env("ood")),
        args.finetune_steps,
        learning_starts=min(300, args.finetune_steps // 2),
    )
    print(
        f"fine-tuned on the OOD region for {args.finetune_steps} steps "
        f"({time.time() - start:.0f} s, phi and mu frozen)",
        flush=True,
    )
    print_suite("source suite", panda_tasks.evaluate_suite(model, evaluation_env, source))
    print_suite("OOD suite, fine-tuned", panda_tasks.evaluate_suite(model, evaluation_env, ood))


if __name__ == "__main__":
    main()
