"""SAC with a critic linear in contrastively learned features: what RepMT-SAC and CTRL-SAC share.

The training step, ``freeze_representation()``, ``fine_tune()``, saving and the one-liner
constructor live here; the two algorithms differ only in their policy (what phi, mu and w see).
"""

import io
import os
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule, TrainFrequencyUnit
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from torch.nn import functional as F

from sb3_repmt.common.contrastive import contrastive_loss, feature_spread
from sb3_repmt.common.finetune import fine_tune
from sb3_repmt.common.networks import EnsembleLinear
from sb3_repmt.common.policies import MuNetwork, RepresentationCritic, RepresentationSACPolicy
from sb3_repmt.common.utils import check_float, check_int, resolve_policy_and_env

SelfRepresentationSAC = TypeVar("SelfRepresentationSAC", bound="RepresentationSAC")

ACTOR_LOSSES = ("sac", "awac")
AWAC_ADVANTAGES = ("q", "target")
CONTRASTIVE_MEMBERS = ("all", "one")
# Largest advantage weight of the AWAC actor loss (as in AWAC and IQL: keeps one lucky
# transition from dominating the batch).
AWAC_MAX_WEIGHT = 100.0

PARAMETERS_DOC = """
    :param policy: the policy (an alias such as ``"{policy}"``, or a class). When ``env`` is not
        given, an environment (a registered id or an instance) is accepted here instead and the
        default policy is used: ``{algo}("MultiTaskQuad-v0")``.
    :param env: the environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for Adam, the same for every network (actor, w, phi, mu,
        the entropy coefficient) unless ``actor_learning_rate`` is given; it can be a function of
        the current progress remaining (from 1 to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning
        starts
    :param batch_size: minibatch size of each gradient step; also the number B of candidates in the
        contrastive loss (B - 1 negatives per positive)
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) of the target critic
        (phi and w)
    :param gamma: the discount factor
    :param train_freq: update the model every ``train_freq`` steps. Alternatively pass a tuple of
        frequency and unit like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: how many gradient steps to do after each rollout (see ``train_freq``);
        ``-1`` means as many gradient steps as steps done in the environment during the rollout
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: replay buffer class to use (None: ``DictReplayBuffer`` for Dict
        observations, ``ReplayBuffer`` otherwise)
    :param replay_buffer_kwargs: keyword arguments to pass to the replay buffer on creation
    :param optimize_memory_usage: enable a memory efficient variant of the replay buffer
        (not available with Dict observations)
    :param ent_coef: entropy regularization coefficient alpha; ``"auto"`` learns it
        (``"auto_0.1"`` starts it at 0.1)
    :param target_update_interval: update the target network every ``target_update_interval``
        gradient steps
    :param target_entropy: target entropy when learning ``ent_coef`` (``"auto"``: -dim(A))
    :param use_sde: whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: sample a new noise matrix every n steps when using gSDE
        (-1: only at the beginning of the rollout)
    :param use_sde_at_warmup: whether to use gSDE instead of uniform sampling during the warm up
        phase (before learning starts)
    :param stats_window_size: window size for the rollout logging (number of episodes averaged)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy on creation, e.g. ``net_arch``,
        ``feature_dim``, ``state_keys``{task_keys_doc}; see :class:`{policy}`
    :param verbose: verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...) on which the code should be run; ``"auto"`` uses the GPU
        if possible
    :param feature_coef: weight of the contrastive feature loss in phi's loss
        ``td_loss + feature_coef * feature_loss`` (mu's gradient is scaled by it too)
    :param feature_steps: contrastive updates of (phi, mu) per gradient step, on the same batch;
        the last one shares phi's forward pass with the TD loss, the others come before it.
        0 turns the feature loss off.
    :param contrastive_members: with one phi per critic (``independent_phi``), which phis the
        contrastive loss fits at each gradient step: ``"one"`` (default: one phi per step, in
        turn; the same expected gradient per phi as ``"all"``, at 1/n of the cost of the B x B
        logits) or ``"all"`` (the mean of every phi's loss, every step: how models saved before
        this option were trained); no effect with a shared phi
    :param td_updates_phi: whether the TD loss also trains phi (the paper: phi "is learned jointly
        with the TD loss"); False stops the TD gradient at phi, so only the contrastive loss
        shapes it
    :param contrastive_temperature: temperature of the contrastive loss (its logits
        ``<phi, mu>`` are divided by it); not to be confused with SAC's entropy coefficient
        ``ent_coef``
    :param q_target_bounds: bounds of the TD target. None (default): no bound. ``(low, high)``:
        targets are clipped to this range. ``"auto"``: the upper bound implied by the reward
        range of the env (its ``reward_bounds`` attribute, ``(r_min, r_max)``):
        ``(r_max + gamma * alpha * |A| log 2) / (1 - gamma)``, the soft return of a policy that
        earns ``r_max`` and has the largest entropy a distribution on ``[-1, 1]^|A|`` can have;
        the lower bound ``r_min / (1 - gamma)`` is applied only with a fixed ``ent_coef`` of 0
        (the entropy term of a soft target has no lower bound)
    :param actor_loss: ``"sac"`` (the reparametrised SAC step, ``alpha log pi - min_i Q_i``) or
        ``"awac"``: advantage-weighted regression on the replay actions,
        ``-exp(A(s, a) / awac_temperature) log pi(a | s)`` with ``A = min_i Q_i(s, a) -
        min_i Q_i(s, a_pi)``, which never follows dQ/da outside the data (for fine-tuning on
        frozen features, see :meth:`fine_tune`)
    :param awac_temperature: temperature of the advantage weights of ``actor_loss="awac"``
        (the weights are clipped at ``AWAC_MAX_WEIGHT``)
    :param awac_advantage: what the AWAC advantage compares with ``min_i Q_i(s, a_pi)``: ``"q"``
        the critics' value of the replay action, ``min_i Q_i(s, a)``; ``"target"`` the replay
        sample's TD target (its observed reward(s), then the target critics' soft value; with an
        n-step buffer, n observed rewards), so that the ranking of the replay actions rests on
        what they earned rather than on the critic's action dependence alone
        (``benchmarks/advantage_probe.py`` measures both against the simulator)
    :param max_grad_norm: clip the gradient norm of each optimizer's parameters (the heads w,
        the representation phi and mu, the actor) to this value before its step, as the paper
        authors' code does (at 1.0); the norms before clipping are logged
        (``train/grad_norm_critic``, ``train/grad_norm_representation``,
        ``train/grad_norm_actor``). None (default): no clipping
    :param policy_delay: the actor (and the entropy coefficient) is updated once every
        ``policy_delay`` gradient steps, the critic and the representation at every one (as in
        TD3; the paper authors' code ran 6 critic steps per actor step). 1 (default): every step
    :param feature_interval: the contrastive loss (phi's and mu's fit of ``<phi, mu>``) runs on
        one gradient step in every ``feature_interval`` (counted across ``train()`` calls); on
        the others phi learns from the TD loss alone and mu does not move, which saves mu's
        forward and backward pass and the B x B logits (the paper authors' code ran one feature
        step per 6 critic steps). 1 (default): every step. With ``contrastive_members="one"``
        the phis take their contrastive turns in order over the steps that have one
    :param actor_learning_rate: learning rate of the actor's optimizer (a number or a schedule
        of the progress remaining); None (default): ``learning_rate``. Logged as
        ``train/actor_learning_rate`` when set
    :param temperature: deprecated name of ``contrastive_temperature`` (a ``DeprecationWarning``)
    :param _init_setup_model: whether or not to build the network at the creation of the instance
"""


