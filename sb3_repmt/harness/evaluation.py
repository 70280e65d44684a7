"""The evaluation on the MultiTaskQuad suites: :func:`evaluate_quad_suites` flies a model
(deterministic actions) on the fixed suites of the quadrotor benchmark's task sets (``source``,
``id``, ``ood``) and scores it per task; :func:`value_estimates` sets the critic's values against
what the episodes earned; models trained on flat observations act through
:class:`FlattenedObservationPolicy`.

Models are loaded by :func:`sb3_repmt.algorithms.load_model` (the registry), which unpickles them
with cloudpickle: only load model files you trust, as with any SB3 model.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from multitask_quad.rollout import Episode, evaluate_suite
from multitask_quad.trajectories import SUITE_SEED, TASK_SETS, validate_task_set
from sb3_repmt.common.utils import check_int

__all__ = [
    "FlattenedObservationPolicy",
    "as_dict_observation_policy",
    "evaluate_quad_suites",
    "evaluate_tasks",
    "flatten_observation",
    "merge_suite_metrics",
    "per_task_scores",
    "suite_subset",
    "value_estimates",
]


def _dict_space(observation: dict[str, Any], batched: bool) -> Any:
    """The Dict space of an observation, keys in gymnasium's order (sorted, as the env's)."""
    from gymnasium import spaces

    return spaces.Dict(
        {
            key: spaces.Box(-np.inf, np.inf, np.shape(value)[1:] if batched else np.shape(value))
            for key, value in observation.items()
        }
    )


def flatten_observation(observation: dict[str, Any], batched: bool = False) -> np.ndarray:
    """A Dict observation (or a batch of them) flattened as gymnasium's ``FlattenObservation``
    flattens the env's: the keys in the Dict space's order, each flattened, concatenated."""
    space = _dict_space(observation, batched)
    if not batched:
        from gymnasium import spaces

        return np.asarray(spaces.flatten(space, observation), dtype=np.float32)
    n = len(next(iter(observation.values())))
    parts = [np.asarray(observation[key], dtype=np.float32).reshape(n, -1) for key in space]
    return np.concatenate(parts, axis=1)


class FlattenedObservationPolicy:
    """A model trained on flattened observations (behind ``FlattenObservation``, e.g. CrossQ),
    made to act on the env's Dict observations: ``predict`` flattens them first."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict(self, observation: Any, deterministic: bool = True, **kwargs: Any) -> Any:
        """SB3's ``predict`` on the flattened observation (single or batched)."""
        if isinstance(observation, dict):
            space = self.model.observation_space
            batched = _is_batched(observation, space)
            observation = flatten_observation(observation, batched)
        return self.model.predict(observation, deterministic=deterministic, **kwargs)


def _is_batched(observation: dict[str, Any], flat_space: Any) -> bool:
    """Whether ``observation`` is a batch: it holds more values than one flat observation, or
    (a batch of one) every part has a batch axis before the env's 1-D part."""
    total = sum(int(np.prod(np.shape(v))) for v in observation.values())
    if total != int(np.prod(flat_space.shape)):
        return True
    return all(np.ndim(v) == 2 for v in observation.values())


def as_dict_observation_policy(model: Any) -> Any:
    """``model`` itself when it takes Dict observations (or is not an SB3 model); wrapped in
    :class:`FlattenedObservationPolicy` when it was trained on flat Box observations."""
    from gymnasium import spaces

    space = getattr(model, "observation_space", None)
    if isinstance(space, spaces.Box) and hasattr(model, "policy"):
        return FlattenedObservationPolicy(model)
    return model


