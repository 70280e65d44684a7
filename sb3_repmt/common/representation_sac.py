"""SAC with a critic linear in contrastively learned features: what RepMT-SAC and CTRL-SAC share.

The training step, ``freeze_representation()``, ``fine_tune()``, saving and loading live here;
the two algorithms differ only in their policy (what phi, mu and w see).
"""

from __future__ import annotations

import io
import os
from collections import defaultdict
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import (
    GymEnv,
    MaybeCallback,
    Schedule,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from sb3_repmt.common.buffers import DictNStepReplayBuffer
from sb3_repmt.common.contrastive import contrastive_loss, feature_spread
from sb3_repmt.common.finetune import fine_tune
from sb3_repmt.common.policies import (
    MuNetwork,
    RepresentationCritic,
    RepresentationSACPolicy,
    check_observation_parts,
)
from sb3_repmt.common.recipes import Recipe, awac_weights, get_recipe
from sb3_repmt.common.utils import (
    check_float,
    check_int,
    model_path,
    read_saved_data,
    resolve_policy_and_env,
)

SelfRepresentationSAC = TypeVar("SelfRepresentationSAC", bound="RepresentationSAC")

CONTRASTIVE_MEMBERS = ("all", "one")

# Attributes only sb3-repmt 0.1 saved: a file holding one is a 0.1 file, which this version does
# not load (the last commit that does is LAST_0_1_COMMIT).
_ATTRIBUTES_OF_0_1 = (
    "td_updates_phi",
    "contrastive_temperature",
    "temperature",
    "q_target_bounds",
    "max_grad_norm",
    "policy_delay",
    "feature_interval",
    "actor_learning_rate",
    "actor_loss",
    "_trainable_phi_layers",
    "_reward_bounds",
)
LAST_0_1_COMMIT = "a271630"
# Set by load() for _setup_model: the model's attributes come from a file (not a constructor).
_FROM_FILE = "_setting_up_from_file"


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


# The checks of the constructor's hyperparameters (RepresentationSAC's own and SAC's, which SB3
# does not check), by name, in one table beside the constructor: each returns the value to use
# or raises a ValueError naming the parameter, the value and what is accepted. The constructor
# and load() (for the keyword arguments that replace saved attributes) run it.
_HYPERPARAMETER_CHECKS: dict[str, Callable[[Any], Any]] = {
    "learning_rate": lambda v: v if callable(v) else check_float("learning_rate", v, 0.0),
    "buffer_size": lambda v: check_int("buffer_size", v, 1),
    "learning_starts": lambda v: check_int("learning_starts", v, 0),
    "batch_size": lambda v: check_int("batch_size", v, 1),
    "tau": lambda v: check_float("tau", v, 0.0, 1.0),
    "gamma": lambda v: check_float("gamma", v, 0.0, 1.0),
    "train_freq": _check_train_freq,
    "gradient_steps": lambda v: check_int("gradient_steps", v, 0, also=(-1,)),
    "n_steps": lambda v: check_int("n_steps", v, 1),
    "ent_coef": _check_ent_coef,
    "target_update_interval": lambda v: check_int("target_update_interval", v, 1),
    "target_entropy": lambda v: v if v == "auto" else check_float("target_entropy", v),
    "sde_sample_freq": lambda v: check_int("sde_sample_freq", v, -1),
    "stats_window_size": lambda v: check_int("stats_window_size", v, 1),
    "feature_coef": lambda v: check_float("feature_coef", v, 0.0),
    "feature_steps": lambda v: check_int("feature_steps", v, 0),
    "contrastive_members": _check_contrastive_members,
}
CHECKED_HYPERPARAMETERS = tuple(_HYPERPARAMETER_CHECKS)


def check_hyperparameters(values: dict[str, Any]) -> dict[str, Any]:
    """
    Validate constructor hyperparameters of :class:`RepresentationSAC` (any subset of
    ``CHECKED_HYPERPARAMETERS``; other keys are returned unchanged).

    Integers must be integers (Python or numpy, not bool, not float), numbers finite; the
    ``ValueError`` names the parameter, the value and the accepted range. The contrastive loss
    needs ``batch_size >= 2`` (one negative per positive) when ``feature_steps > 0``.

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
    return checked


class RepresentationSAC(SAC):
    """
    SAC whose twin critics are linear in learned features:
    ``Q_i = <phi_i(s, a), w_i> + b_i``, with phi learned by the contrastive loss against mu(s')
    and by the TD loss. Base class of :class:`~sb3_repmt.RepMTSAC` and
    :class:`~sb3_repmt.CTRLSAC`, whose docstrings list the constructor arguments; use those.

    Two attributes say how :meth:`train` updates the model; a fine-tuning recipe sets them
    (:meth:`apply_recipe`, :meth:`fine_tune`) and they stay as set, saved with the model:

    - ``representation_frozen`` (read-only; :meth:`freeze_representation`): phi and mu learn
      nothing, phi's target stays equal to phi;
    - ``awac_temperature``: None, SAC's actor step; a number, the AWAC actor step at that
      temperature (the actor never climbs dQ/da off the replay data).

    ``recipe`` names the last fine-tuning recipe applied (a key of
    :data:`~sb3_repmt.common.recipes.RECIPES`), None before any. All three are plain values in
    the saved file's JSON.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    default_policy: ClassVar[str]
    # policy_kwargs that files saved without them were built with: the policy's defaults of
    # sb3-repmt 1.0.0, which did not write the resolved keys into the file (load() fills them in).
    legacy_policy_kwargs: ClassVar[dict[str, Any]] = {}
    # The fine-tuning recipe (sb3_repmt.common.recipes) that fine_tune() uses unless told.
    default_recipe: ClassVar[str] = "frozen_sac"
    # Its name in the algorithm registry and the hyperparameter files.
    algo_name: ClassVar[str]
    policy: RepresentationSACPolicy
    critic: RepresentationCritic
    critic_target: RepresentationCritic
    representation_optimizer: th.optim.Optimizer
    mu: MuNetwork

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
        n_steps: int = 1,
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
        if isinstance(env, str):
            # Made here as SB3 would, so that its observation is checked before SB3 wraps it.
            env = maybe_make_env(env, verbose)
        if env is not None:
            check_observation_parts(name, env.observation_space)
        given = locals()
        hp = check_hyperparameters({k: given[k] for k in CHECKED_HYPERPARAMETERS})
        # Set before SAC.__init__, which calls _setup_model().
        self.feature_coef = hp.pop("feature_coef")
        self.feature_steps = hp.pop("feature_steps")
        self.contrastive_members = hp.pop("contrastive_members")
        # How train() updates the actor (None: SAC's step; a temperature: AWAC's), and the last
        # fine-tuning recipe applied: see the class docstring and apply_recipe().
        self.awac_temperature: float | None = None
        self.recipe: str | None = None
        self._representation_frozen = False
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
    def from_hyperparams(
        cls: type[SelfRepresentationSAC],
        env_id: str = "MultiTaskQuad-v0",
        seed: int | None = None,
        **overrides: Any,
    ) -> SelfRepresentationSAC:
        """
        The model at the shipped settings: the package's yaml entry of ``env_id``
        (``sb3_repmt/hyperparams/<algo>.yml``: policy, networks, update schedule, the number of
        envs and their ``env_kwargs``, e.g. the source task set), with a vectorised env made for
        it. This is the model of the published results; ``RepMTSAC("MultiTaskQuad-v0")`` (or
        ``CTRLSAC("MultiTaskQuad-v0")``) keeps SAC's defaults instead.

        :param env_id: the environment; its entry must exist in the yaml file
        :param seed: seed of the model and of its envs
        :param overrides: constructor arguments that replace the yaml's (``device``,
            ``verbose``, ``tensorboard_log``, ...), and ``n_envs``
        """
        from stable_baselines3.common.env_util import make_vec_env

        from sb3_repmt.hyperparams import entry_settings

        settings = entry_settings(cls.algo_name, cls, env_id)
        n_envs = overrides.pop("n_envs", None) or settings["n_envs"]
        env = make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=settings["env_kwargs"])
        kwargs = {**settings["model_kwargs"], **overrides}
        return cls(settings["policy"], env, seed=seed, **kwargs)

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
        naming the class to load it with, and so does a file of sb3-repmt 0.1 (naming the commit
        that loads it). Keyword arguments ``kwargs`` replace saved attributes, as in SB3; the
        checked hyperparameters among them are validated as by the constructor. A RepMT-SAC file
        saved by 1.0.0, whose ``policy_kwargs`` hold no observation keys when its user gave none,
        loads with the keys 1.0.0 defaulted to, ``state_keys=("state", "reference")`` and
        ``task_keys=("task",)``; later versions write the resolved keys into every file.

        ``policy_kwargs``, as SB3 allows, must be the model's; the dict given to its constructor
        is accepted too (the observation keys the model resolved and wrote into its own copy, and
        tuples against the file's lists, do not count as a difference).

        Loading unpickles the file's non-JSON attributes (SB3's format, cloudpickle), as SB3's
        ``load`` does: only load files you trust (``sb3_repmt.load_model`` loads without
        unpickling anything).
        """
        cls._check_saved_algorithm(path)
        if kwargs.get("policy_kwargs") is not None and _same_policy_kwargs(
            kwargs["policy_kwargs"], _saved_policy_kwargs(path)
        ):
            # The constructor's policy_kwargs: the file holds them with the observation keys the
            # model resolved (as lists, JSON's), which SB3's check would call different.
            del kwargs["policy_kwargs"]
        kwargs.update(
            check_hyperparameters({k: v for k, v in kwargs.items() if k in CHECKED_HYPERPARAMETERS})
        )
        kwargs[_FROM_FILE] = True  # read (and removed) by _setup_model
        return super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )

    @classmethod
    def _check_saved_algorithm(cls, path: Any) -> None:
        """Raise ``ValueError`` if the model file at ``path`` holds another algorithm of this
        package or SB3's SAC, or was saved by sb3-repmt 0.1 (read from the zip's metadata,
        nothing unpickled).

        Only paths that resolve to a file are checked (as SB3, with ``.zip`` added when
        missing); files that hold none of these algorithms (a custom policy class, or not a model
        at all) are left to SB3's ``load``.
        """
        if not isinstance(path, str | os.PathLike):
            return
        file = model_path(path)
        try:
            saved = read_saved_data(file)
            module = saved["policy_class"]["__module__"]
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            return
        if any(name in saved for name in _ATTRIBUTES_OF_0_1):
            raise ValueError(
                f"{str(file)!r} was saved by sb3-repmt 0.1, which this version does not load; "
                f"the version that does: git checkout {LAST_0_1_COMMIT}"
            )
        if module in _policy_modules(cls):
            return
        # The algorithms a file may hold by mistake: the subclasses of this base, and SAC.
        known = [(sub.algo_name, sub) for sub in _algorithm_subclasses()] + [("sac", SAC)]
        for name, target in known:
            if module in _policy_modules(target):
                where = f"{target.__module__.split('.')[0]}.{target.__name__}"
                raise ValueError(
                    f"{str(file)!r} holds a {name} model; load it with {where}.load "
                    f"(or sb3_repmt.load_model), not {cls.__name__}.load"
                )

    def _setup_model(self) -> None:
        # After load(), a file of 1.0.0 may lack the observation keys, which its policy's
        # defaults then gave, and the recipe, which 1.0.0 did not record.
        if self.__dict__.pop(_FROM_FILE, False):
            self.policy_kwargs = {**self.legacy_policy_kwargs, **self.policy_kwargs}
            self.__dict__.setdefault("recipe", None)
        n_steps = self.n_steps
        dict_space = isinstance(self.observation_space, spaces.Dict)
        if n_steps > 1 and dict_space and self.replay_buffer_class in (None, DictNStepReplayBuffer):
            # SB3 2.9 sets n-step returns up for Box observations only.
            self.replay_buffer_class = DictNStepReplayBuffer
            kwargs = {"n_steps": n_steps, "gamma": self.gamma}
            self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, **kwargs}
            self.n_steps = 1  # (so that SB3 neither refuses nor warns)
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps
        # The resolved keys go into policy_kwargs, so that a saved file names them whatever the
        # defaults of a later version (keys given stay as given; None becomes what it meant).
        given = {k: v for k, v in self.policy_kwargs.items() if v is not None}
        self.policy_kwargs = {**self.policy_kwargs, **self.policy.observation_keys(), **given}
        # After load() the saved flag is back in __dict__ but requires_grad is not saved: re-apply.
        self._apply_representation_freeze()

    def learn(
        self: SelfRepresentationSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfRepresentationSAC:
        """SB3's ``learn``; the TensorBoard run is named after the class unless ``tb_log_name``
        says otherwise."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.mu = self.policy.mu
        self.representation_optimizer = self.policy.representation_optimizer

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Do ``gradient_steps`` gradient steps (SB3 calls this from ``learn()``).

        Each step samples one batch of ``batch_size`` transitions, which feeds every loss of
        the step, in this order: 1. the contrastive feature loss of phi and mu
        (``feature_steps`` updates; none while the representation is frozen), 2. the TD loss of
        the critics (phi and w, in one backward pass with the feature loss), 3. the actor loss
        (SAC's, or AWAC's when ``awac_temperature`` is set), 4. the entropy-coefficient loss,
        5. the Polyak update of the target critic. The mean of each loss over the steps is
        logged under ``train/``.
        """
        # A well-fit contrastive loss underflows to subnormal floats, 2-3x slower on CPUs: flush
        # them to zero (a process-wide CPU setting, no loss of accuracy here; none on CUDA).
        th.set_flush_denormal(True)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.representation_optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        frozen = self._representation_frozen
        learn_features = self.feature_steps > 0 and not frozen
        awac = self.awac_temperature is not None
        n_phi = self.critic.n_phi
        online, target = self.critic, self.critic_target  # the target follows phi and w,
        if frozen:  # or w alone while phi is frozen
            online, target = self.critic.w_heads, self.critic_target.w_heads
        online_params, target_params = list(online.parameters()), list(target.parameters())
        phi_params = list(self.critic.phi_net.parameters())
        logs: dict[str, list[float]] = defaultdict(list)

        for gradient_step in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            obs, actions, next_obs = batch.observations, batch.actions, batch.next_observations
            discounts = batch.discounts if batch.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())  # this step's alpha
            else:
                ent_coef = self.ent_coef_tensor

            # 1. Contrastive feature loss: P(s'|s,a) ~ <phi(s,a), mu(s')> over the batch, of
            # every phi or of one phi per step in turn (contrastive_members).
            one_member = self.contrastive_members == "one" and n_phi > 1
            member = (self._n_updates + gradient_step) % n_phi if one_member else None
            if learn_features:
                for _ in range(self.feature_steps - 1):  # contrastive-only updates first
                    phi = self.critic.phi(obs, actions)
                    extra_loss, _ = contrastive_loss(
                        phi if member is None else phi[member], self.mu(next_obs)
                    )
                    self.representation_optimizer.zero_grad()
                    (self.feature_coef * extra_loss).backward()
                    self.representation_optimizer.step()
            phi = self.critic.phi(obs, actions)
            feature_loss = th.zeros((), device=self.device)
            if learn_features:
                mu = self.mu(next_obs)
                feature_loss, feature_accuracy = contrastive_loss(
                    phi if member is None else phi[member], mu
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
                logs["q_target_max"].append(q_target.max().item())
            q = self.critic.q_values(phi, self.critic.w(obs))
            td_loss: th.Tensor = 0.5 * sum(F.mse_loss(q_i, q_target) for q_i in q)  # type: ignore[assignment]
            logs["critic_loss"].append(td_loss.item())
            # phi is learned jointly by both losses: one backward pass, then both optimizers step.
            # Frozen, phi and mu have no gradient and the representation optimizer does not step.
            self.critic.optimizer.zero_grad()
            self.representation_optimizer.zero_grad()
            (td_loss + self.feature_coef * feature_loss).backward()
            self.critic.optimizer.step()
            if not frozen:
                self.representation_optimizer.step()

            # 3. Actor loss. SAC: alpha * log pi(a|s, tau) - min_i Q_i(s, a; tau), a ~ pi
            # reparametrised, the gradient flowing into the action's path through phi but not
            # into phi's weights. AWAC: the log-likelihood of the replay actions weighted by
            # exp((q_target - min_i Q_i(s, a_pi)) / temperature).
            actions_pi, log_prob = self.actor.action_log_prob(obs)
            log_prob = log_prob.reshape(-1, 1)
            distribution = getattr(self.actor.action_dist, "distribution", None)
            if distribution is not None:  # the std of the Gaussian before the tanh squashing
                logs["policy_std"].append(distribution.stddev.mean().item())
            with th.no_grad():
                w_pi = self.critic.w(obs)  # w(tau) does not depend on the action
            phi_trainable = [param.requires_grad for param in phi_params]
            for param in phi_params:
                param.requires_grad_(False)
            with th.set_grad_enabled(not awac):
                q_pi = th.cat(self.critic.q_values(self.critic.phi(obs, actions_pi), w_pi), dim=1)
                min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
            if awac:
                advantage = q_target - min_q_pi
                weights = awac_weights(advantage, self.awac_temperature)  # type: ignore[arg-type]
                mean_actions, log_std, kwargs = self.actor.get_action_dist_params(obs)
                data = self.actor.action_dist.proba_distribution(mean_actions, log_std, **kwargs)
                actor_loss = -(weights * data.log_prob(actions).reshape(-1, 1)).mean()
                logs["awac_weight"].append(weights.mean().item())
                logs["advantage"].append(advantage.mean().item())
            else:
                actor_loss = (ent_coef * log_prob - min_q_pi).mean()
            logs["q_pi"].append(min_q_pi.mean().item())
            logs["actor_loss"].append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            for param, trainable in zip(phi_params, phi_trainable, strict=True):
                param.requires_grad_(trainable)

            # 4. Entropy coefficient (alpha above was this step's value, as in SAC).
            logs["ent_coef"].append(ent_coef.item())
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef_loss = -(
                    self.log_ent_coef * (log_prob.detach() + self.target_entropy)
                ).mean()
                logs["ent_coef_loss"].append(ent_coef_loss.item())
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            # 5. Target critic: Polyak average of phi and w (of w alone while phi is frozen).
            if gradient_step % self.target_update_interval == 0:
                polyak_update(online_params, target_params, self.tau)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in logs.items():
            self.logger.record(f"train/{key}", np.mean(values))

    # ----------------------------------------------------------------------------------------
    # Algorithm 2: frozen representation, fine-tuning
    # ----------------------------------------------------------------------------------------

    @property
    def representation_frozen(self) -> bool:
        """Whether phi and mu are frozen (see :meth:`freeze_representation`)."""
        return self._representation_frozen

    def freeze_representation(self) -> None:
        """
        Freeze the representation phi and mu (the downstream phase, Algorithm 2 of the paper).

        No loss updates phi or mu any more, the feature loss is switched off, and phi's target copy
        is set equal to phi and left there; the heads w, their targets, the actor and the entropy
        coefficient keep training. The flag is saved with the model and re-applied by ``load()``.

        Freezing alone keeps the actor's update as it is (SAC's step unless a recipe set AWAC's):
        ``freeze_representation()`` then ``learn()`` is SAC's actor step on frozen features,
        which the published results show collapsing on new tasks. To fine-tune as the shipped
        recipe does, use :meth:`fine_tune` (fresh replay buffer, warm-up by the pretrained
        policy), or ``apply_recipe("frozen_awac")`` before a loop of your own.
        """
        self._representation_frozen = True
        self._apply_representation_freeze()

    def unfreeze_representation(self) -> None:
        """Undo :meth:`freeze_representation`: phi and mu learn again, phi's target follows."""
        self._representation_frozen = False
        self._apply_representation_freeze()

    def _apply_representation_freeze(self) -> None:
        frozen = self._representation_frozen
        for module in self.policy.representation_modules():
            module.requires_grad_(not frozen)
        if frozen:
            self.critic_target.phi_net.load_state_dict(self.critic.phi_net.state_dict())

    def apply_recipe(self, recipe: str | Recipe) -> Recipe:
        """
        Set what a fine-tuning recipe changes in the updates, and leave it set: the
        representation frozen or not (:meth:`freeze_representation`), the actor's step
        (``awac_temperature``: None for SAC's, the recipe's temperature for AWAC's), and
        ``recipe`` (its name). Everything :meth:`train` does next follows them, in
        :meth:`fine_tune` or in a loop of your own (``learn()``); they are saved with the model.

        :param recipe: a name of :data:`sb3_repmt.common.recipes.RECIPES` or a ``Recipe``
        :return: the recipe applied
        :raises ValueError: for an unknown name
        """
        chosen = recipe if isinstance(recipe, Recipe) else get_recipe(recipe)
        if chosen.freeze:
            self.freeze_representation()
        elif self._representation_frozen:
            self.unfreeze_representation()
        self.awac_temperature = chosen.awac_temperature
        self.recipe = chosen.name
        return chosen

    def fine_tune(
        self: SelfRepresentationSAC,
        env: GymEnv | str | None,
        total_timesteps: int,
        recipe: str | None = None,
        **kwargs: Any,
    ) -> SelfRepresentationSAC:
        """
        Adapt the model in place to new tasks for ``total_timesteps`` env steps, warm-up
        included, with a fresh replay buffer: :func:`sb3_repmt.fine_tune`, which documents the
        keyword arguments (``learning_starts``, ``callback``, ``progress_bar``, ...).

        The recipe is applied first (:meth:`apply_recipe`) and stays applied afterwards: after a
        ``frozen_*`` recipe phi and mu stay frozen, after a ``trained_*`` one they are trainable
        (a frozen model is unfrozen), and ``awac_temperature`` keeps the recipe's actor step.

        :param recipe: the fine-tuning recipe (:data:`sb3_repmt.common.recipes.RECIPES`); None:
            the class's ``default_recipe`` (RepMT-SAC: ``"frozen_awac"``, phi and mu frozen and
            the AWAC actor step; CTRL-SAC: ``"frozen_sac"``)
        :return: the fine-tuned model (this one)
        """
        return fine_tune(self, env, total_timesteps, recipe, **kwargs)

    # ----------------------------------------------------------------------------------------
    # Saving
    # ----------------------------------------------------------------------------------------

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "mu", "representation_optimizer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, saved_pytorch_variables = super()._get_torch_save_params()
        return [*state_dicts, "policy.representation_optimizer"], saved_pytorch_variables


