"""The one registry of the algorithms this package trains, evaluates and compares.

Every other module (the protocol, the report, the CLI, the rl-zoo3 integration, model loading)
reads what an algorithm is from :data:`ALGORITHMS`: its rl-zoo name, its label in tables and
figures, its class, whether it has a representation to freeze when fine-tuning, how to tell its
model files apart, and its colour. Adding an algorithm is one entry here (plus its yaml files).

Which algorithm wrote a model file is read from the policy class recorded in the zip's JSON
metadata, without unpickling anything. Loading a model does unpickle it with cloudpickle: only
load model files you trust, as with any SB3 model.
"""

from __future__ import annotations

import importlib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_repmt.common.utils import model_path as _model_path
from sb3_repmt.common.utils import read_saved_data

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm


@dataclass(frozen=True)
class AlgorithmSpec:
    """What the package knows about one algorithm.

    :param name: the rl-zoo name (``--algo``, ``--methods``, yaml file names).
    :param label: the name in tables and figures.
    :param class_path: ``"module:Class"`` of the SB3 algorithm class (imported on first use).
    :param policy_modules: modules of the policy classes its model files record.
    :param has_representation: whether fine-tuning freezes a representation (phi, mu); the
        others are fine-tuned in full.
    :param zoo_custom: whether rl-zoo3 lacks it, so :func:`sb3_repmt.zoo.register_with_zoo` adds
        it (with the representation Optuna sampler).
    :param color: its matplotlib colour, the same in every figure.
    :param flatten_observation: whether it learns on flat observations (its policy takes no
        Dict): its envs are wrapped in gymnasium's ``FlattenObservation`` (its yaml names the
        same ``env_wrapper`` for rl-zoo3), and its models are evaluated through
        :class:`sb3_repmt.harness.evaluation.FlattenedObservationPolicy`.
    """

    name: str
    label: str
    class_path: str
    policy_modules: tuple[str, ...]
    has_representation: bool
    zoo_custom: bool
    color: str
    flatten_observation: bool = False

    def algorithm_class(self) -> type[BaseAlgorithm]:
        """The SB3 algorithm class (imports its module)."""
        module, _, attribute = self.class_path.partition(":")
        return getattr(importlib.import_module(module), attribute)  # type: ignore[no-any-return]

    def make_env(
        self, env_id: str, n_envs: int, seed: int | None, env_kwargs: dict[str, Any]
    ) -> Any:
        """SB3's ``make_vec_env`` of ``env_id`` for this algorithm (with its
        :meth:`env_wrapper`)."""
        from stable_baselines3.common.env_util import make_vec_env

        return make_vec_env(
            env_id,
            n_envs=n_envs,
            seed=seed,
            env_kwargs=env_kwargs,
            wrapper_class=self.env_wrapper(),
        )

    def env_wrapper(self) -> type[Any] | None:
        """The gymnasium wrapper its training envs need (``wrapper_class`` of SB3's
        ``make_vec_env``), or None."""
        if not self.flatten_observation:
            return None
        from gymnasium.wrappers import FlattenObservation

        return FlattenObservation


ALGORITHMS: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in (
        AlgorithmSpec(
            name="repmt_sac",
            label="RepMT-SAC",
            class_path="sb3_repmt.repmt_sac:RepMTSAC",
            policy_modules=("sb3_repmt.repmt_sac.policies",),
            has_representation=True,
            zoo_custom=True,
            color="tab:blue",
        ),
        AlgorithmSpec(
            name="ctrl_sac",
            label="CTRL-SAC",
            class_path="sb3_repmt.ctrl_sac:CTRLSAC",
            policy_modules=("sb3_repmt.ctrl_sac.policies",),
            has_representation=True,
            zoo_custom=True,
            color="tab:orange",
        ),
        AlgorithmSpec(
            name="sac",
            label="SAC",
            class_path="stable_baselines3:SAC",
            policy_modules=("stable_baselines3.sac.policies",),
            has_representation=False,
            zoo_custom=False,
            color="tab:green",
        ),
        AlgorithmSpec(
            name="tqc",
            label="TQC",
            class_path="sb3_contrib:TQC",
            policy_modules=("sb3_contrib.tqc.policies",),
            has_representation=False,
            zoo_custom=False,
            color="tab:red",
        ),
        AlgorithmSpec(
            name="crossq",
            label="CrossQ",
            class_path="sb3_contrib:CrossQ",
            policy_modules=("sb3_contrib.crossq.policies",),
            has_representation=False,
            zoo_custom=False,
            color="tab:purple",
            flatten_observation=True,  # sb3-contrib 2.9's CrossQ has only MlpPolicy
        ),
    )
}


