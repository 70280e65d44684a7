"""Frozen-representation fine-tuning variants on the toy point-mass task, a few seeds, minutes.

    python benchmarks/toy_adaptation.py [--seeds 3] [--pretrain-steps 3000] [--finetune-steps 3000]

RepMT-SAC is pretrained on the toy's three default goals (``tests/toy_envs.py``), then fine-tuned
with its representation frozen on two new goal sets: ``near`` (between the pretraining goals)
and ``far`` (corners outside them). Prints the mean return of 10 deterministic episodes (50 steps,
reward in (0, 1] per step) before and after each variant, per seed. The same fine-tuning options
as ``benchmarks/finetune_ablation.py`` on MultiTaskQuad: ``sac`` (the SAC actor step),
``awac_t01`` (the default: AWAC at temperature 0.1), ``fit_awac_t01`` (closed-form head fit first).
``--heads-see task+reference`` pretrains with the heads seeing the toy's ``reference`` (goal - p)
too and phi only the state (the default before task-only heads); by default phi sees state and
reference and the heads only the task (the goal).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from toy_envs import TOY_REPMT_KWARGS, PointMassTasks, toy_mean_return

from sb3_repmt import RepMTSAC

GOALS = {"near": [(0.5, -0.5), (0.0, 0.5)], "far": [(1.0, -1.0), (-1.0, -1.0)]}
HEAD_KEYS: dict[str, dict[str, tuple[str, ...]]] = {
    "task": dict(state_keys=("state", "reference"), task_keys=("task",)),
    "task+reference": dict(state_keys=("state",), task_keys=("task", "reference")),
}
VARIANTS: dict[str, dict[str, Any]] = {
    "sac": dict(actor_loss="sac", fit_heads=False),
    "awac_t01": dict(actor_loss="awac", awac_temperature=0.1, fit_heads=False),
    "fit_awac_t01": dict(actor_loss="awac", awac_temperature=0.1, fit_heads=True),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--pretrain-steps", type=int, default=3_000)
    parser.add_argument("--finetune-steps", type=int, default=3_000)
    parser.add_argument(
        "--heads-see", choices=sorted(HEAD_KEYS), default="task", help="what w and b see"
    )
    args = parser.parse_args()
    kwargs = dict(TOY_REPMT_KWARGS)
    kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], **HEAD_KEYS[args.heads_see]}
    th.set_num_threads(1)
    print(f"| goals | seed | before | {' | '.join(VARIANTS)} |")
    print("|---|---|---|" + "---|" * len(VARIANTS))
    with tempfile.TemporaryDirectory() as folder:
        for seed in range(args.seeds):
            model = RepMTSAC("RepMTPolicy", PointMassTasks(), seed=seed, **kwargs)
            model.learn(args.pretrain_steps)
            path = Path(folder) / f"pretrained_{seed}.zip"
            model.save(path)
            for name, goals in GOALS.items():
                cells = [f"{toy_mean_return(model, goals):.1f}"]
                for options in VARIANTS.values():
                    tuned = RepMTSAC.load(path, env=PointMassTasks(goals=goals))
                    tuned.fine_tune(
                        None, total_timesteps=args.finetune_steps, learning_starts=300, **options
                    )
                    cells.append(f"{toy_mean_return(tuned, goals):.1f}")
                print(f"| {name} | {seed} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
