"""Test helpers: a cheap deterministic multi-task point mass with the Dict layout of
MultiTaskQuad-v0, and small network sizes for fast algorithm tests.

Observation ``{"state": [p, v], "task": goal, "reference": goal - p}``; the dynamics are shared
by all tasks, the reward ``exp(-|p - goal|^2 / width)`` in (0, 1] depends on the task.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

# The machine has 2 cores, shared: one torch thread keeps the algorithm tests polite and fast.
th.set_num_threads(1)

TOY_ENV_ID = "ToyMultiTask-v0"

# Small networks for fast tests.
SMALL: dict[str, Any] = dict(net_arch=[32, 32], feature_dim=16)
# RepMTPolicy has no default keys: the toy's state and task keys, laid out as MultiTaskQuad-v0's
# (phi and mu see state + reference, the heads the task).
TOY_KEYS: dict[str, Any] = dict(state_keys=("state", "reference"), task_keys=("task",))
# SMALL with the toy's keys, for RepMT-SAC.
SMALL_REPMT: dict[str, Any] = {**SMALL, **TOY_KEYS}


def small_policy_kwargs(algo: Any) -> dict[str, Any]:
    """SMALL for ``algo`` on the toy: with the toy's keys for RepMT-SAC, as it is for CTRL-SAC."""
    return SMALL_REPMT if getattr(algo, "algo_name", None) == "repmt_sac" else SMALL


class PointMassTasks(gym.Env):
    """
    A 2-D point mass driven by an acceleration, to be brought to a task-dependent goal.

    :param goals: the task set: one goal position per task (sampled uniformly at each reset)
    :param max_steps: episode length (truncation)
    :param dt: time step (s)
    :param reward_width: width of the reward bump (m^2)
    :param render_mode: accepted for ``gym.make``; the env does not render
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(
        self,
        goals: list[tuple[float, float]] | None = None,
        max_steps: int = 50,
        dt: float = 0.1,
        reward_width: float = 0.25,
        render_mode: str | None = None,
    ):
        self.render_mode = render_mode  # accepted for gym.make; nothing is drawn
        self.goals = np.array(goals or [(0.5, 0.5), (-0.5, 0.5), (0.0, -0.5)], dtype=np.float32)
        self.max_steps = max_steps
        self.dt = dt
        self.reward_width = reward_width
        box = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = spaces.Dict({"state": box(4), "task": box(2), "reference": box(2)})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._p = np.zeros(2, np.float32)
        self._v = np.zeros(2, np.float32)
        self._goal = self.goals[0]
        self._t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "state": np.concatenate([self._p, self._v]).astype(np.float32),
            "task": self._goal.copy(),
            "reference": (self._goal - self._p).astype(np.float32),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self._p = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        self._v = np.zeros(2, np.float32)
        self._goal = self.goals[self.np_random.integers(len(self.goals))]
        self._t = 0
        return self._obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        self._v = np.clip(0.9 * self._v + self.dt * 2.0 * a, -1.0, 1.0).astype(np.float32)
        self._p = np.clip(self._p + self.dt * self._v, -2.0, 2.0).astype(np.float32)
        self._t += 1
        error = float(np.sum((self._p - self._goal) ** 2))
        reward = float(np.exp(-error / self.reward_width))
        truncated = self._t >= self.max_steps
        info: dict[str, Any] = {}
        if truncated:
            info["is_success"] = error < 0.1**2
        return self._obs(), reward, False, truncated, info


if TOY_ENV_ID not in gym.registry:
    gym.register(id=TOY_ENV_ID, entry_point=PointMassTasks)


# RepMT-SAC settings that learn the toy in a few thousand steps (the adaptation test pretrains
# with these).
TOY_REPMT_KWARGS: dict[str, Any] = dict(
    policy_kwargs={"net_arch": [32, 32], "feature_dim": 16, **TOY_KEYS},
    learning_starts=300,
    batch_size=64,
    learning_rate=1e-3,
    gamma=0.95,
)


def toy_mean_return(model: Any, goals: list[tuple[float, float]], episodes: int = 10) -> float:
    """Mean return of deterministic episodes of ``model`` on the toy with these goals."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(PointMassTasks(goals=goals))
    env.reset(seed=0)
    return float(evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)[0])