# Attributes added after model files were first saved, with the behaviour those files were
# trained with (load() applies it when the file does not hold the attribute).
LEGACY_DEFAULTS: dict[str, Any] = {"contrastive_members": "all"}


def _saved_attribute_names(path: Any) -> set[str] | None:
    """The attribute names saved in the model zip at ``path`` (nothing unpickled), or None when
    ``path`` is not a readable model file (or a file-like object)."""
    if not isinstance(path, str | os.PathLike):
        return None
    from sb3_repmt.algorithms import read_saved_data

    try:
        return set(read_saved_data(path))
    except (FileNotFoundError, ValueError):
        return None


def _check_actor_loss_name(actor_loss: Any) -> str:
    if actor_loss not in ACTOR_LOSSES:
        raise ValueError(f"actor_loss must be one of {list(ACTOR_LOSSES)}, got {actor_loss!r}")
    return str(actor_loss)


def check_awac_advantage(awac_advantage: Any) -> str:
    """Return ``awac_advantage`` if it is one of ``AWAC_ADVANTAGES``, else raise ``ValueError``."""
    if awac_advantage not in AWAC_ADVANTAGES:
        raise ValueError(
            f"awac_advantage must be one of {list(AWAC_ADVANTAGES)}, got {awac_advantage!r}"
        )
    return str(awac_advantage)


def check_actor_loss(actor_loss: str, awac_temperature: float) -> None:
    """Raise ``ValueError`` for an unknown actor loss or an AWAC temperature that is not a
    finite number > 0."""
    _check_actor_loss_name(actor_loss)
    check_float("awac_temperature", awac_temperature, 0.0, low_open=True)


def _check_contrastive_members(value: Any) -> str:
    if value not in CONTRASTIVE_MEMBERS:
        raise ValueError(
            f"contrastive_members must be one of {list(CONTRASTIVE_MEMBERS)}, got {value!r}"
        )
    return str(value)


def _check_train_freq(train_freq: Any) -> int | tuple[int, str]:
    """``train_freq``: an integer >= 1, or ``(n, "step" | "episode")`` with n >= 1."""
    if isinstance(train_freq, tuple | list):
        # (a TrainFreq of a saved model is a tuple too; SB3 converts the rest)
        units = [unit.value for unit in TrainFrequencyUnit]
        if len(train_freq) != 2 or not (
            train_freq[1] in units or isinstance(train_freq[1], TrainFrequencyUnit)
        ):
            raise ValueError(
                f"train_freq must be an integer >= 1 or a tuple (n, unit) with unit in {units}, "
                f"got {train_freq!r}"
            )
        unit = train_freq[1]
        return (check_int("train_freq[0]", train_freq[0], 1), unit)
    return check_int("train_freq", train_freq, 1)