def names() -> list[str]:
    """The algorithm names, in the registry's order."""
    return list(ALGORITHMS)


def get(name: str) -> AlgorithmSpec:
    """The entry of ``name``.

    :raises ValueError: for an unknown name (the message lists the accepted ones).
    """
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown algorithm {name!r}; accepted: {names()}") from None


def label(name: str) -> str:
    """The table and figure label of ``name``."""
    return get(name).label


def algorithm_classes() -> dict[str, type[BaseAlgorithm]]:
    """Every algorithm's class, by name (imports them all)."""
    return {name: spec.algorithm_class() for name, spec in ALGORITHMS.items()}


def detect_algorithm(path: str | Path) -> str:
    """The algorithm name of a model file, read from its metadata (nothing is unpickled).

    :raises FileNotFoundError: if there is no such file.
    :raises ValueError: if the file is not an SB3 model of one of these algorithms.
    """
    data = read_saved_data(path)
    path = _model_path(path)
    try:
        module = data["policy_class"]["__module__"]
    except (KeyError, TypeError) as error:
        raise ValueError(f"{str(path)!r} is not a Stable-Baselines3 model file ({error})") from None
    for spec in ALGORITHMS.values():
        if module in spec.policy_modules:
            return spec.name
    raise ValueError(
        f"{str(path)!r} holds a model with a policy from {module!r}; accepted: models of {names()}"
    )


def load_model(
    path: str | Path, expected_algo: str | None = None, trusted: bool = False, **load_kwargs: Any
) -> tuple[str, BaseAlgorithm]:
    """Load a model file with the class of the algorithm that saved it, without unpickling
    anything unless ``trusted``.

    SB3's model files hold cloudpickled attributes, and unpickling runs code from the file. By
    default every pickled attribute is rebuilt from the file's plain fields, the algorithm class
    and the env instead (:mod:`sb3_repmt.safe_load`, which lists them and the run-time caches
    that start empty); a file with an attribute that cannot be rebuilt so is refused in one line
    naming it. The files this package writes load this way with the same parameters,
    predictions and hyperparameters as SB3's own ``load``.

    :param path: the model zip.
    :param expected_algo: if given, raise ``ValueError`` unless the file holds this algorithm.
    :param trusted: load with SB3's unpickling (only for files you trust).
    :param load_kwargs: passed to ``load`` (``env``, ``device``, ``custom_objects``, ...).
    :return: the algorithm name and the model.
    :raises ValueError: if the file is not a model of a registered algorithm, is corrupt, or
        (not ``trusted``) holds an attribute that cannot be loaded without unpickling.
    """
    algo = detect_algorithm(path)
    if expected_algo is not None and algo != expected_algo:
        raise ValueError(f"{str(path)!r} holds a {algo} model, not a {expected_algo} model")
    algorithm = get(algo).algorithm_class()
    file = _model_path(path)
    if not trusted:
        from sb3_repmt.safe_load import safe_custom_objects

        env = load_kwargs.get("env")
        rebuilt = safe_custom_objects(file, algorithm, env=env)
        load_kwargs["custom_objects"] = {**rebuilt, **(load_kwargs.get("custom_objects") or {})}
    try:
        model = algorithm.load(file, **load_kwargs)
    except (zipfile.BadZipFile, EOFError, RuntimeError, KeyError, OSError) as error:
        raise ValueError(
            f"{str(path)!r} could not be loaded as a {algo} model ({type(error).__name__}: "
            f"{error}); the file may be truncated or corrupt"
        ) from None
    return algo, model
