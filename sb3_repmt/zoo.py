"""rl-zoo3 integration: our algorithms in rl-zoo3's registry, our yaml files, its trainer.

rl-zoo3 has no plugin hook: its ``--algo`` choices come from ``rl_zoo3.ALGOS`` when its train
script builds its parser. :func:`register_with_zoo` adds ``repmt_sac`` and ``ctrl_sac`` there
(and their Optuna samplers); :func:`train` then runs rl-zoo3's trainer with every flag passed
through, and with ``-conf`` pointing at this package's yaml file for the algorithm unless the
user gives one.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_repmt.algorithms import ALGORITHMS, get
from sb3_repmt.common.config_files import read_zoo_config, safe_load_yaml, safe_policy_kwargs
from sb3_repmt.common.recipes import get_recipe

__all__ = [
    "FINE_TUNE_KEYS",
    "ZOO_ALGOS",
    "enjoy",
    "hyperparams_path",
    "make_model",
    "model_settings",
    "read_hyperparams",
    "read_zoo_config",
    "register_with_zoo",
    "settings_record",
    "train",
    "zoo_argv",
    "zoo_schedule",
]

HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"
# The algorithms rl-zoo3 lacks, which register_with_zoo adds (from the registry).
ZOO_ALGOS = tuple(name for name, spec in ALGORITHMS.items() if spec.zoo_custom)

# Representation hyperparameters the Optuna sampler adds to SAC's.
_FEATURE_DIMS = (64, 128, 256)
# policy_kwargs entries that describe the env's observation, not hyperparameters: an Optuna
# trial keeps the yaml entry's (rl-zoo3 replaces the entry's policy_kwargs by the sampled ones,
# and the defaults of RepMTPolicy's keys are not the yaml's state keys).
OBSERVATION_KEY_OPTIONS = ("state_keys", "task_keys")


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


def _sample_representation_params(trial: Any, params: dict[str, Any]) -> dict[str, Any]:
    feature_dim = trial.suggest_categorical("feature_dim", list(_FEATURE_DIMS))
    params["policy_kwargs"] = {**params.get("policy_kwargs", {}), "feature_dim": feature_dim}
    params["feature_coef"] = trial.suggest_float("feature_coef", 0.1, 10.0, log=True)
    params["feature_steps"] = trial.suggest_int("feature_steps", 1, 2)
    return params


def sample_representation_sac_params(
    trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """rl-zoo3 Optuna sampler: SAC's hyperparameters plus the representation ones
    (``feature_dim``, ``feature_coef``, ``feature_steps``)."""
    from rl_zoo3.hyperparams_opt import sample_sac_params

    params = sample_sac_params(trial, n_actions, n_envs, additional_args)
    return _sample_representation_params(trial, params)


def convert_representation_sac_params(sampled: dict[str, Any]) -> dict[str, Any]:
    """rl-zoo3 converter from the raw Optuna parameters of a trial to hyperparameters."""
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

    extra = ("feature_dim", "feature_coef", "feature_steps")
    params = convert_offpolicy_params({k: v for k, v in sampled.items() if k not in extra})
    if "feature_dim" in sampled:
        params["policy_kwargs"] = {
            **params.get("policy_kwargs", {}),
            "feature_dim": sampled["feature_dim"],
        }
    params.update({k: sampled[k] for k in extra[1:] if k in sampled})
    return params


def register_with_zoo() -> None:
    """Add ``repmt_sac`` and ``ctrl_sac`` to rl-zoo3's algorithms, samplers and converters."""
    try:
        from rl_zoo3 import hyperparams_opt
        from rl_zoo3.utils import ALGOS
    except ImportError as error:
        raise ImportError(
            f"rl-zoo3 is needed for this command ({error}); install it with "
            "pip install 'sb3-repmt[zoo]'"
        ) from None
    for algo in ZOO_ALGOS:
        ALGOS[algo] = ALGORITHMS[algo].algorithm_class()
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = sample_representation_sac_params
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = convert_representation_sac_params


def _flag_value(argv: Sequence[str], *names: str) -> str | None:
    for i, arg in enumerate(argv):
        for name in names:
            if arg == name and i + 1 < len(argv):
                return argv[i + 1]
            if arg.startswith(name + "="):
                return arg.split("=", 1)[1]
    return None


