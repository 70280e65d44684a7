"""Helpers shared by the algorithms."""

import json
import math
import numbers
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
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


# ----------------------------------------------------------------------------------------------
# Hyperparameter checks: one ValueError naming the parameter, the value and the accepted range.
# ----------------------------------------------------------------------------------------------


def _is_bool(value: Any) -> bool:
    return isinstance(value, bool | np.bool_)


def is_integer(value: Any) -> bool:
    """Whether ``value`` is an integer (Python or numpy), a bool not counting as one."""
    return isinstance(value, numbers.Integral) and not _is_bool(value)


def check_bool(name: str, value: Any) -> bool:
    """``value`` if it is a bool (Python or numpy), else a ValueError naming ``name``."""
    if not _is_bool(value):
        raise ValueError(f"{name} must be True or False, not {value!r}")
    return bool(value)


def check_int(
    name: str, value: Any, minimum: int | None = None, *, also: Sequence[int] = ()
) -> int:
    """
    Check that ``value`` is an integer (Python or numpy, not a bool, not a float) ``>= minimum``
    or one of the special values ``also``; return it as a Python int.

    :param name: the parameter, as the error message names it
    :param value: the value given
    :param minimum: the smallest accepted value (None: no bound)
    :param also: values accepted outside the range (e.g. -1 for "as many as ...")
    :raises ValueError: otherwise, naming the parameter, the value and the accepted range
    """
    if is_integer(value) and (int(value) in also or minimum is None or value >= minimum):
        return int(value)
    accepted = "an integer" if minimum is None else f"an integer >= {minimum}"
    if also:
        accepted += " or " + " or ".join(str(v) for v in also)
    raise ValueError(f"{name} must be {accepted}, got {value!r}")


def _range_text(low: float, high: float, low_open: bool, high_open: bool) -> str:
    if low == -np.inf and high == np.inf:
        return ""
    if high == np.inf:
        return f" {'>' if low_open else '>='} {low:g}"
    if low == -np.inf:
        return f" {'<' if high_open else '<='} {high:g}"
    return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def check_float(
    name: str,
    value: Any,
    low: float = -np.inf,
    high: float = np.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """
    Check that ``value`` is a finite real number (not NaN or inf, not a bool) in the range
    from ``low`` to ``high``; return it as a Python float.

    :param name: the parameter, as the error message names it
    :param value: the value given
    :param low: lower bound
    :param high: upper bound
    :param low_open: whether ``low`` itself is excluded
    :param high_open: whether ``high`` itself is excluded
    :raises ValueError: otherwise, naming the parameter, the value and the accepted range
    """
    if isinstance(value, numbers.Real) and not _is_bool(value):
        x = float(value)
        if (
            np.isfinite(x)
            and (x > low if low_open else x >= low)
            and (x < high if high_open else x <= high)
        ):
            return x
    accepted = "a finite number" + _range_text(low, high, low_open, high_open)
    raise ValueError(f"{name} must be {accepted}, got {value!r}")


def check_widths(name: str, value: Any) -> list[int]:
    """
    Check a list of hidden-layer widths (a list or tuple of integers >= 1, possibly empty).

    :raises ValueError: otherwise, naming the parameter and the value
    """
    if isinstance(value, list | tuple) and all(is_integer(v) and v >= 1 for v in value):
        return [int(v) for v in value]
    raise ValueError(
        f"{name} must be a list of layer widths (integers >= 1, possibly empty), got {value!r}"
    )


def check_net_arch(name: str, value: Any) -> list[int] | dict[str, list[int]]:
    """
    Check an SB3 ``net_arch``: a list of widths (for the actor and the critic), or
    ``dict(pi=[...], qf=[...])``.

    :raises ValueError: otherwise, naming the parameter and the value
    """
    if isinstance(value, dict):
        if set(value) != {"pi", "qf"}:
            raise ValueError(
                f"{name} must be a list of layer widths or dict(pi=[...], qf=[...]), got {value!r}"
            )
        return {key: check_widths(f"{name}[{key!r}]", widths) for key, widths in value.items()}
    return check_widths(name, value)


def json_safe(data: Any) -> Any:
    """``data`` with every NaN or infinite float replaced by None, so that it is valid JSON."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {key: json_safe(value) for key, value in data.items()}
    if isinstance(data, list | tuple):
        return [json_safe(value) for value in data]
    return data


# ----------------------------------------------------------------------------------------------
# Model files: what a saved zip holds, read without unpickling anything.
# ----------------------------------------------------------------------------------------------


def model_path(path: str | Path) -> Path:
    """The file SB3's ``load`` would open: ``path``, or ``path.zip`` when only that exists."""
    path = Path(path)
    if not path.is_file() and path.with_name(path.name + ".zip").is_file():
        return path.with_name(path.name + ".zip")
    return path


def read_saved_data(path: str | Path) -> dict[str, Any]:
    """The ``data`` entry of an SB3 model zip (its saved attributes, as JSON; nothing is
    unpickled). ``path`` may omit ``.zip``, as for SB3's ``load``.

    :raises FileNotFoundError: if there is no such file.
    :raises ValueError: if the file is not an SB3 model file.
    """
    path = model_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as error:
        raise ValueError(f"{str(path)!r} is not a Stable-Baselines3 model file ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r} is not a Stable-Baselines3 model file (no attributes)")
    return data
