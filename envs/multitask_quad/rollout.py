"""Roll out a policy on MultiTaskQuad episodes and summarise the tracking metrics.

A policy is anything with SB3's ``predict(observation, deterministic=True)``: an SB3 model or
:class:`~multitask_quad.controller.CascadedController`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from multitask_quad.env import MultiTaskQuadEnv
from multitask_quad.trajectories import SUITE_SEED, evaluation_suite


class Policy(Protocol):
    """The part of SB3's model API a rollout needs."""

    def predict(self, observation: Any, deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """Return (action, state)."""
        ...


@dataclass
class Episode:
    """One episode: the path flown against the reference, and the final metrics.

    :param task: the task coefficients.
    :param positions: vehicle positions in m, world frame, shape (steps + 1, 3).
    :param reference: reference positions at the same times, shape (steps + 1, 3).
    :param rewards: per-step rewards.
    :param info: the ``info`` of the last step (``is_success``, ``rms_error``, ...).
    :param first_observation: the observation the episode started from (what a critic's
        value estimate of the episode is computed on).
    :param dt_s: the control period in s (one step).
    :param start_height_m: the env's start (and reference) altitude in m.
    """

    task: np.ndarray
    positions: np.ndarray
    reference: np.ndarray
    rewards: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    first_observation: Any = None
    dt_s: float = 0.02
    start_height_m: float = 1.0

    def record(self) -> dict[str, Any]:
        """What the episode came to, in plain values (JSON-ready), from which any success
        criterion can be scored again without the model:

        ``coefficients`` (the task), ``success`` (the env's: no crash and RMS error below its
        threshold), ``crashed``, ``crash_reason`` (None without a crash), ``crash_time_s`` (None
        without a crash), ``rms_error_m``, ``max_error_m``, ``reward`` (the return), ``length``
        (steps), ``altitude_low_m`` and ``altitude_high_m`` (the lowest and highest altitude
        flown, start included, relative to the start altitude ``start_height_m``).
        """
        crashed = bool(self.info.get("crashed", False))
        altitude = self.positions[:, 2] - self.start_height_m
        return {
            "coefficients": [float(c) for c in self.task],
            "success": self.success,
            "crashed": crashed,
            "crash_reason": self.info.get("crash_reason") if crashed else None,
            "crash_time_s": len(self.rewards) * self.dt_s if crashed else None,
            "rms_error_m": float(self.info["rms_error"]),
            "max_error_m": float(self.info["max_error"]),
            "reward": self.episode_return,
            "length": len(self.rewards),
            "altitude_low_m": float(altitude.min()),
            "altitude_high_m": float(altitude.max()),
        }

    def discounted_return(self, gamma: float) -> float:
        """The Monte-Carlo discounted return from the first step, sum_t gamma^t r_t."""
        return float(np.sum(self.rewards * gamma ** np.arange(len(self.rewards))))

    @property
    def episode_return(self) -> float:
        """Sum of rewards."""
        return float(self.rewards.sum())

    @property
    def success(self) -> bool:
        """``info["is_success"]`` of the last step."""
        return bool(self.info.get("is_success", False))


def run_episode(
    env: Any,
    policy: Policy,
    *,
    task: np.ndarray | None = None,
    seed: int | None = None,
    deterministic: bool = True,
) -> Episode:
    """Run one episode of ``env`` (a MultiTaskQuad env, possibly wrapped) with ``policy``."""
    options = {"task": task} if task is not None else None
    obs, _ = env.reset(seed=seed, options=options)
    first_observation = obs
    base: MultiTaskQuadEnv = env.unwrapped
    positions = [base.position]
    rewards = []
    while True:
        action, _ = policy.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        positions.append(base.position)
        rewards.append(reward)
        if terminated or truncated:
            break
    assert base.reference is not None
    steps = len(rewards)
    return Episode(
        task=base.task.copy(),
        positions=np.asarray(positions),
        reference=base.reference.position_m[: steps + 1].copy(),
        rewards=np.asarray(rewards, dtype=np.float64),
        info=info,
        first_observation=first_observation,
        dt_s=base.config.control_dt,
        start_height_m=base.config.start_height_m,
    )


def summarize(episodes: list[Episode]) -> dict[str, float]:
    """Mean and std of the return, success rate, mean RMS and max error, crash rate."""
    returns = np.array([e.episode_return for e in episodes])
    return {
        "episodes": float(len(episodes)),
        "mean_reward": float(returns.mean()),
        "std_reward": float(returns.std()),
        "success_rate": float(np.mean([e.success for e in episodes])),
        "mean_rms_error": float(np.mean([e.info["rms_error"] for e in episodes])),
        "mean_max_error": float(np.mean([e.info["max_error"] for e in episodes])),
        "crash_rate": float(np.mean([e.info["crashed"] for e in episodes])),
    }


def evaluate_suite(
    policy: Policy,
    task_set: str,
    *,
    episodes_per_task: int = 1,
    seed: int = 0,
    env: Any | None = None,
    suite_seed: int = SUITE_SEED,
    tasks: np.ndarray | None = None,
    **env_kwargs: Any,
) -> tuple[dict[str, float], list[Episode]]:
    """Evaluate ``policy`` on the fixed evaluation suite of ``task_set``.

    :param policy: an object with SB3's ``predict``.
    :param task_set: ``"source"``, ``"id"`` or ``"ood"``.
    :param episodes_per_task: episodes per suite task (start noise differs between them).
    :param seed: seed of the first episode; episode k uses ``seed + k``.
    :param env: an existing MultiTaskQuad env to use (its config applies); else one is made
        from ``env_kwargs`` and closed afterwards.
    :param suite_seed: the draw of the suite
        (:func:`~multitask_quad.trajectories.evaluation_suite`).
    :param tasks: tasks to fly in place of the suite's, shape (n_tasks, 7).
    :return: the summary of :func:`summarize` and the episodes.
    """
    if tasks is None:
        tasks = evaluation_suite(task_set, suite_seed)
    own_env = env is None
    if env is None:
        env = MultiTaskQuadEnv(**env_kwargs)
    try:
        episodes = []
        for k, task in enumerate(np.repeat(tasks, episodes_per_task, axis=0)):
            episodes.append(run_episode(env, policy, task=task, seed=seed + k))
    finally:
        if own_env:
            env.close()
    return summarize(episodes), episodes