def zoo_argv(argv: Sequence[str]) -> list[str]:
    """rl-zoo3 train arguments: ``argv`` plus ``-conf`` for our yaml when the user gave none.

    Our yaml is used for ``repmt_sac`` and ``ctrl_sac`` always, and for ``sac`` when the env
    has an entry in it (``MultiTaskQuad-v0``).

    The yaml file that rl-zoo3 will read is checked first: its ``policy_kwargs`` strings, which
    rl-zoo3 runs through ``eval``, must pass
    :func:`~sb3_repmt.common.config_files.safe_policy_kwargs`.
    A budget (``-n`` or the yaml's ``n_timesteps``) at or below ``learning_starts`` makes no
    update at all: a warning says so.

    :raises ValueError: if ``-i/--trained-agent`` holds a model of another algorithm, or the
        yaml file asks for code to run.
    """
    from sb3_repmt.algorithms import detect_algorithm

    args = list(argv)
    algo = _flag_value(args, "--algo") or "ppo"
    env_id = _flag_value(args, "--env") or "CartPole-v1"
    trained = _flag_value(args, "-i", "--trained-agent")
    if trained:
        found = detect_algorithm(trained)
        if found != algo:
            raise ValueError(f"--trained-agent {trained!r} holds a {found} model, not {algo}")
    conf = _flag_value(args, "-conf", "--conf-file")
    if conf is None and hyperparams_path(algo).is_file():
        entries = safe_load_yaml(hyperparams_path(algo).read_text(), str(hyperparams_path(algo)))
        if algo in ZOO_ALGOS or env_id in entries:
            conf = str(hyperparams_path(algo))
            args += ["-conf", conf]
    if conf is not None and Path(conf).suffix in (".yml", ".yaml") and Path(conf).is_file():
        _check_zoo_yaml(Path(conf), env_id, args)
    return args


def _check_zoo_yaml(path: Path, env_id: str, args: Sequence[str]) -> None:
    """Refuse code in the yaml rl-zoo3 will read; warn when the budget makes no update."""
    entries = safe_load_yaml(path.read_text(), str(path))
    if not isinstance(entries, dict):
        raise ValueError(f"{path} must map env ids to hyperparameters")
    for name, entry in entries.items():
        if isinstance(entry, dict) and isinstance(entry.get("policy_kwargs"), str):
            safe_policy_kwargs(entry["policy_kwargs"], f"{path}: {name}: policy_kwargs")
    entry = entries.get(env_id)
    if not isinstance(entry, dict):
        return
    steps = _flag_value(args, "-n", "--n-timesteps") or entry.get("n_timesteps")
    learning_starts = entry.get("learning_starts", 100)  # SB3 SAC's default
    params = list(args)
    for i, arg in enumerate(params):
        if arg.startswith("learning_starts:") and any(p == "-params" for p in params[:i]):
            learning_starts = arg.split(":", 1)[1]
    try:
        steps_value, starts_value = int(float(steps)), int(float(learning_starts))
    except (TypeError, ValueError):
        return
    if steps_value > 0 and steps_value <= starts_value:
        print(
            f"warning: {steps_value} steps is not more than learning_starts {starts_value}: the "
            "model collects data and makes no update (give a larger -n, or "
            "-params learning_starts:N)",
            file=sys.stderr,
        )


def _keeping_observation_keys(sampler: Any, policy_kwargs: dict[str, Any]) -> Any:
    """The rl-zoo3 Optuna ``sampler`` with the observation keys of ``policy_kwargs`` (a yaml
    entry's ``state_keys`` and ``task_keys``) added to the ``policy_kwargs`` it samples."""
    keys = {key: policy_kwargs[key] for key in OBSERVATION_KEY_OPTIONS if key in policy_kwargs}
    if not keys:
        return sampler

    def sample(trial: Any, n_actions: int, n_envs: int, additional_args: Any) -> dict[str, Any]:
        params = sampler(trial, n_actions, n_envs, additional_args)
        params["policy_kwargs"] = {**keys, **(params.get("policy_kwargs") or {})}
        return params

    return sample


