"""Which action mode does SB3 SAC learn faster? Trains SAC in one mode and logs source-suite evals.

Run one process per mode (one core each) and compare the printed curves:

    python benchmarks/action_mode_sac.py --action-mode thrust_rates --steps 60000
    python benchmarks/action_mode_sac.py --action-mode thrust_torque --steps 60000
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

import sb3_repmt  # noqa: F401  (registers MultiTaskQuad-v0)
from multitask_quad.rollout import evaluate_suite


class SuiteEval(BaseCallback):
    """Evaluate on the source suite every ``every`` env steps and print one JSON line."""

    def __init__(self, action_mode: str, every: int, start: float) -> None:
        super().__init__()
        self.action_mode, self.every, self.start, self.next_eval = action_mode, every, start, every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval:
            self.next_eval += self.every
            metrics, _ = evaluate_suite(
                self.model, "source", episodes_per_task=3, action_mode=self.action_mode
            )
            row = {"steps": self.num_timesteps, "wall_s": round(time.time() - self.start, 1)}
            row.update({k: round(v, 3) for k, v in metrics.items()})
            print(json.dumps(row), flush=True)
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--action-mode", default="thrust_rates")
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = make_vec_env(
        "MultiTaskQuad-v0", n_envs=4, seed=args.seed, env_kwargs={"action_mode": args.action_mode}
    )
    model = SAC(
        "MultiInputPolicy",
        env,
        policy_kwargs={"net_arch": [128, 128]},
        learning_starts=5000,
        train_freq=1,  # with 4 envs: one update per 4 env steps
        gradient_steps=1,
        batch_size=256,
        seed=args.seed,
        device="cpu",
    )
    model.learn(args.steps, callback=SuiteEval(args.action_mode, args.eval_every, time.time()))


if __name__ == "__main__":
    main()
