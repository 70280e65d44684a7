"""Fly a shipped reference controller on every evaluation suite and plot the paths.

    python examples/controller_demo.py --out demo_output
    python examples/controller_demo.py --controller planning --out demo_output

``cascaded`` (the default) reads only what a policy reads; ``planning`` plans from the whole
reference of the task. Prints success rate, reward and tracking error per task set and action
mode, and saves one path-versus-reference plot per task set.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from multitask_quad import (
    TASK_SETS,
    CascadedController,
    MultiTaskQuadEnv,
    PlanningController,
    evaluate_suite,
    plot_episodes,
)

CONTROLLERS = {"cascaded": CascadedController, "planning": PlanningController}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--out", default="demo_output", help="folder for the plots")
    parser.add_argument("--episodes-per-task", type=int, default=1)
    parser.add_argument("--controller", choices=sorted(CONTROLLERS), default="cascaded")
    args = parser.parse_args()
    out = Path(args.out)
    header = (
        f"{'action mode':<14} {'task set':<8} {'tasks':>5} {'success':>8} {'reward':>16} "
        f"{'RMS err [m]':>11}"
    )
    print(header)
    print("-" * len(header))
    for mode in ("thrust_rates", "thrust_torque"):
        env = MultiTaskQuadEnv(action_mode=mode)
        controller = CONTROLLERS[args.controller].for_env(env)
        for task_set in TASK_SETS:
            metrics, episodes = evaluate_suite(
                controller, task_set, episodes_per_task=args.episodes_per_task, env=env
            )
            print(
                f"{mode:<14} {task_set:<8} {int(metrics['episodes']):>5} "
                f"{metrics['success_rate']:>8.0%} "
                f"{metrics['mean_reward']:>8.1f} +- {metrics['std_reward']:<5.1f} "
                f"{metrics['mean_rms_error']:>11.3f}"
            )
            if mode == "thrust_rates":
                plot_episodes(
                    episodes,
                    out / f"controller_{task_set}.png",
                    title=f"{args.controller.capitalize()} controller, {task_set} suite",
                )
        env.close()
    print(f"plots written to {out}/controller_<task set>.png")


if __name__ == "__main__":
    main()