def _policy_modules(algorithm: type[Any]) -> set[str]:
    """The modules of an algorithm class's policies (what its model files record)."""
    return {policy.__module__ for policy in algorithm.policy_aliases.values()}


def _algorithm_subclasses() -> list[type[RepresentationSAC]]:
    """The algorithms built on :class:`RepresentationSAC` (RepMTSAC, CTRLSAC, ...), once each."""
    found, pending = [], list(RepresentationSAC.__subclasses__())
    while pending:
        sub = pending.pop(0)
        if sub not in found and getattr(sub, "algo_name", None):
            found.append(sub)
        pending.extend(sub.__subclasses__())
    return found


# policy_kwargs entries a model writes into its own copy of the constructor's dict: the
# resolved observation keys (RepresentationSAC) and SB3's use_sde.
_RESOLVED_POLICY_KWARGS = ("state_keys", "task_keys", "use_sde")


def _saved_policy_kwargs(path: Any) -> dict[str, Any] | None:
    """A model file's ``policy_kwargs`` when the file holds them as plain JSON, else None."""
    if not isinstance(path, str | os.PathLike):
        return None
    try:
        saved = read_saved_data(model_path(path)).get("policy_kwargs")
    except (FileNotFoundError, ValueError):
        return None
    if not isinstance(saved, dict) or ":serialized:" in saved:
        return None
    return saved


def _same_policy_kwargs(given: Any, saved: dict[str, Any] | None) -> bool:
    """Whether ``given`` (a constructor's policy_kwargs) are the ``saved`` ones, up to tuples
    against lists and the entries the model resolved itself where ``given`` left them out."""
    import json

    if saved is None or not isinstance(given, dict):
        return False
    try:
        mine = json.loads(json.dumps(given))
    except (TypeError, ValueError):  # (a class among them: SB3 compares them itself)
        return False
    theirs = dict(saved)
    theirs.pop("device", None)  # (SB3's load drops it)
    for key in _RESOLVED_POLICY_KWARGS:
        if mine.get(key) is None:
            mine.pop(key, None)
            theirs.pop(key, None)
    return bool(mine == theirs)
