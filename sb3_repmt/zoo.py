"""rl-zoo3 integration: our algorithms in rl-zoo3's registry, our yaml files, its trainer.

rl-zoo3 has no plugin hook: its ``--algo`` choices come from ``rl_zoo3.ALGOS`` when its train
script builds its parser. :func:`register_with_zoo` adds ``repmt_sac`` and ``ctrl_sac`` there
(and their Optuna samplers); :func:`train` then runs rl-zoo3's trainer with every flag passed
through, and with ``-conf`` pointing at this package's yaml file for the algorithm unless the
user gives one.

rl-zoo3 opens some files in ways that run code from them: ``train -i`` loads the model with
SB3's unpickling, and the ``replay_buffer.pkl`` and ``vecnormalize.pkl`` beside it by unpickling;
``enjoy`` loads the model the same way, its ``vecnormalize.pkl`` too, and its saved
``config.yml`` and ``args.yml`` with yaml's unsafe loader. Both are refused in one line unless
``--trust-model`` (taken out before rl-zoo3 reads the arguments) says the files are trusted.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_repmt.algorithms import ALGORITHMS, get
from sb3_repmt.common.recipes import get_recipe
from sb3_repmt.hyperparams import (
    FINE_TUNE_KEYS,
    HYPERPARAMS_DIR,
    entry_settings,
    hyperparams_path,
    read_hyperparams,
    read_zoo_config,
    safe_load_yaml,
    safe_policy_kwargs,
    zoo_schedule,
)

__all__ = [
    "FINE_TUNE_KEYS",
    "HYPERPARAMS_DIR",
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

# The algorithms rl-zoo3 lacks, which register_with_zoo adds (from the registry).
ZOO_ALGOS = tuple(name for name, spec in ALGORITHMS.items() if spec.zoo_custom)

# Representation hyperparameters the Optuna sampler adds to SAC's.
_FEATURE_DIMS = (64, 128, 256)
# policy_kwargs entries that describe the env's observation, not hyperparameters: an Optuna
# trial keeps the yaml entry's (rl-zoo3 replaces the entry's policy_kwargs by the sampled ones,
# and the defaults of RepMTPolicy's keys are not the yaml's state keys).
OBSERVATION_KEY_OPTIONS = ("state_keys", "task_keys")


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


TRUST_FLAG = "--trust-model"


def _trusted(args: list[str]) -> bool:
    """Whether ``args`` holds :data:`TRUST_FLAG`; takes it out (rl-zoo3 has no such flag)."""
    found = TRUST_FLAG in args
    args[:] = [arg for arg in args if arg != TRUST_FLAG]
    return found


def _trained_agent_files(trained: str, env_id: str) -> list[str]:
    """What rl-zoo3's ``train -i`` unpickles: the model, and beside it the replay buffer and the
    VecNormalize statistics when there are."""
    folder = Path(trained).parent
    beside = [folder / "replay_buffer.pkl", folder / env_id / "vecnormalize.pkl"]
    return [trained, *(str(path) for path in beside if path.is_file())]


def zoo_argv(argv: Sequence[str]) -> list[str]:
    """rl-zoo3 train arguments: ``argv`` plus ``-conf`` for our yaml when the user gave none.

    Our yaml is used for ``repmt_sac`` and ``ctrl_sac`` always, and for ``sac`` when the env
    has an entry in it (``MultiTaskQuad-v0``).

    The yaml file that rl-zoo3 will read is checked first: its ``policy_kwargs`` strings, which
    rl-zoo3 runs through ``eval``, must pass
    :func:`~sb3_repmt.common.config_files.safe_policy_kwargs`.
    A budget (``-n`` or the yaml's ``n_timesteps``) at or below ``learning_starts`` makes no
    update at all: a warning says so.

    ``-i/--trained-agent`` needs ``--trust-model`` (taken out of the arguments): rl-zoo3 loads
    the model, and the ``replay_buffer.pkl`` and ``<env>/vecnormalize.pkl`` beside it, by
    unpickling them.

    :raises ValueError: if ``-i/--trained-agent`` is given without ``--trust-model`` or holds a
        model of another algorithm, or the yaml file asks for code to run.
    """
    from sb3_repmt.algorithms import detect_algorithm

    args = list(argv)
    trusted = _trusted(args)
    algo = _flag_value(args, "--algo") or "ppo"
    env_id = _flag_value(args, "--env") or "CartPole-v1"
    trained = _flag_value(args, "-i", "--trained-agent")
    if trained:
        found = detect_algorithm(trained)  # from the file's JSON data: nothing unpickled
        if found != algo:
            raise ValueError(f"--trained-agent {trained!r} holds a {found} model, not {algo}")
    if trained and not trusted:
        files = ", ".join(_trained_agent_files(trained, env_id))
        raise ValueError(
            f"--trained-agent: rl-zoo3 loads {files} by unpickling, which runs code from the "
            f"files; pass {TRUST_FLAG} if you trust them (sb3-repmt finetune loads a model "
            "without unpickling)"
        )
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
    ``-f``, ``--exp-id``, ``-n``, ``--no-render``, ...) with our algorithms registered.

    It needs ``--trust-model`` (taken out of the arguments; not for ``-h``): rl-zoo3's script
    loads the model and its ``vecnormalize.pkl`` by unpickling, and its saved ``config.yml`` and
    ``args.yml`` with yaml's unsafe loader, all of which run code from the files.

    :raises ValueError: without ``--trust-model``.
    """
    args = list(argv)
    if not _trusted(args) and not {"-h", "--help"} & set(args):
        raise ValueError(
            "enjoy: rl-zoo3 loads the model and its vecnormalize.pkl by unpickling and its "
            "config.yml and args.yml with yaml's unsafe loader, which run code from the files; "
            f"pass {TRUST_FLAG} if you trust the -f folder (sb3-repmt evaluate and render load a "
            "model without unpickling)"
        )
    register_with_zoo()
    from rl_zoo3.enjoy import enjoy as zoo_enjoy

    _run_zoo_script("sb3-repmt enjoy", args, zoo_enjoy)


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
    settings = entry_settings(algo, get(algo).algorithm_class(), env_id, finetune, conf_dir)
    recipe = settings["recipe"]
    if recipe is not None:
        try:
            get_recipe(recipe)
        except ValueError as error:
            path = hyperparams_path(algo, finetune, conf_dir)
            raise ValueError(f"{path}: {env_id}: recipe: {error}") from None
    return settings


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

    (``RepMTSAC.from_hyperparams()`` and ``CTRLSAC.from_hyperparams()`` build the same model
    from :mod:`sb3_repmt.hyperparams`, without rl-zoo3.)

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