def evaluate_quad_suites(
    model: Any,
    task_set: str | Sequence[str] = "source",
    *,
    episodes_per_task: int = 1,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    return_episodes: bool = False,
    scoring: str = "tracking",
    suite_seed: int = SUITE_SEED,
) -> dict[str, dict[str, Any]] | tuple[dict[str, dict[str, Any]], dict[str, list[Episode]]]:
    """Evaluate a model (deterministic actions) on the fixed MultiTaskQuad suites of one or more
    task sets: every suite task of :func:`multitask_quad.trajectories.evaluation_suite`, flown in
    ``MultiTaskQuadEnv`` (the quadrotor benchmark's own suites; another env needs its own loop).

    :param model: an SB3 model, or anything with SB3's ``predict``.
    :param task_set: ``"source"``, ``"id"``, ``"ood"`` or a list of them.
    :param episodes_per_task: episodes per suite task.
    :param seed: seed of the first episode of each suite.
    :param env_kwargs: MultiTaskQuad keyword arguments (``action_mode`` must match training).
    :param return_episodes: also return the episodes (paths, rewards) per task set.
    :param scoring: ``"tracking"`` (the benchmark's) or ``"paper"`` (the paper authors':
        survival, OOD suite P3-P5, flown without the position-error termination); see
        :mod:`sb3_repmt.harness.scoring`.
    :param suite_seed: the draw of the ID and OOD suites.
    :return: per task set: ``mean_reward``, ``std_reward``, ``success_rate`` (by ``scoring``),
        ``mean_rms_error``, ``mean_max_error``, ``crash_rate``, ``episodes``, per suite task
        ``task_success`` and ``task_reward`` (lists in the suite's order), and ``records``: one
        record per episode (:func:`sb3_repmt.harness.scoring.records_table`).
    """
    from sb3_repmt.harness.scoring import get_scoring

    check_int("episodes_per_task", episodes_per_task, 1)
    rule = get_scoring(scoring)
    names = [task_set] if isinstance(task_set, str) else list(task_set)
    if not names:
        raise ValueError(f"give at least one task set; accepted: {list(TASK_SETS)}")
    for name in names:
        validate_task_set(name)
    metrics: dict[str, dict[str, Any]] = {}
    episodes: dict[str, list[Episode]] = {}
    for name in names:
        metrics[name], episodes[name] = evaluate_tasks(
            model,
            rule.suite(name, suite_seed),
            name,
            scoring=scoring,
            episodes_per_task=episodes_per_task,
            seed=seed,
            env_kwargs=env_kwargs,
        )
    return (metrics, episodes) if return_episodes else metrics


def evaluate_tasks(
    model: Any,
    tasks: np.ndarray,
    suite: str,
    *,
    scoring: str = "tracking",
    episodes_per_task: int = 1,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[Episode]]:
    """Evaluate a model on the given ``tasks`` (shape (n_tasks, 7)) as one suite named
    ``suite``, scored by ``scoring``: the metrics of :func:`evaluate_quad_suites` for that suite,
    and the episodes."""
    from sb3_repmt.harness.scoring import get_scoring, records_table

    rule = get_scoring(scoring)
    kwargs = {**dict(env_kwargs or {}), **rule.env_kwargs}
    kwargs.pop("task_set", None)
    kwargs.pop("tasks", None)
    summary, episodes = evaluate_suite(
        as_dict_observation_policy(model),
        suite,
        episodes_per_task=episodes_per_task,
        seed=seed,
        tasks=np.asarray(tasks, dtype=np.float64),
        **kwargs,
    )
    records = records_table(episodes, episodes_per_task, suite)
    metrics = {**summary, **per_task_scores(episodes, episodes_per_task), "records": records}
    if rule.altitude_band_m is not None:  # not the env's own success: scored from the records
        success = rule.successes(records)
        metrics["success_rate"] = float(np.mean(success))
        metrics["task_success"] = [
            float(np.mean(success[i : i + episodes_per_task]))
            for i in range(0, len(success), episodes_per_task)
        ]
    return metrics, episodes


