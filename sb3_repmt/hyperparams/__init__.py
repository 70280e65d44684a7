"""The shipped hyperparameters: the rl-zoo yaml files of this folder and their safe reader.

Every file is ``<algo>.yml`` (pretraining) or ``<algo>_finetune.yml`` (fine-tuning), keyed by
env id, in rl-zoo3's format. This module sits below the algorithms: ``from_hyperparams`` of
:class:`~sb3_repmt.RepMTSAC` and :class:`~sb3_repmt.CTRLSAC` reads its entries here, and so
does the rl-zoo3 integration (:mod:`sb3_repmt.zoo`), which adds what only rl-zoo3 needs. The
files are read as data (:mod:`sb3_repmt.hyperparams.reader`), never run.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

from sb3_repmt.hyperparams.reader import (
    UnsafeConfigError,
    read_zoo_config,
    safe_load_yaml,
    safe_policy_kwargs,
)

__all__ = [
    "FINE_TUNE_KEYS",
    "HYPERPARAMS_DIR",
    "ZOO_ONLY_KEYS",
    "UnsafeConfigError",
    "entry_settings",
    "hyperparams_path",
    "read_hyperparams",
    "read_zoo_config",
    "safe_load_yaml",
    "safe_policy_kwargs",
    "zoo_schedule",
]

#: This folder: the shipped yaml files.
HYPERPARAMS_DIR = Path(__file__).parent
#: Keys of an rl-zoo entry that are not constructor arguments of the model.
ZOO_ONLY_KEYS = ("n_timesteps", "n_envs", "env_kwargs", "policy", "normalize", "env_wrapper")
#: Keys of a ``*_finetune.yml`` entry that are arguments of ``fine_tune``, not of the model.
FINE_TUNE_KEYS = ("recipe",)
# Entry keys that may hold an rl-zoo schedule string ("lin_<initial value>").
_SCHEDULE_KEYS = ("learning_rate",)


def hyperparams_path(algo: str, finetune: bool = False, conf_dir: str | Path | None = None) -> Path:
    """The rl-zoo yaml file of ``algo`` (``*_finetune.yml`` for fine-tuning).

    With ``conf_dir``, a file of that name there takes the place of the shipped one.
    """
    name = f"{algo}{'_finetune' if finetune else ''}.yml"
    if conf_dir is not None and (Path(conf_dir) / name).is_file():
        return Path(conf_dir) / name
    return HYPERPARAMS_DIR / name


def read_hyperparams(
    algo: str, env_id: str, finetune: bool = False, conf_dir: str | Path | None = None
) -> dict[str, Any]:
    """The hyperparameters of ``algo`` on ``env_id`` (an rl-zoo yaml entry; see
    :func:`hyperparams_path` for ``conf_dir``)."""
    path = hyperparams_path(algo, finetune, conf_dir)
    if not path.is_file():
        raise ValueError(f"no shipped hyperparameters for {algo!r} ({path.name} missing)")
    entries = safe_load_yaml(path.read_text(), str(path))
    if not isinstance(entries, dict):
        raise ValueError(f"{path} must map env ids to hyperparameters")
    if env_id not in entries:
        raise ValueError(f"{path.name} has no entry for {env_id!r}; it has {sorted(entries)}")
    return dict(entries[env_id])


def zoo_schedule(value: Any, where: str) -> Any:
    """rl-zoo's schedule strings as SB3 schedules: ``"lin_3e-4"`` decays linearly from 3e-4 at
    the start of a ``learn()`` call to 0 at its end (SB3's ``LinearSchedule``, as rl-zoo's
    ``linear_schedule``); any other value is returned as it is.

    :param where: the yaml file and key, for the error message.
    :raises ValueError: for a ``lin_`` string whose rest is not a number.
    """
    if not (isinstance(value, str) and value.startswith("lin_")):
        return value
    from stable_baselines3.common.utils import LinearSchedule

    try:
        start = float(value[len("lin_") :])
    except ValueError:
        raise ValueError(
            f"{where}: {value!r} is not a schedule; accepted: a number, or 'lin_<initial value>' "
            "(for example 'lin_3e-4': linear decay to 0 over the run)"
        ) from None
    return LinearSchedule(start, 0.0, 1.0)


def _check_entry_keys(
    algo: str, algorithm_class: type[Any], model_kwargs: dict[str, Any], finetune: bool, where: str
) -> None:
    """Refuse the keys of a yaml entry that nothing reads: a pretraining file's that are not
    constructor arguments, a fine-tuning file's that are not fine-tuning settings."""
    if finetune:
        unknown = sorted(set(model_kwargs) - {"learning_starts"})
        reason = (
            f"are not fine-tuning settings (a fine-tuning file sets "
            f"{[*ZOO_ONLY_KEYS[:3], 'learning_starts', *FINE_TUNE_KEYS]}; the other options of "
            "sb3-repmt 0.1 are fine-tuning recipes in 1.0, or were removed: commit a271630 has "
            "them)"
        )
    else:
        accepted = inspect.signature(algorithm_class.__init__).parameters
        unknown = sorted(set(model_kwargs) - set(accepted))
        reason = (
            f"are not arguments of {algo}'s constructor (options that sb3-repmt 1.0 removed are "
            "in commit a271630)"
        )
    if unknown:
        raise ValueError(f"{where}: {unknown} {reason}")


