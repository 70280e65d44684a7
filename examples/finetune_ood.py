"""Pretrain RepMT-SAC on the source tasks, freeze its representation, fine-tune on OOD tasks.

    python examples/finetune_ood.py --out demo_output                  # a few minutes on 2 cores
    python examples/finetune_ood.py --model demo_output/pretrained.zip  # skip pretraining
    python examples/finetune_ood.py --model demo_output/pretrained.zip --recipe trained_awac

Uses the shipped hyperparameters (sb3_repmt/hyperparams/repmt_sac*.yml) at a shorter budget,
prints source / in-distribution / OOD metrics before and after fine-tuning, and saves the models
and the OOD path plots (before and after) in ``--out``. By default phi and mu are frozen and only
the task heads w and the policy adapt (the paper's downstream phase, recipe ``frozen_awac``);
``--recipe trained_awac`` trains phi and mu too.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from multitask_quad import ENV_ID, plot_episodes
from sb3_repmt import RECIPES, RepMTSAC, evaluate
from sb3_repmt.zoo import model_settings


def print_table(rows: list[tuple[str, dict[str, float]]]) -> None:
    """One line per (label, metrics)."""
    header = f"{'':<22} {'reward':>18} {'success':>8} {'RMS err [m]':>11}"
    print(header)
    print("-" * len(header))
    for label, m in rows:
        print(
            f"{label:<22} {m['mean_reward']:>9.1f} +- {m['std_reward']:<6.1f} "
            f"{m['success_rate']:>8.0%} {m['mean_rms_error']:>11.3f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="demo_output")
    parser.add_argument("--pretrain-steps", type=int, default=30_000)
    parser.add_argument("--finetune-steps", type=int, default=5_000)
    parser.add_argument("--model", help="a pretrained RepMTSAC zip (skips pretraining)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    parser.add_argument(
        "--recipe",
        choices=list(RECIPES),
        default=None,
        help="fine-tuning recipe (default: the fine-tuning yaml's, frozen_awac)",
    )
    args = parser.parse_args()
    # One torch thread: the figures do not depend on the machine's core count, and networks
    # this small train as fast on one thread.
    th.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()

    if args.model:
        model = RepMTSAC.load(args.model)
        model.set_random_seed(args.seed)  # a loaded model's generators are not the saved ones
        print(f"loaded {args.model}")
    else:
        model = RepMTSAC.from_hyperparams(seed=args.seed)  # the shipped settings
        print(f"pretraining RepMT-SAC on the source tasks for {args.pretrain_steps} steps ...")
        model.learn(args.pretrain_steps, progress_bar=args.progress)
        model.save(out / "pretrained.zip")
        print(f"saved {out / 'pretrained.zip'} ({time.time() - start:.0f} s)")

    before, before_episodes = evaluate(model, ["source", "id", "ood"], return_episodes=True)

    ft = model_settings("repmt_sac", finetune=True)
    ood_env = make_vec_env(
        ENV_ID, n_envs=ft["n_envs"], seed=args.seed + 1, env_kwargs=ft["env_kwargs"]
    )
    recipe = RECIPES[args.recipe or ft["recipe"]]
    print(f"fine-tuning on OOD tasks for {args.finetune_steps} steps ({recipe.summary}) ...")
    model.fine_tune(
        ood_env,
        args.finetune_steps,
        recipe=recipe.name,
        learning_starts=ft["model_kwargs"].get("learning_starts"),
        progress_bar=args.progress,
    )
    model.save(out / "finetuned_ood.zip")
    after, after_episodes = evaluate(model, "ood", return_episodes=True)

    print_table(
        [
            ("source", before["source"]),
            ("in-distribution", before["id"]),
            ("OOD before fine-tuning", before["ood"]),
            ("OOD after fine-tuning", after["ood"]),
        ]
    )
    plot_episodes(before_episodes["ood"], out / "ood_before.png", title="OOD, before fine-tuning")
    plot_episodes(after_episodes["ood"], out / "ood_after.png", title="OOD, after fine-tuning")
    plot_episodes(before_episodes["source"], out / "source.png", title="Source tasks")
    print(f"plots and models in {out}/ (total {time.time() - start:.0f} s)")


if __name__ == "__main__":
    main()
