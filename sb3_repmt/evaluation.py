"""Load models of any of the package's algorithms, evaluate them on the fixed task suites.

A model file is an SB3 zip. Which algorithm wrote it is read from the policy class recorded in
the zip's JSON metadata, without unpickling anything. Loading a model does unpickle it with
cloudpickle: only load model files you trust, as with any SB3 model.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from multitask_quad.rollout import Episode, evaluate_suite
from multitask_quad.trajectories import TASK_SETS, validate_task_set

# Policy modules recorded in a model zip -> algorithm name.
_POLICY_MODULES = {
    "sb3_repmt.repmt_sac.policies": "repmt_sac",
    "sb3_repmt.ctrl_sac.policies": "ctrl_sac",
    "stable_baselines3.sac.policies": "sac",
}


def algorithm_classes() -> dict[str, type[BaseAlgorithm]]:
    """The algorithms this package trains, by rl-zoo name."""
    from stable_baselines3 import SAC

    from sb3_repmt.ctrl_sac import CTRLSAC
    from sb3_repmt.repmt_sac import RepMTSAC

    return {"repmt_sac": RepMTSAC, "ctrl_sac": CTRLSAC, "sac": SAC}


def detect_algorithm(path: str | Path) -> str:
    """The algorithm name (``"repmt_sac"``, ``"ctrl_sac"`` or ``"sac"``) of a model file.

    :raises FileNotFoundError: if there is no such file.
    :raises ValueError: if the file is not an SB3 model of one of these algorithms.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
        module = data["policy_class"]["__module__"]
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError) as error:
        raise ValueError(f"{str(path)!r} is not a Stable-Baselines3 model file ({error})") from None
    if module not in _POLICY_MODULES:
        raise ValueError(
            f"{str(path)!r} holds a model with a policy from {module!r}; accepted: models of "
            f"{sorted(set(_POLICY_MODULES.values()))}"
        )
    return _POLICY_MODULES[module]


def load_model(
    path: str | Path, expected_algo: str | None = None, **load_kwargs: Any
) -> tuple[str, BaseAlgorithm]:
    """Load a model file with the class of the algorithm that saved it.

    :param path: the model zip.
    :param expected_algo: if given, raise ``ValueError`` unless the file holds this algorithm.
    :param load_kwargs: passed to ``load`` (``env``, ``device``, ...).
    :return: the algorithm name and the model.
    """
    algo = detect_algorithm(path)
    if expected_algo is not None and algo != expected_algo:
        raise ValueError(f"{str(path)!r} holds a {algo} model, not a {expected_algo} model")
    return algo, algorithm_classes()[algo].load(path, **load_kwargs)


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