def _check_ent_coef(ent_coef: Any) -> str | float:
    """``ent_coef``: a finite number >= 0, ``"auto"`` or ``"auto_<initial value > 0>"``."""
    if isinstance(ent_coef, str):
        if ent_coef == "auto":
            return ent_coef
        if ent_coef.startswith("auto_"):
            try:
                initial = float(ent_coef.split("_", 1)[1])
            except ValueError:
                initial = np.nan
            if np.isfinite(initial) and initial > 0:
                return ent_coef
        raise ValueError(
            "ent_coef must be a finite number >= 0, 'auto' or 'auto_<initial value>' with a "
            f"finite initial value > 0 (e.g. 'auto_0.1'), got {ent_coef!r}"
        )
    return check_float("ent_coef", ent_coef, 0.0)


# The checks of the constructor's numeric hyperparameters (RepresentationSAC's own and SAC's
# that SB3 does not check), by name; each returns the value to use.
_HYPERPARAMETER_CHECKS: dict[str, Callable[[Any], Any]] = {
    "learning_rate": lambda v: v if callable(v) else check_float("learning_rate", v, 0.0),
    "buffer_size": lambda v: check_int("buffer_size", v, 1),
    "learning_starts": lambda v: check_int("learning_starts", v, 0),
    "batch_size": lambda v: check_int("batch_size", v, 1),
    "tau": lambda v: check_float("tau", v, 0.0, 1.0),
    "gamma": lambda v: check_float("gamma", v, 0.0, 1.0),
    "train_freq": _check_train_freq,
    "gradient_steps": lambda v: check_int("gradient_steps", v, 1, also=(-1,)),
    "ent_coef": _check_ent_coef,
    "target_update_interval": lambda v: check_int("target_update_interval", v, 1),
    "target_entropy": lambda v: v if v == "auto" else check_float("target_entropy", v),
    "sde_sample_freq": lambda v: check_int("sde_sample_freq", v, -1),
    "stats_window_size": lambda v: check_int("stats_window_size", v, 1),
    "feature_coef": lambda v: check_float("feature_coef", v, 0.0),
    "feature_steps": lambda v: check_int("feature_steps", v, 0),
    "feature_interval": lambda v: check_int("feature_interval", v, 1),
    "contrastive_temperature": lambda v: check_float(
        "contrastive_temperature", v, 0.0, low_open=True
    ),
    "contrastive_members": _check_contrastive_members,
    "q_target_bounds": lambda v: check_q_target_bounds(v),
    "actor_loss": lambda v: _check_actor_loss_name(v),
    "awac_temperature": lambda v: check_float("awac_temperature", v, 0.0, low_open=True),
    "awac_advantage": check_awac_advantage,
    "max_grad_norm": lambda v: (
        None if v is None else check_float("max_grad_norm", v, 0.0, low_open=True)
    ),
    "policy_delay": lambda v: check_int("policy_delay", v, 1),
    "actor_learning_rate": lambda v: (
        v if v is None or callable(v) else check_float("actor_learning_rate", v, 0.0)
    ),
}
CHECKED_HYPERPARAMETERS = tuple(_HYPERPARAMETER_CHECKS)


def check_hyperparameters(values: dict[str, Any]) -> dict[str, Any]:
    """
    Validate constructor hyperparameters of :class:`RepresentationSAC` (any subset of
    ``CHECKED_HYPERPARAMETERS``; other keys are returned unchanged).

    Integers must be integers (Python or numpy, not bool, not float), numbers finite; the
    ``ValueError`` names the parameter, the value and the accepted range. Two checks need two
    values and apply when both are given: the contrastive loss needs ``batch_size >= 2`` (one
    negative per positive) when ``feature_steps > 0``, and ``q_target_bounds="auto"`` needs
    ``gamma < 1`` (its bound is ``... / (1 - gamma)``).

    :return: the values to use (integers as Python ints, numbers as floats)
    """
    checked = {
        name: _HYPERPARAMETER_CHECKS[name](value) if name in _HYPERPARAMETER_CHECKS else value
        for name, value in values.items()
    }
    if checked.get("feature_steps", 0) > 0 and checked.get("batch_size", 2) < 2:
        raise ValueError(
            f"batch_size must be an integer >= 2 when feature_steps > 0 (the contrastive loss "
            f"needs at least one negative per positive), got {checked['batch_size']!r}"
        )
    if checked.get("q_target_bounds") == "auto" and checked.get("gamma", 0.0) >= 1.0:
        raise ValueError(
            "q_target_bounds='auto' bounds the TD target by r_max / (1 - gamma): it needs "
            f"gamma < 1, got gamma={checked['gamma']!r}"
        )
    return checked


def check_q_target_bounds(
    bounds: tuple[float, float] | str | None,
) -> tuple[float, float] | str | None:
    """Validate ``q_target_bounds``: None, ``"auto"`` or ``(low, high)`` with low < high."""
    if bounds is None or bounds == "auto":
        return bounds
    message = f"q_target_bounds must be None, 'auto' or (low, high) with low < high, got {bounds!r}"
    if isinstance(bounds, str):
        raise ValueError(message)
    try:
        low, high = (float(value) for value in bounds)
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if np.isnan(low) or np.isnan(high) or not low < high:
        raise ValueError(message)
    return (low, high)