def merge_suite_metrics(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One suite's metrics from the metrics of its tasks flown apart (:func:`evaluate_tasks`
    results with the same episodes per task, e.g. one fine-tuned model per task): the per-task
    lists and the records joined in order, the summary over all episodes (from the records;
    ``success_rate`` the mean of the tasks' success)."""
    if not parts:
        raise ValueError("merge_suite_metrics needs at least one suite's metrics")
    records: dict[str, Any] = {"suite": parts[0]["records"]["suite"], "tasks": [], "task_index": []}
    for part in parts:
        table = part["records"]
        offset = len(records["tasks"])
        records["tasks"] += table["tasks"]
        records["task_index"] += [offset + i for i in table["task_index"]]
        for key, values in table.items():
            if isinstance(values, list) and key not in ("tasks", "task_index"):
                records.setdefault(key, []).extend(values)
    rewards = np.asarray(records["reward"])
    task_success = [s for p in parts for s in p["task_success"]]
    return {
        "episodes": float(len(rewards)),
        "mean_reward": float(rewards.mean()),
        "std_reward": float(rewards.std()),
        "success_rate": float(np.mean(task_success)),
        "mean_rms_error": float(np.mean(records["rms_error_m"])),
        "mean_max_error": float(np.mean(records["max_error_m"])),
        "crash_rate": float(np.mean(records["crashed"])),
        "task_success": task_success,
        "task_reward": [r for p in parts for r in p["task_reward"]],
        "records": records,
    }


def suite_subset(metrics: dict[str, Any], task_indices: Sequence[int]) -> dict[str, Any]:
    """A suite's metrics (with ``records``) restricted to some of its tasks, in the given
    order, as :func:`merge_suite_metrics` summarises them (e.g. P3-P5 of the OOD suite)."""
    records = metrics["records"]
    parts = []
    for k in task_indices:
        rows = [i for i, t in enumerate(records["task_index"]) if t == k]
        table = {
            key: [values[i] for i in rows]
            for key, values in records.items()
            if isinstance(values, list) and key not in ("tasks", "task_index")
        }
        table.update(
            suite=records["suite"], tasks=[records["tasks"][k]], task_index=[0] * len(rows)
        )
        parts.append(
            {
                "records": table,
                "task_success": [metrics["task_success"][k]],
                "task_reward": [metrics["task_reward"][k]],
            }
        )
    return merge_suite_metrics(parts)


def per_task_scores(episodes: Sequence[Episode], episodes_per_task: int) -> dict[str, Any]:
    """Per suite task (the episodes come task by task), the success rate and mean reward:
    ``task_success``, ``task_reward`` (what the report's stratified bootstrap resamples)."""
    groups = [
        episodes[i : i + episodes_per_task] for i in range(0, len(episodes), episodes_per_task)
    ]
    return {
        "task_success": [float(np.mean([e.success for e in g])) for g in groups],
        "task_reward": [float(np.mean([e.episode_return for e in g])) for g in groups],
    }


def value_estimates(model: Any, episodes: Sequence[Episode]) -> dict[str, float]:
    """The critic's value of the episodes' first states against what the episodes earned.

    ``q_s0`` is the mean over episodes of ``min_i Q_i(s_0, pi(s_0))`` (the deterministic action,
    the one the evaluation flew; for TQC the mean of every critic's quantiles, TQC's own Q),
    ``mc_return_s0`` the mean Monte-Carlo discounted return
    ``sum_t gamma^t r_t`` of the same episodes. A critic that runs away shows ``q_s0`` far above
    ``mc_return_s0`` while the TD loss stays small (its targets come from the same critic). The
    soft critic's Q also holds the entropy bonus, so expect it slightly above the return. An
    episode cut by the time limit earns less than the critic's infinite-horizon value near its
    end, which only matters for the first state when the horizon is short against 1 / (1 - gamma).

    :param model: an SB3 actor-critic model with ``critic``, ``gamma`` and ``predict``.
    :param episodes: episodes of :func:`evaluate_quad_suites` (``return_episodes=True``).
    :return: ``q_s0`` and ``mc_return_s0``.
    """
    import torch as th

    observations = [e.first_observation for e in episodes]
    if not observations or any(o is None for o in observations):
        raise ValueError("value_estimates needs episodes that kept their first observation")
    if isinstance(observations[0], dict):
        batch: Any = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
        if not hasattr(model.observation_space, "spaces"):  # trained on flat observations
            batch = flatten_observation(batch, batched=True)
    else:
        batch = np.stack(observations)
    actions, _ = model.predict(batch, deterministic=True)
    obs_tensor, _ = model.policy.obs_to_tensor(batch)
    with th.no_grad():
        action_tensor = th.as_tensor(model.policy.scale_action(actions), device=model.device)
        output = model.critic(obs_tensor, action_tensor.float())
        if isinstance(output, th.Tensor):  # TQC: (batch, critics, quantiles)
            q_s0 = output.mean(dim=(1, 2)).mean().item()
        else:  # one (batch, 1) tensor per critic
            q_s0 = th.cat(output, dim=1).min(dim=1).values.mean().item()
    returns = [e.discounted_return(model.gamma) for e in episodes]
    return {"q_s0": float(q_s0), "mc_return_s0": float(np.mean(returns))}