def _entry_policy_kwargs(args: Sequence[str]) -> dict[str, Any]:
    """The ``policy_kwargs`` of the yaml entry that rl-zoo3 will read for ``args`` (empty when
    there is none)."""
    conf = _flag_value(args, "-conf", "--conf-file")
    env_id = _flag_value(args, "--env") or "CartPole-v1"
    if conf is None or Path(conf).suffix not in (".yml", ".yaml") or not Path(conf).is_file():
        return {}
    entries = safe_load_yaml(Path(conf).read_text(), conf)
    entry = entries.get(env_id) if isinstance(entries, dict) else None
    policy_kwargs = entry.get("policy_kwargs") if isinstance(entry, dict) else None
    if isinstance(policy_kwargs, str):
        policy_kwargs = safe_policy_kwargs(policy_kwargs, f"{conf}: {env_id}: policy_kwargs")
    return policy_kwargs if isinstance(policy_kwargs, dict) else {}


def train(argv: Sequence[str]) -> None:
    """Run rl-zoo3's trainer (``python -m rl_zoo3.train`` flags) with our algorithms.

    Hyperparameter search (``-optimize``) keeps the yaml entry's observation keys
    (``state_keys``, ``task_keys``) in every trial's ``policy_kwargs``.
    """
    register_with_zoo()
    args = zoo_argv(argv)
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.train import train as zoo_train

    samplers = dict(hyperparams_opt.HYPERPARAMS_SAMPLER)
    entry_kwargs = _entry_policy_kwargs(args)
    for algo in ZOO_ALGOS:
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = _keeping_observation_keys(
            samplers[algo], entry_kwargs
        )
    saved = sys.argv
    sys.argv = ["sb3-repmt train", *args]
    try:
        zoo_train()
    finally:
        sys.argv = saved
        hyperparams_opt.HYPERPARAMS_SAMPLER.update(samplers)


def _run_zoo_script(prog: str, argv: Sequence[str], run: Any) -> None:
    saved = sys.argv
    sys.argv = [prog, *argv]
    try:
        run()
    finally:
        sys.argv = saved


def enjoy(argv: Sequence[str]) -> None:
    """Run rl-zoo3's enjoy script (``python -m rl_zoo3.enjoy`` flags: ``--algo``, ``--env``,
    ``-f``, ``--exp-id``, ``-n``, ``--no-render``, ...) with our algorithms registered."""
    register_with_zoo()
    from rl_zoo3.enjoy import enjoy as zoo_enjoy

    _run_zoo_script("sb3-repmt enjoy", argv, zoo_enjoy)


# Keys of an rl-zoo entry that are not constructor arguments of the model.
_ZOO_ONLY_KEYS = ("n_timesteps", "n_envs", "env_kwargs", "policy", "normalize", "env_wrapper")
# Keys of a *_finetune.yml entry that are arguments of sb3_repmt.fine_tune, not of the model.
FINE_TUNE_KEYS = ("recipe",)
# Entry keys that may hold an rl-zoo schedule string ("lin_<initial value>").
_SCHEDULE_KEYS = ("learning_rate",)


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


def _check_entry_keys(algo: str, model_kwargs: dict[str, Any], finetune: bool, where: str) -> None:
    """Refuse the keys of a yaml entry that nothing reads: a pretraining file's that are not
    constructor arguments, a fine-tuning file's that are not fine-tuning settings."""
    if finetune:
        unknown = sorted(set(model_kwargs) - {"learning_starts"})
        reason = (
            f"are not fine-tuning settings (a fine-tuning file sets "
            f"{[*_ZOO_ONLY_KEYS[:3], 'learning_starts', *FINE_TUNE_KEYS]}; the other options of "
            "sb3-repmt 0.1 are fine-tuning recipes in 1.0, or were removed: commit a271630 has "
            "them)"
        )
    else:
        accepted = inspect.signature(get(algo).algorithm_class().__init__).parameters
        unknown = sorted(set(model_kwargs) - set(accepted))
        reason = (
            f"are not arguments of {algo}'s constructor (options that sb3-repmt 1.0 removed are "
            "in commit a271630)"
        )
    if unknown:
        raise ValueError(f"{where}: {unknown} {reason}")