def _renamed_temperature(temperature: Any, contrastive_temperature: Any) -> Any:
    """The value of the deprecated ``temperature`` argument, with a ``DeprecationWarning``
    (a ``ValueError`` if ``contrastive_temperature`` is also given, with another value)."""
    warnings.warn(
        "temperature is the old name of contrastive_temperature (the temperature of the "
        "contrastive loss, not SAC's entropy coefficient); use contrastive_temperature",
        DeprecationWarning,
        stacklevel=3,
    )
    if contrastive_temperature is not None and contrastive_temperature != temperature:
        raise ValueError(
            f"temperature={temperature!r} and contrastive_temperature="
            f"{contrastive_temperature!r} given: temperature is the deprecated name of "
            "contrastive_temperature; give contrastive_temperature only"
        )
    return temperature


def env_reward_bounds(env: Any) -> tuple[float, float]:
    """The ``reward_bounds`` attribute ``(r_min, r_max)`` of a (vectorised) env."""
    if env is None:
        raise ValueError("q_target_bounds='auto' needs an env with a reward_bounds attribute")
    try:
        bounds = env.get_attr("reward_bounds")[0]
    except AttributeError:
        raise ValueError(
            "q_target_bounds='auto' reads the env's reward_bounds attribute, (r_min, r_max), "
            "which this env does not have; pass q_target_bounds=(low, high) instead"
        ) from None
    r_min, r_max = (float(value) for value in bounds)
    return r_min, r_max


def phi_linear_layers(critic: RepresentationCritic) -> list[int]:
    """Indices in ``critic.phi_net`` (an ``nn.Sequential``) of its linear layers, in order; none
    for a phi that is not one sequence of layers (a second feature block)."""
    net = critic.phi_net
    if not isinstance(net, th.nn.Sequential):
        return []
    return [i for i, m in enumerate(net) if isinstance(m, (th.nn.Linear, EnsembleLinear))]


def phi_output_parameters(critic: RepresentationCritic, k: int) -> list[th.nn.Parameter]:
    """The parameters of phi's last ``k`` linear layers and of every layer after the first of
    them (its LayerNorms), in order; none for ``k = 0``."""
    if k <= 0:
        return []
    start = phi_linear_layers(critic)[-k]
    return [p for module in list(critic.phi_net)[start:] for p in module.parameters()]


