"""Evaluate models on the fixed task suites; load models of any of the package's algorithms.

``load_model``, ``detect_algorithm`` and ``algorithm_classes`` live in
:mod:`sb3_repmt.algorithms` (the registry) and are re-exported here. Loading a model unpickles
it with cloudpickle: only load model files you trust, as with any SB3 model.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from multitask_quad.rollout import Episode, evaluate_suite
from multitask_quad.trajectories import TASK_SETS, validate_task_set
from sb3_repmt.algorithms import algorithm_classes, detect_algorithm, load_model

__all__ = [
    "algorithm_classes",
    "detect_algorithm",
    "evaluate",
    "load_model",
    "value_estimates",
]


def evaluate(
    model: Any,
    task_set: str | Sequence[str] = "source",
    *,
    episodes_per_task: int = 1,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    return_episodes: bool = False,
) -> dict[str, dict[str, float]] | tuple[dict[str, dict[str, float]], dict[str, list[Episode]]]:
    """Evaluate a model (deterministic actions) on the fixed suites of one or more task sets.

    :param model: an SB3 model, or anything with SB3's ``predict``.
    :param task_set: ``"source"``, ``"id"``, ``"ood"`` or a list of them.
    :param episodes_per_task: episodes per suite task.
    :param seed: seed of the first episode of each suite.
    :param env_kwargs: MultiTaskQuad keyword arguments (``action_mode`` must match training).
    :param return_episodes: also return the episodes (paths, rewards) per task set.
    :return: per task set: ``mean_reward``, ``std_reward``, ``success_rate``,
        ``mean_rms_error``, ``mean_max_error``, ``crash_rate``, ``episodes``.
    """
    names = [task_set] if isinstance(task_set, str) else list(task_set)
    if not names:
        raise ValueError(f"give at least one task set; accepted: {list(TASK_SETS)}")
    for name in names:
        validate_task_set(name)
    metrics: dict[str, dict[str, float]] = {}
    episodes: dict[str, list[Episode]] = {}
    kwargs = dict(env_kwargs or {})
    kwargs.pop("task_set", None)
    kwargs.pop("tasks", None)
    for name in names:
        metrics[name], episodes[name] = evaluate_suite(
            model, name, episodes_per_task=episodes_per_task, seed=seed, **kwargs
        )
    return (metrics, episodes) if return_episodes else metrics


def value_estimates(model: Any, episodes: Sequence[Episode]) -> dict[str, float]:
    """The critic's value of the episodes' first states against what the episodes earned.

    ``q_s0`` is the mean over episodes of ``min_i Q_i(s_0, pi(s_0))`` (the deterministic action,
    the one the evaluation flew), ``mc_return_s0`` the mean Monte-Carlo discounted return
    ``sum_t gamma^t r_t`` of the same episodes. A critic that runs away shows ``q_s0`` far above
    ``mc_return_s0`` while the TD loss stays small (its targets come from the same critic). The
    soft critic's Q also holds the entropy bonus, so expect it slightly above the return. An
    episode cut by the time limit earns less than the critic's infinite-horizon value near its
    end, which only matters for the first state when the horizon is short against 1 / (1 - gamma).

    :param model: an SB3 actor-critic model with ``critic``, ``gamma`` and ``predict``.
    :param episodes: episodes of :func:`evaluate` (``return_episodes=True``).
    :return: ``q_s0`` and ``mc_return_s0``.
    """
    import torch as th

    observations = [e.first_observation for e in episodes]
    if not observations or any(o is None for o in observations):
        raise ValueError("value_estimates needs episodes that kept their first observation")
    if isinstance(observations[0], dict):
        batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    else:
        batch = np.stack(observations)
    actions, _ = model.predict(batch, deterministic=True)
    obs_tensor, _ = model.policy.obs_to_tensor(batch)
    with th.no_grad():
        action_tensor = th.as_tensor(model.policy.scale_action(actions), device=model.device)
        q_values = th.cat(model.critic(obs_tensor, action_tensor.float()), dim=1)
        q_s0 = q_values.min(dim=1).values.mean().item()
    returns = [e.discounted_return(model.gamma) for e in episodes]
    return {"q_s0": float(q_s0), "mc_return_s0": float(np.mean(returns))}
