"""Fine-tune a pretrained RepMT-SAC on out-of-distribution tasks, phi and mu frozen.

    python examples/finetune_ood.py --out demo_output              # about 6 minutes on 2 cores
    python examples/finetune_ood.py --seed 2                       # another committed model
    python examples/finetune_ood.py --recipe trained_awac          # phi and mu trained too
    python examples/finetune_ood.py --from-scratch                 # pretrain first (30k steps)
    python examples/finetune_ood.py --model path/to/pretrained.zip # your own model

By default the pretrained model is one of the five committed with the results
(``docs/results/phi_trained_250k/runs/repmt_sac_seed<k>/pretrained.zip``: 250,000 steps on the
source tasks at the shipped settings, seed k = ``--seed``, 0-4). It is evaluated zero-shot on
the source, in-distribution and OOD suites, fine-tuned on the OOD tasks at the paper's budget
(25,000 env steps, the fine-tuning yaml's envs, warm-up and recipe ``frozen_awac``: the task heads
w and the policy adapt, phi and mu stay frozen), and evaluated again, all as the protocol does
it (its seeds, two episodes per suite task). For a committed model the results page's numbers
of the same seed are printed beside, which this run repeats on the CPU type they were made on
(another CPU may round differently and end a few points apart).

``--from-scratch`` pretrains a new model first, at a demo budget (``--pretrain-steps``, 30,000
by default, about 10 minutes; the results use 250,000). Outputs in ``--out``: the models and the
OOD path plots before and after fine-tuning. Progress bars show when the output is a terminal.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from multitask_quad import ENV_ID, plot_episodes
from sb3_repmt import RECIPES, RepMTSAC
from sb3_repmt.harness.evaluation import evaluate_quad_suites
from sb3_repmt.zoo import model_settings

#: The committed pretrained models (seeds 0-4) and their protocol results.
COMMITTED = Path(__file__).resolve().parents[1] / "docs" / "results" / "phi_trained_250k" / "runs"
#: The protocol's fine-tuning: budget, seeds (as sb3-repmt reproduce seeds a run), episodes.
FINETUNE_STEPS = 25_000
FINETUNE_SEED_OFFSET, OOD_ENV_SEED_OFFSET = 2000, 1000
EPISODES_PER_TASK = 2
ROWS = (
    ("source", "source"),
    ("id", "in-distribution"),
    ("ood_before", "OOD before fine-tuning"),
    ("ood_after", "OOD after fine-tuning"),
)


def print_table(metrics: dict[str, dict[str, float]], page: dict[str, dict] | None) -> None:
    """One line per suite: reward, success and RMS error (and the results page's, if any)."""
    header = f"{'':<24} {'reward':>17} {'success':>8} {'RMS err [m]':>11}"
    if page is not None:
        header += f" | {'results page':>12} {'success':>7}"
    print(header)
    print("-" * len(header))
    for key, label in ROWS:
        m = metrics[key]
        line = (
            f"{label:<24} {m['mean_reward']:>8.1f} +- {m['std_reward']:<5.1f} "
            f"{m['success_rate']:>8.0%} {m['mean_rms_error']:>11.3f}"
        )
        if page is not None:
            line += f" | {page[key]['mean_reward']:>12.1f} {page[key]['success_rate']:>7.0%}"
        print(line)


def pretrained_model(args: argparse.Namespace, out: Path) -> tuple[RepMTSAC, dict | None]:
    """The model to fine-tune, and the results page's metrics of it when it is a committed one."""
    if args.from_scratch:
        model = RepMTSAC.from_hyperparams(seed=args.seed)  # the shipped settings
        print(f"pretraining RepMT-SAC on the source tasks for {args.pretrain_steps} steps ...")
        start = time.time()
        model.learn(args.pretrain_steps, progress_bar=args.progress)
        model.save(out / "pretrained.zip")
        print(f"saved {out / 'pretrained.zip'} ({time.time() - start:.0f} s)")
        return model, None
    if args.model:
        path, page = Path(args.model), None
    else:
        folder = COMMITTED / f"repmt_sac_seed{args.seed}"
        if not folder.is_dir():
            raise SystemExit(
                f"finetune_ood.py: error: no committed model of seed {args.seed} (seeds 0-4 are "
                "committed); give --model PATH or --from-scratch"
            )
        path, page = folder / "pretrained.zip", json.loads((folder / "metrics.json").read_text())
    print(f"loading {path}")
    return RepMTSAC.load(path, device="cpu"), page


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="demo_output")
    parser.add_argument("--seed", type=int, default=0, help="the committed model (0-4), seeds")
    parser.add_argument("--model", help="a pretrained RepMTSAC zip instead of a committed one")
    parser.add_argument("--from-scratch", action="store_true", help="pretrain a new model first")
    parser.add_argument("--pretrain-steps", type=int, default=30_000)
    parser.add_argument("--finetune-steps", type=int, default=FINETUNE_STEPS)
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=sys.stderr.isatty(),
        help="progress bars (default: when the output is a terminal)",
    )
    parser.add_argument(
        "--recipe",
        choices=list(RECIPES),
        default=None,
        help="fine-tuning recipe (default: the fine-tuning yaml's, frozen_awac)",
    )
    args = parser.parse_args()
    # One torch thread: the numbers do not depend on the machine's core count (the protocol's
    # setting), and networks this small train as fast on one thread.
    th.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    model, page = pretrained_model(args, out)

    before, before_episodes = evaluate_quad_suites(
        model, ["source", "id", "ood"], episodes_per_task=EPISODES_PER_TASK, return_episodes=True
    )
    ft = model_settings("repmt_sac", finetune=True)
    recipe = RECIPES[args.recipe or ft["recipe"]]
    if args.recipe not in (None, ft["recipe"]) or args.finetune_steps != FINETUNE_STEPS:
        page = None  # not what the results page ran
    model.set_random_seed(FINETUNE_SEED_OFFSET + args.seed)
    ood_env = make_vec_env(
        ENV_ID,
        n_envs=ft["n_envs"],
        seed=OOD_ENV_SEED_OFFSET + args.seed,
        env_kwargs=ft["env_kwargs"],
    )
    print(f"fine-tuning on OOD tasks for {args.finetune_steps} steps ({recipe.summary}) ...")
    model.fine_tune(
        ood_env,
        args.finetune_steps,
        recipe=recipe.name,
        learning_starts=ft["model_kwargs"].get("learning_starts"),
        progress_bar=args.progress,
    )
    model.save(out / "finetuned_ood.zip")
    after, after_episodes = evaluate_quad_suites(
        model, "ood", episodes_per_task=EPISODES_PER_TASK, return_episodes=True
    )
    metrics = {
        "source": before["source"],
        "id": before["id"],
        "ood_before": before["ood"],
        "ood_after": after["ood"],
    }
    print_table(metrics, page)
    plot_episodes(before_episodes["ood"], out / "ood_before.png", title="OOD, before fine-tuning")
    plot_episodes(after_episodes["ood"], out / "ood_after.png", title="OOD, after fine-tuning")
    plot_episodes(before_episodes["source"], out / "source.png", title="Source tasks")
    print(f"plots and models in {out}/ (total {time.time() - start:.0f} s)")


if __name__ == "__main__":
    main()