class RepresentationSAC(SAC):
    """
    SAC whose twin critics are linear in a shared feature map:
    ``Q_i = <phi(s, a), w_i> + b_i``, with phi learned by the contrastive loss against mu(s')
    (and by the TD loss). Base class of :class:`~sb3_repmt.RepMTSAC` and
    :class:`~sb3_repmt.CTRLSAC`, whose docstrings list the constructor arguments; use those.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    default_policy: ClassVar[str]
    # Arguments of fine_tune() that apply unless given (RepMTSAC sets its adaptation here).
    fine_tune_defaults: ClassVar[dict[str, Any]] = {}
    policy: RepresentationSACPolicy
    critic: RepresentationCritic
    critic_target: RepresentationCritic
    mu: MuNetwork
    representation_optimizer: th.optim.Optimizer

    def __init__(
        self,
        policy: str | type[RepresentationSACPolicy] | GymEnv | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        feature_coef: float = 1.0,
        feature_steps: int = 1,
        contrastive_members: str = "one",
        td_updates_phi: bool = True,
        contrastive_temperature: float = 1.0,
        q_target_bounds: tuple[float, float] | str | None = None,
        actor_loss: str = "sac",
        awac_temperature: float = 1.0,
        awac_advantage: str = "q",
        max_grad_norm: float | None = None,
        policy_delay: int = 1,
        feature_interval: int = 1,
        actor_learning_rate: float | Schedule | None = None,
        temperature: float | None = None,
        _init_setup_model: bool = True,
    ):
        name = type(self).__name__
        policy, env = resolve_policy_and_env(
            policy, env, self.default_policy, self.policy_aliases, name
        )
        if env is None and _init_setup_model:
            raise ValueError(
                f"{name} needs an environment: {name}('EnvId-v0') or {name}(policy, env)"
            )
        if temperature is not None:  # the deprecated name (the default 1.0 yields to it)
            contrastive_temperature = _renamed_temperature(
                temperature, None if contrastive_temperature == 1.0 else contrastive_temperature
            )
        hp = check_hyperparameters(
            dict(
                learning_rate=learning_rate,
                buffer_size=buffer_size,
                learning_starts=learning_starts,
                batch_size=batch_size,
                tau=tau,
                gamma=gamma,
                train_freq=train_freq,
                gradient_steps=gradient_steps,
                ent_coef=ent_coef,
                target_update_interval=target_update_interval,
                target_entropy=target_entropy,
                sde_sample_freq=sde_sample_freq,
                stats_window_size=stats_window_size,
                feature_coef=feature_coef,
                feature_steps=feature_steps,
                contrastive_members=contrastive_members,
                contrastive_temperature=contrastive_temperature,
                q_target_bounds=q_target_bounds,
                actor_loss=actor_loss,
                awac_temperature=awac_temperature,
                awac_advantage=awac_advantage,
                max_grad_norm=max_grad_norm,
                policy_delay=policy_delay,
                feature_interval=feature_interval,
                actor_learning_rate=actor_learning_rate,
            )
        )
        self.q_target_bounds = hp.pop("q_target_bounds")
        self.actor_loss = hp.pop("actor_loss")
        self.awac_temperature = hp.pop("awac_temperature")
        self.awac_advantage = hp.pop("awac_advantage")
        self.max_grad_norm = hp.pop("max_grad_norm")
        self.policy_delay = hp.pop("policy_delay")
        self.feature_interval = hp.pop("feature_interval")
        self.actor_learning_rate = hp.pop("actor_learning_rate")
        self._reward_bounds: tuple[float, float] | None = None
        # Set before SAC.__init__, which calls _setup_model().
        self.feature_coef = hp.pop("feature_coef")
        self.feature_steps = hp.pop("feature_steps")
        self.contrastive_members = hp.pop("contrastive_members")
        self.td_updates_phi = td_updates_phi
        self.contrastive_temperature = hp.pop("contrastive_temperature")
        self._representation_frozen = False
        self._trainable_phi_layers = 0
        super().__init__(
            policy,  # type: ignore[arg-type]
            env,  # type: ignore[arg-type]
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            use_sde=use_sde,
            use_sde_at_warmup=use_sde_at_warmup,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
            **hp,  # SAC's checked hyperparameters
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfRepresentationSAC],
        path: str | os.PathLike[str] | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfRepresentationSAC:
        """
        Load a model saved by this class (SB3's ``load``, whose arguments these are).

        Before anything is unpickled, the algorithm recorded in the file's metadata is checked:
        a file of another algorithm (CTRL-SAC, RepMT-SAC, SB3's SAC) raises ``ValueError``
        naming the class to load it with. Keyword arguments ``kwargs`` replace saved
        attributes, as in SB3; the checked hyperparameters among them are validated as by the
        constructor. A model saved before ``temperature`` was renamed
        ``contrastive_temperature`` loads with its saved value. A model file saved before
        ``contrastive_members`` existed loads with ``"all"``, the way it was trained (read from the
        file's metadata; a file-like object gets today's default unless ``kwargs`` says).
        """
        cls._check_saved_algorithm(path)
        saved = _saved_attribute_names(path)
        if "temperature" in kwargs:
            kwargs["contrastive_temperature"] = _renamed_temperature(
                kwargs.pop("temperature"), kwargs.get("contrastive_temperature")
            )
        kwargs.update(
            check_hyperparameters({k: v for k, v in kwargs.items() if k in CHECKED_HYPERPARAMETERS})
        )
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        # A model saved before the rename holds "temperature" (SB3 put it in __dict__).
        legacy_temperature = model.__dict__.pop("temperature", None)
        if legacy_temperature is not None and "contrastive_temperature" not in kwargs:
            model.contrastive_temperature = float(legacy_temperature)
        # Files saved before an attribute existed trained with its old behaviour, not today's
        # default.
        for name, value in LEGACY_DEFAULTS.items():
            if saved is not None and name not in saved and name not in kwargs:
                setattr(model, name, value)
        return model

    @classmethod
    def _check_saved_algorithm(cls, path: Any) -> None:
        """Raise ``ValueError`` if the model file at ``path`` holds another of the package's
        algorithms (read from the zip's metadata, nothing unpickled).

        Only paths that resolve to a file are checked (as SB3, with ``.zip`` added when
        missing); file-like objects, and files that hold none of the package's algorithms (a
        custom policy class, or not a model at all), are left to SB3's ``load``.
        """
        if not isinstance(path, str | os.PathLike):
            return
        file = next((p for p in (Path(path), Path(f"{os.fspath(path)}.zip")) if p.is_file()), None)
        if file is None:
            return
        from sb3_repmt.algorithms import algorithm_classes, detect_algorithm

        try:
            found = detect_algorithm(file)
        except ValueError:
            return
        classes = algorithm_classes()
        # This class's algorithm: the most derived of the registered classes it inherits from.
        bases = {name: klass for name, klass in classes.items() if issubclass(cls, klass)}
        own = next(
            (
                name
                for name, klass in bases.items()
                if all(issubclass(klass, b) for b in bases.values())
            ),
            None,
        )
        if found == own or found not in classes:
            return
        target = classes[found]
        where = f"{target.__module__.split('.')[0]}.{target.__name__}"
        raise ValueError(
            f"{str(file)!r} holds a {found} model; load it with {where}.load "
            f"(or sb3_repmt.load_model), not {cls.__name__}.load"
        )

    @property
    def temperature(self) -> float:
        """Deprecated name of :attr:`contrastive_temperature`."""
        warnings.warn(
            "RepresentationSAC.temperature is deprecated: use contrastive_temperature",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.contrastive_temperature

    @temperature.setter
    def temperature(self, value: float) -> None:
        warnings.warn(
            "RepresentationSAC.temperature is deprecated: use contrastive_temperature",
            DeprecationWarning,
            stacklevel=2,
        )
        self.contrastive_temperature = check_hyperparameters({"contrastive_temperature": value})[
            "contrastive_temperature"
        ]

    def _setup_model(self) -> None:
        super()._setup_model()
        # After load() the saved flag is back in __dict__ but requires_grad is not saved: re-apply.
        self._apply_representation_freeze()

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self._reward_bounds = None  # read again from the new env when q_target_bounds="auto"

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.mu = self.policy.mu
        self.representation_optimizer = self.policy.representation_optimizer

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # Once the contrastive loss is well fit, the off-diagonal softmax terms of its gradient
        # underflow to subnormal floats, which made CPU backward passes 2-3x slower in training
        # on MultiTaskQuad. Flushing them to zero (a process-wide CPU setting) costs nothing in
        # accuracy here; it has no effect on CUDA.
        th.set_flush_denormal(True)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.representation_optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)

        frozen = self._representation_frozen
        # Frozen with trainable output layers: those still learn by TD (the feature loss is off).
        phi_learns = not frozen or self.trainable_phi_layers > 0
        learn_features = self.feature_steps > 0 and not frozen
        phi_parameters = list(self.critic.phi_net.parameters())
        target_update = self._target_update_parameters()
        logs: dict[str, list[float]] = defaultdict(list)

        for gradient_step in range(gradient_steps):
            # One batch feeds every loss of this gradient step.
            batch = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            obs, actions, next_obs = batch.observations, batch.actions, batch.next_observations
            discounts = batch.discounts if batch.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
            else:
                ent_coef = self.ent_coef_tensor

            # 1. Feature loss: contrastive fit of P(s'|s,a) ~ <phi(s,a), mu(s')> over the batch
            # (of every phi, or of one phi per step in turn: contrastive_members).
            update = self._n_updates + gradient_step
            member = self._contrastive_member(update // self.feature_interval)
            features_now = learn_features and update % self.feature_interval == 0
            if features_now:
                for _ in range(self.feature_steps - 1):
                    self._feature_step(obs, actions, next_obs, member)
            phi = self.critic.phi(obs, actions)
            feature_loss = th.zeros((), device=self.device)
            if features_now:
                mu = self.mu(next_obs)
                feature_loss, feature_accuracy = contrastive_loss(
                    phi if member is None else phi[member], mu, self.contrastive_temperature
                )
                logs["feature_loss"].append(feature_loss.item())
                logs["feature_accuracy"].append(feature_accuracy.item())
            logs["phi_spread"].append(feature_spread(phi).item())

            # 2. TD loss: Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> + b_i(tau) against the soft
            # target (phi_i = phi when the critics share it).
            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(next_obs)
                next_q = th.cat(self.critic_target(next_obs, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                q_target = batch.rewards + (1 - batch.dones) * discounts * next_q
                q_range = self._q_target_range(ent_coef)
                if q_range is not None:
                    low, high = q_range
                    logs["q_target_clipped"].append(
                        ((q_target < low) | (q_target > high)).float().mean().item()
                    )
                    q_target = q_target.clamp(low, high)
                logs["q_target_max"].append(q_target.max().item())
            w = self.critic.w(obs)
            q = self.critic.q_values(phi if self.td_updates_phi else phi.detach(), w)
            td_loss = 0.5 * sum(F.mse_loss(q_i, q_target) for q_i in q)
            assert isinstance(td_loss, th.Tensor)
            logs["critic_loss"].append(td_loss.item())

            # phi is learned jointly by both losses: one backward pass, then both optimizers step.
            # Frozen, phi and mu have no gradient and the representation optimizer does not step
            # (partly frozen, it steps the trainable layers: the others have no gradient).
            self.critic.optimizer.zero_grad()
            self.representation_optimizer.zero_grad()
            (td_loss + self.feature_coef * feature_loss).backward()
            self._clip_gradients(self.critic.optimizer, "critic", logs)
            self.critic.optimizer.step()
            if phi_learns:
                self._clip_gradients(self.representation_optimizer, "representation", logs)
                self.representation_optimizer.step()

            # 3-4. The actor and alpha, once every policy_delay gradient steps.
            if (self._n_updates + gradient_step) % self.policy_delay == 0:
                self._actor_step(obs, actions, q, q_target, ent_coef, phi_parameters, logs)

            # 5. Target critic: Polyak average of phi and w (of w alone while phi is frozen).
            if gradient_step % self.target_update_interval == 0:
                polyak_update(*target_update, self.tau)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in logs.items():
            self.logger.record(f"train/{key}", np.mean(values))

    def _actor_step(
        self,
        obs: Any,
        actions: th.Tensor,
        q: Sequence[th.Tensor],
        q_target: th.Tensor,
        ent_coef: th.Tensor,
        phi_parameters: list[th.nn.Parameter],
        logs: dict[str, list[float]],
    ) -> None:
        """The actor's step (SAC's or AWAC's) and then the entropy coefficient's, on the batch
        of this gradient step (``q``: the critics' values of its replay actions, from the TD
        forward pass; ``q_target``: their TD targets)."""
        # 3. Actor loss. SAC: alpha * log pi(a|s, tau) - min_i Q_i(s, a; tau), a ~ pi
        # reparametrised. AWAC: the log-likelihood of the replay actions, weighted by
        # exp(advantage / temperature), so the actor never climbs dQ/da off the data.
        actions_pi, log_prob = self.actor.action_log_prob(obs)
        log_prob = log_prob.reshape(-1, 1)
        # The policy's spread (std of the Gaussian before the tanh squashing), free to read here.
        distribution = getattr(self.actor.action_dist, "distribution", None)
        if distribution is not None:
            logs["policy_std"].append(distribution.stddev.mean().item())
        with th.no_grad():
            w_pi = self.critic.w(obs)  # w(tau) does not depend on the action
        # Only the action's path through phi matters here: no gradient for phi's weights.
        phi_trainable = [param.requires_grad for param in phi_parameters]
        for param in phi_parameters:
            param.requires_grad_(False)
        # (AWAC only weighs the replay actions by Q: no gradient through Q there.)
        with th.set_grad_enabled(self.actor_loss == "sac"):
            q_pi = th.cat(self.critic.q_values(self.critic.phi(obs, actions_pi), w_pi), dim=1)
            min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
        if self.actor_loss == "awac":
            with th.no_grad():
                # Q of the replay action from this step's TD forward pass (before the
                # critic step, which moves it little), against one policy sample after it.
                q_data, _ = th.min(th.cat([q_i.detach() for q_i in q], dim=1), 1, True)
                if self.awac_advantage == "target":
                    q_data = q_target
                advantage = q_data - min_q_pi
                weights = th.exp(advantage / self.awac_temperature).clamp(max=AWAC_MAX_WEIGHT)
            mean_actions, log_std, kwargs = self.actor.get_action_dist_params(obs)
            distribution = self.actor.action_dist.proba_distribution(
                mean_actions, log_std, **kwargs
            )
            data_log_prob = distribution.log_prob(actions).reshape(-1, 1)
            actor_loss = -(weights * data_log_prob).mean()
            logs["awac_weight"].append(weights.mean().item())
            logs["advantage"].append(advantage.mean().item())
        else:
            actor_loss = (ent_coef * log_prob - min_q_pi).mean()
        logs["q_pi"].append(min_q_pi.mean().item())
        logs["actor_loss"].append(actor_loss.item())
        self.actor.optimizer.zero_grad()
        actor_loss.backward()
        self._clip_gradients(self.actor.optimizer, "actor", logs)
        self.actor.optimizer.step()
        for param, trainable in zip(phi_parameters, phi_trainable, strict=True):
            param.requires_grad_(trainable)

        # 4. Entropy-coefficient loss (alpha above is this step's value, as in SAC).
        logs["ent_coef"].append(ent_coef.item())
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy)).mean()
            logs["ent_coef_loss"].append(ent_coef_loss.item())
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()

    def _update_learning_rate(
        self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer
    ) -> None:
        """SB3's update (``learning_rate`` at the current progress for every optimizer), then
        ``actor_learning_rate`` for the actor's, when set."""
        super()._update_learning_rate(optimizers)
        # getattr: model files saved before the option existed do not hold it.
        value = getattr(self, "actor_learning_rate", None)
        listed = optimizers if isinstance(optimizers, list) else [optimizers]
        if value is None or not any(o is self.actor.optimizer for o in listed):
            return
        lr = float(value(self._current_progress_remaining) if callable(value) else value)
        update_learning_rate(self.actor.optimizer, lr)
        self.logger.record("train/actor_learning_rate", lr)

    def _clip_gradients(
        self, optimizer: th.optim.Optimizer, name: str, logs: dict[str, list[float]]
    ) -> None:
        """Clip the gradient norm of ``optimizer``'s parameters to ``max_grad_norm`` (if set),
        logging the norm before clipping as ``grad_norm_<name>``."""
        if self.max_grad_norm is None:
            return
        params = [p for group in optimizer.param_groups for p in group["params"]]
        norm = th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        logs[f"grad_norm_{name}"].append(norm.item())

    def _q_target_range(self, ent_coef: th.Tensor) -> tuple[float, float] | None:
        """The (low, high) clip of this gradient step's TD targets, or None without bounds."""
        bounds = self.q_target_bounds
        if bounds is None:
            return None
        if bounds != "auto":
            low, high = bounds  # type: ignore[misc]
            return float(low), float(high)
        if self._reward_bounds is None:
            self._reward_bounds = env_reward_bounds(self.env)
        r_min, r_max = self._reward_bounds
        alpha = float(ent_coef.item())
        max_entropy = float(np.prod(self.action_space.shape)) * np.log(2.0)  # type: ignore[arg-type]
        horizon = 1.0 / (1.0 - self.gamma)
        high = (r_max + self.gamma * alpha * max_entropy) * horizon
        fixed_zero_alpha = self.ent_coef_optimizer is None and alpha == 0.0
        low = r_min * horizon if fixed_zero_alpha else -np.inf
        return low, high

    def _contrastive_member(self, update: int) -> int | None:
        """The phi the contrastive loss fits at gradient update ``update`` (None: every phi)."""
        n_phi = self.critic.n_phi
        if self.contrastive_members == "all" or n_phi == 1:
            return None
        return update % n_phi

    def _feature_step(
        self, obs: Any, actions: th.Tensor, next_obs: Any, member: int | None = None
    ) -> None:
        """A contrastive-only update of phi and mu (the extra steps when ``feature_steps > 1``)."""
        phi = self.critic.phi(obs, actions)
        feature_loss, _ = contrastive_loss(
            phi if member is None else phi[member], self.mu(next_obs), self.contrastive_temperature
        )
        self.representation_optimizer.zero_grad()
        (self.feature_coef * feature_loss).backward()
        self.representation_optimizer.step()

    def _target_update_parameters(self) -> tuple[list[th.Tensor], list[th.Tensor]]:
        if self._representation_frozen:
            # the heads, and phi's trainable output layers when it is only partly frozen
            k = self.trainable_phi_layers
            return [
                *self.critic.w_heads.parameters(),
                *phi_output_parameters(self.critic, k),
            ], [
                *self.critic_target.w_heads.parameters(),
                *phi_output_parameters(self.critic_target, k),
            ]
        return list(self.critic.parameters()), list(self.critic_target.parameters())

    # ----------------------------------------------------------------------------------------
    # Algorithm 2: frozen representation, fine-tuning
    # ----------------------------------------------------------------------------------------

    @property
    def representation_frozen(self) -> bool:
        """Whether phi and mu are frozen (see :meth:`freeze_representation`)."""
        return self._representation_frozen

    @property
    def trainable_phi_layers(self) -> int:
        """How many of phi's output layers stay trainable while it is frozen (0: none)."""
        # (A model file saved before the option existed loads with __init__'s 0.)
        return self._trainable_phi_layers

    def freeze_representation(self, trainable_phi_layers: int = 0) -> None:
        """
        Freeze the representation phi and mu (the downstream phase, Algorithm 2 of the paper).

        No loss updates phi or mu any more, the feature loss is switched off, and phi's target copy
        is set equal to phi and left there; the heads w, their targets, the actor and the entropy
        coefficient keep training. The flags are saved with the model and re-applied by
        ``load()``.

        :param trainable_phi_layers: keep phi's last ``k`` linear layers (and the LayerNorms
            after them) trainable, by the TD loss of the new tasks, with a Polyak-averaged target
            as in pretraining; the rest of phi and all of mu stay frozen. 0 (the default): all of
            phi is frozen, the paper's method. Between 0 and the number of phi's linear layers.
        """
        k = check_int("trainable_phi_layers", trainable_phi_layers, 0)
        if k and getattr(self.critic, "state_block_dim", 0):
            raise ValueError(
                "trainable_phi_layers > 0 is not supported for a phi with a second feature block "
                "(policy_kwargs['state_block_dim'] > 0); give 0"
            )
        n_layers = len(phi_linear_layers(self.critic))
        if k > n_layers:
            raise ValueError(
                f"trainable_phi_layers={k}, but phi has {n_layers} linear layers; give 0 to "
                f"{n_layers}"
            )
        self._representation_frozen = True
        self._trainable_phi_layers = k
        self._apply_representation_freeze()

    def unfreeze_representation(self) -> None:
        """Undo :meth:`freeze_representation`: phi and mu learn again, phi's target follows."""
        self._representation_frozen = False
        self._trainable_phi_layers = 0
        self._apply_representation_freeze()

    def _apply_representation_freeze(self) -> None:
        frozen = self._representation_frozen
        for module in self.policy.representation_modules():
            module.requires_grad_(not frozen)
        if frozen:
            for param in phi_output_parameters(self.critic, self.trainable_phi_layers):
                param.requires_grad_(True)
            self.critic_target.phi_net.load_state_dict(self.critic.phi_net.state_dict())

    def fine_tune(
        self: SelfRepresentationSAC,
        env: GymEnv | str | None,
        total_timesteps: int,
        **kwargs: Any,
    ) -> SelfRepresentationSAC:
        """
        Adapt the model to new tasks for ``total_timesteps`` steps, with fresh warm-up data.

        Use it after ``load(path, env=new_env)``, where the replay buffer is empty but
        ``num_timesteps`` is already past ``learning_starts`` (so ``learn()`` would skip the
        warm-up), or directly after pre-training. By default it freezes the representation
        first (the paper's downstream phase). The keyword arguments (``learning_starts``,
        ``reset_buffer``, ``freeze``, ``warmup``, ``critic_warmup_updates``, ``actor_loss``,
        ``awac_temperature``, ``fit_heads``, ``callback``, ...) are those of
        :func:`sb3_repmt.common.finetune.fine_tune`, which documents each of them; those not
        given take the class's ``fine_tune_defaults``.

        :return: the fine-tuned model
        """
        return fine_tune(self, env, total_timesteps, **kwargs)

    def fit_task_heads(
        self,
        data: ReplayBuffer | dict[str, Any] | None = None,
        *,
        ridge: float = 1e-3,
        n_action_samples: int = 4,
    ) -> dict[str, Any]:
        """
        Fit the output layer of every critic head in closed form (ridge LSTD-Q) and install it.

        With phi fixed, each critic is linear in its head's output layer, so the soft policy
        evaluation of the current actor on ``data`` is a linear system, solved exactly (see
        :mod:`sb3_repmt.common.head_fit`). A few hundred transitions of a new task give a
        fitted critic in well under a second, without any gradient step. The target heads get
        the same parameters.

        :param data: a replay buffer, a dict of arrays (``observations``,
            ``next_observations``, ``actions``, ``rewards``, ``dones``), or None for the
            model's replay buffer
        :param ridge: ridge coefficient, relative to the number of transitions
        :param n_action_samples: next actions sampled per transition for the soft value of s'
            (0: the deterministic action, without entropy bonus)
        :return: a report: ``n_transitions``, ``n_parameters`` per head, ``td_rmse`` per critic
            (RMS Bellman residual on ``data`` after the fit) and the ``form`` solved
        """
        from sb3_repmt.common.head_fit import fit_task_heads

        return fit_task_heads(self, data, ridge=ridge, n_action_samples=n_action_samples)

    # ----------------------------------------------------------------------------------------
    # Saving
    # ----------------------------------------------------------------------------------------

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "mu", "representation_optimizer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, saved_pytorch_variables = super()._get_torch_save_params()
        return [*state_dicts, "policy.representation_optimizer"], saved_pytorch_variables
