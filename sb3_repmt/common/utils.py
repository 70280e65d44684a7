"""Helpers shared by the algorithms."""

from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import VecEnv


def resolve_policy_and_env(
    policy: Any,
    env: Any,
    default_policy: str,
    policy_aliases: dict[str, Any],
    algorithm: str,
) -> tuple[Any, Any]:
    """
    Allow ``Algo("EnvId-v0")`` and ``Algo(env)``: an environment as the only positional argument.

    SB3's form ``Algo(policy, env)`` is unchanged. When ``env`` is None and ``policy`` is a
    registered gymnasium id (and not a policy alias) or an environment instance, it is taken as
    the environment and the default policy is used.

    :param policy: the first argument given to the algorithm
    :param env: the second argument given to the algorithm
    :param default_policy: the alias of the algorithm's default policy
    :param policy_aliases: the algorithm's policy aliases
    :param algorithm: the algorithm's name, for error messages
    :return: ``(policy, env)``
    """
    if policy is None:
        return default_policy, env
    if env is not None or isinstance(policy, type):
        return policy, env
    if isinstance(policy, str) and policy not in policy_aliases:
        if policy in gym.registry:
            return default_policy, policy
        raise ValueError(
            f"{algorithm}({policy!r}): {policy!r} is neither a policy ({sorted(policy_aliases)}) "
            "nor a registered gymnasium environment id. Use "
            f"{algorithm}('EnvId-v0'), {algorithm}(env) or {algorithm}('{default_policy}', env)."
        )
    if isinstance(policy, gym.Env | VecEnv):
        return default_policy, policy
    return policy, env
