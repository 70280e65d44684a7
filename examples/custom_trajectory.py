"""Your own trajectory as a task: fit Legendre coefficients to waypoints, evaluate, fine-tune.

    python examples/custom_trajectory.py --model demo_output/pretrained.zip [--steps 5000]
    python examples/custom_trajectory.py --pretrain-steps 20000        # no model yet

The path here is a smooth S-bend through user waypoints; fit_legendre turns it into the
7 coefficients the environment (and the task head w) understands.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from stable_baselines3.common.env_util import make_vec_env

from multitask_quad import ENV_ID, MultiTaskQuadEnv, fit_legendre, plot_episodes, run_episode
from sb3_repmt import RepMTSAC
from sb3_repmt.zoo import model_settings

# An S-bend: 0.6 m left, then 0.4 m right of the start line, over the 5 m path.
WAYPOINTS_X = np.array([0.0, 0.8, 1.6, 2.5, 3.4, 4.2, 5.0])
WAYPOINTS_Y = np.array([0.0, 0.35, 0.6, 0.2, -0.3, -0.4, -0.2])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", help="a pretrained RepMTSAC zip")
    parser.add_argument("--pretrain-steps", type=int, default=20_000)
    parser.add_argument("--steps", type=int, default=5_000, help="fine-tuning steps")
    parser.add_argument("--out", default="demo_output")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = Path(args.out)

    task = fit_legendre(WAYPOINTS_X, WAYPOINTS_Y)
    print("fitted coefficients c_0..c_6:", np.round(task, 3).tolist())

    if args.model:
        model = RepMTSAC.load(args.model)
    else:
        model = RepMTSAC.from_hyperparams(seed=args.seed)  # the shipped settings
        model.learn(args.pretrain_steps)

    eval_env = MultiTaskQuadEnv(tasks=[task])
    zero_shot = run_episode(eval_env, model, task=task, seed=args.seed)

    ft = model_settings("repmt_sac", finetune=True)
    user_env = make_vec_env(
        ENV_ID, n_envs=ft["n_envs"], seed=args.seed, env_kwargs={"tasks": [task]}
    )
    model.fine_tune(
        user_env,
        total_timesteps=args.steps,
        learning_starts=ft["model_kwargs"].get("learning_starts"),
    )
    tuned = run_episode(eval_env, model, task=task, seed=args.seed)
    eval_env.close()

    for label, episode in (("zero-shot", zero_shot), ("fine-tuned", tuned)):
        print(
            f"{label:<10} return {episode.episode_return:6.1f}  success {episode.success}  "
            f"RMS error {episode.info['rms_error']:.3f} m  crashed {episode.info['crashed']}"
        )
    path = out / "custom_trajectory.png"
    plot_episodes(
        [zero_shot, tuned], path, title="User trajectory", labels=["zero-shot", "fine-tuned"]
    )
    print(f"plot written to {path}")


if __name__ == "__main__":
    main()