def entry_settings(
    algo: str,
    algorithm_class: type[Any],
    env_id: str = "MultiTaskQuad-v0",
    finetune: bool = False,
    conf_dir: str | Path | None = None,
) -> dict[str, Any]:
    """The yaml entry of ``algo`` on ``env_id`` split as a Python user needs it.

    :param algorithm_class: the algorithm's class, whose constructor arguments a pretraining
        entry's model keys must be
    :param conf_dir: a folder whose ``<algo>[_finetune].yml`` replaces the shipped file.
    :return: ``{"policy", "n_timesteps", "n_envs", "env_kwargs", "model_kwargs", "recipe"}``
        where ``policy`` is the yaml's policy name, ``model_kwargs`` the constructor arguments
        (``policy_kwargs`` evaluated as rl-zoo does, with ``nn``, ``th`` and ``np`` in scope) and
        ``recipe`` the name of the fine-tuning recipe a fine-tuning yaml (``finetune=True``)
        gives (None when it gives none; not checked here). A ``learning_rate`` of the form
        ``"lin_<value>"`` (rl-zoo's linear schedule) becomes an SB3 schedule
        (:func:`zoo_schedule`).
    :raises ValueError: for a file without an entry of ``env_id``, or keys nothing reads.
    """
    entry = read_hyperparams(algo, env_id, finetune, conf_dir)
    path = hyperparams_path(algo, finetune, conf_dir)
    for key in _SCHEDULE_KEYS:
        if key in entry:
            entry[key] = zoo_schedule(entry[key], f"{path}: {env_id}: {key}")
    not_model = (*ZOO_ONLY_KEYS, *(FINE_TUNE_KEYS if finetune else ()))
    model_kwargs = {k: v for k, v in entry.items() if k not in not_model}
    _check_entry_keys(algo, algorithm_class, model_kwargs, finetune, f"{path}: {env_id}")
    if isinstance(model_kwargs.get("policy_kwargs"), str):
        where = f"{path}: {env_id}: policy_kwargs"
        model_kwargs["policy_kwargs"] = safe_policy_kwargs(model_kwargs["policy_kwargs"], where)
    return {
        "policy": entry.get("policy"),
        "n_timesteps": int(float(entry.get("n_timesteps", 0))),
        "n_envs": int(entry.get("n_envs", 1)),
        "env_kwargs": dict(entry.get("env_kwargs") or {}),
        "model_kwargs": model_kwargs,
        "recipe": entry.get("recipe") if finetune else None,
    }