def model_settings(
    algo: str,
    env_id: str = "MultiTaskQuad-v0",
    finetune: bool = False,
    conf_dir: str | Path | None = None,
) -> dict[str, Any]:
    """The shipped yaml entry of ``algo`` split as a Python user needs it.

    :param conf_dir: a folder whose ``<algo>[_finetune].yml`` replaces the shipped file.
    :return: ``{"policy", "n_timesteps", "n_envs", "env_kwargs", "model_kwargs", "recipe"}``
        where ``policy`` is the yaml's policy name, ``model_kwargs`` the constructor arguments
        (``policy_kwargs`` evaluated as rl-zoo does, with ``nn``, ``th`` and ``np`` in scope) and
        ``recipe`` the fine-tuning recipe a fine-tuning yaml (``finetune=True``) names
        (:mod:`sb3_repmt.common.recipes`; None when it names none). A ``learning_rate`` of the
        form ``"lin_<value>"`` (rl-zoo's linear schedule) becomes an SB3 schedule
        (:func:`zoo_schedule`).
    :raises ValueError: for a file without an entry of ``env_id``, or an unknown recipe.
    """
    entry = read_hyperparams(algo, env_id, finetune, conf_dir)
    path = hyperparams_path(algo, finetune, conf_dir)
    for key in _SCHEDULE_KEYS:
        if key in entry:
            entry[key] = zoo_schedule(entry[key], f"{path}: {env_id}: {key}")
    not_model = (*_ZOO_ONLY_KEYS, *(FINE_TUNE_KEYS if finetune else ()))
    model_kwargs = {k: v for k, v in entry.items() if k not in not_model}
    _check_entry_keys(algo, model_kwargs, finetune, f"{path}: {env_id}")
    if isinstance(model_kwargs.get("policy_kwargs"), str):
        where = f"{path}: {env_id}: policy_kwargs"
        model_kwargs["policy_kwargs"] = safe_policy_kwargs(model_kwargs["policy_kwargs"], where)
    recipe = entry.get("recipe") if finetune else None
    if recipe is not None:
        try:
            get_recipe(recipe)
        except ValueError as error:
            raise ValueError(f"{path}: {env_id}: recipe: {error}") from None
    return {
        "policy": entry.get("policy"),
        "n_timesteps": int(float(entry.get("n_timesteps", 0))),
        "n_envs": int(entry.get("n_envs", 1)),
        "env_kwargs": dict(entry.get("env_kwargs") or {}),
        "model_kwargs": model_kwargs,
        "recipe": recipe,
    }


def make_model(
    algo: str,
    env_id: str = "MultiTaskQuad-v0",
    seed: int | None = None,
    n_envs: int | None = None,
    conf_dir: str | Path | None = None,
    **overrides: Any,
) -> Any:
    """A model of ``algo`` at its shipped settings (:func:`model_settings`), on a vectorised env
    of ``env_id`` made as the yaml says (``n_envs``, ``env_kwargs``, and for CrossQ the
    ``FlattenObservation`` wrapper), both seeded with ``seed``.

    ``RepMTSAC.from_hyperparams()`` and ``CTRLSAC.from_hyperparams()`` call this.

    :param n_envs: the number of envs (None: the yaml's)
    :param conf_dir: a folder whose ``<algo>.yml`` replaces the shipped file
    :param overrides: constructor arguments that replace the yaml's
    """

    spec = get(algo)
    settings = model_settings(algo, env_id, conf_dir=conf_dir)
    n_envs = settings["n_envs"] if n_envs is None else n_envs
    env = spec.make_env(env_id, n_envs, seed, settings["env_kwargs"])
    kwargs = {**settings["model_kwargs"], **overrides}
    return spec.algorithm_class()(settings["policy"], env, seed=seed, **kwargs)


def settings_record(settings: Any) -> Any:
    """:func:`model_settings` (or any nest of them) as JSON-ready data, for the protocol's files.

    Classes (``activation_fn=nn.Tanh``) become their dotted names, non-finite floats None, tuples
    lists, and any other object its ``repr``, so that two records compare equal exactly when the
    settings are the same.
    """
    import json

    from sb3_repmt.common.utils import json_safe

    def name(value: Any) -> str:
        if isinstance(value, type):
            return f"{value.__module__}.{value.__qualname__}"
        return repr(value)

    return json_safe(json.loads(json.dumps(settings, default=name)))
