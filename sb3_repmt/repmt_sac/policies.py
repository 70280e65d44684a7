"""RepMT-SAC networks: ``Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> + b_i(tau)``."""

from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_repmt.common.networks import (
    ObsKeys,
    check_observation_keys,
    expand_rows,
    mlp,
    unique_rows,
)
from sb3_repmt.common.policies import RepresentationCritic, RepresentationSACPolicy, TaskWeights

# The wrappers that give a Box-observation env the Dict layout RepMTPolicy needs (named by the
# error for a Box observation space).
#: The task key when ``task_keys`` is not given: the key the wrappers of :mod:`sb3_repmt.wrappers`
#: (and MultiTaskQuad-v0) put the task descriptor under.
DEFAULT_TASK_KEY = "task"

WRAPPERS_HINT = (
    "sb3_repmt.wrappers.FlatToMultiTask(env, task_indices) when the task descriptor sits at "
    "known indices of the vector (Meta-World's multi-task form), "
    "sb3_repmt.wrappers.TaskDescriptorWrapper(env, descriptor) to add a task descriptor you "
    "supply, or sb3_repmt.wrappers.GoalConditionedToMultiTask(env) for a goal-conditioned Dict "
    "env; each wrapper's policy_kwargs() gives the keys to pass"
)


class TaskHead(nn.Module):
    """
    w(tau), b(tau): an MLP of the task descriptor giving the critic's weights on phi and a bias.

    :param task_dim: size of the flattened task descriptor
    :param feature_dim: dimension d of phi
    :param net_arch: hidden widths
    :param activation_fn: activation function
    """

    def __init__(
        self,
        task_dim: int,
        feature_dim: int,
        net_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        self.feature_dim = feature_dim
        self.net = mlp(task_dim, feature_dim + 1, net_arch, activation_fn)

    def forward(self, tau: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        out = self.net(tau)
        return out[:, : self.feature_dim], out[:, self.feature_dim :]


class RepMTCritic(RepresentationCritic):
    """
    Twin critics ``Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> + b_i(tau)`` on task-invariant features
    (``phi_i = phi`` for every critic when they share one phi).

    The heads run once per distinct task of a batch
    (:func:`~sb3_repmt.common.networks.unique_rows`) and their output is copied to its rows: the
    same values and gradients, less work when the batch repeats a few tasks.

    :param task_keys: the task-descriptor keys the heads w_i see
    :param w_arch: hidden widths of each head w_i
    :param kwargs: the arguments of :class:`~sb3_repmt.common.policies.RepresentationCritic`
        (``observation_space``, a Dict; ``state_keys``, the keys phi sees; ...)
    """

    def __init__(self, task_keys: Sequence[str], w_arch: Sequence[int], **kwargs: Any):
        super().__init__(**kwargs)
        self.task_input = ObsKeys(kwargs["observation_space"], task_keys)
        self.w_heads = nn.ModuleList(
            TaskHead(self.task_input.output_dim, self.feature_dim, w_arch, kwargs["activation_fn"])
            for _ in range(self.n_critics)
        )

    def w(self, obs: PyTorchObs) -> TaskWeights:
        tau, inverse = unique_rows(self.task_input(obs))
        heads = (w_head(tau) for w_head in self.w_heads)
        return [(expand_rows(w_i, inverse), expand_rows(b_i, inverse)) for w_i, b_i in heads]


class RepMTPolicy(RepresentationSACPolicy):
    """
    Policy of RepMT-SAC: SAC's actor over the whole observation, and the critic
    ``Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> + b_i(tau)`` with phi on the state keys and w_i on
    the task keys, plus mu on the next state for the contrastive loss. Each head w_i has one
    hidden layer half as wide as phi's first.

    The observation must be a ``spaces.Dict``. ``task_keys=None`` (the default) is the key
    ``"task"``, the key the wrappers of :mod:`sb3_repmt.wrappers` write the task descriptor
    under; an observation without it needs ``task_keys`` named. ``state_keys=None`` (the
    default) gives phi and mu every key that is not a task key, in sorted order (so the order of
    the env's dict does not matter); keys given explicitly are concatenated in the order given.
    A key may be in both lists. The wrappers of :mod:`sb3_repmt.wrappers` give other envs this
    layout; on MultiTaskQuad-v0 the shipped
    settings pass ``state_keys=("state", "reference")`` and ``task_keys=("task",)``.

    :param args: the positional arguments of
        :class:`~sb3_repmt.common.policies.RepresentationSACPolicy` (observation space, a Dict;
        action space; learning rate schedule)
    :param state_keys: the state keys, seen by phi (with the action) and mu: a key or a
        sequence of keys (None: every key that is not a task key)
    :param task_keys: the task-descriptor keys, seen by the heads w_i: a key or a sequence of
        keys (None: ``"task"``)
    :param kwargs: the other arguments of
        :class:`~sb3_repmt.common.policies.RepresentationSACPolicy` (``net_arch``,
        ``feature_dim``, ``n_critics``, SAC's policy arguments ...)
    :param independent_phi: give each critic its own phi_i (one batched ensemble), so that the
        twin minimum hedges phi's extrapolation error too (True, the default:
        ``docs/results/indep_phi_150k/``); False shares one phi between the critics, as the paper
        writes the critic
    """

    critic: RepMTCritic
    critic_target: RepMTCritic

    def __init__(
        self,
        *args: Any,
        state_keys: Sequence[str] | str | None = None,
        task_keys: Sequence[str] | str | None = None,
        independent_phi: bool = True,
        **kwargs: Any,
    ):
        # Set before the base class builds the networks (checked in _check_observation_space).
        self._given_task_keys = task_keys
        self.task_keys: tuple[str, ...] = ()
        super().__init__(*args, state_keys=state_keys, independent_phi=independent_phi, **kwargs)

    def _check_observation_space(
        self, observation_space: spaces.Space, state_keys: Sequence[str] | str | None
    ) -> tuple[str, ...]:
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                "RepMTPolicy needs a gymnasium.spaces.Dict observation space with the task "
                f"descriptor under its own key(s), but got {observation_space}. Wrap the env: "
                f"{WRAPPERS_HINT}; CTRLSAC takes Box observations as they are."
            )
        available = list(observation_space.spaces)
        given = self._given_task_keys
        if given is None:
            if DEFAULT_TASK_KEY not in available:
                raise ValueError(
                    f"RepMTPolicy: the observation has no key {DEFAULT_TASK_KEY!r}, the default "
                    "task key: name the observation keys that hold the task descriptor (seen by "
                    f"the heads w(tau)), among the env's keys {available}, with "
                    "policy_kwargs=dict(task_keys=(...)); state_keys=None (the default) gives "
                    "phi and mu every other key"
                )
            given = (DEFAULT_TASK_KEY,)
        self.task_keys = check_observation_keys(
            observation_space, given, "task_keys", "RepMTPolicy"
        )
        if state_keys is None:  # (sorted: the same keys whatever the order of the env's dict)
            state_keys = tuple(sorted(key for key in available if key not in self.task_keys))
            if not state_keys:
                raise ValueError(
                    f"RepMTPolicy: every observation key {available} is a task key "
                    "(policy_kwargs['task_keys']), so phi and mu would see no state; name the "
                    "state keys with policy_kwargs=dict(state_keys=(...))"
                )
        return check_observation_keys(observation_space, state_keys, "state_keys", "RepMTPolicy")

    def network_input_keys(self) -> dict[str, tuple[str, ...] | None]:
        """The keys phi and mu take (``state_keys``) and those the heads w take
        (``task_keys``)."""
        return {**super().network_input_keys(), "task_keys": self.task_keys}

    def observation_keys(self) -> dict[str, Any]:
        """The resolved ``state_keys`` and ``task_keys`` (what the model saves in its
        ``policy_kwargs``)."""
        return {**super().observation_keys(), "task_keys": self.task_keys}

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> RepMTCritic:
        # Small heads on purpose: they run three times per update (TD, target, actor loss).
        w_arch = [max(self.phi_arch[0] // 2, 1)] if self.phi_arch else []
        return RepMTCritic(**self._critic_kwargs(), task_keys=self.task_keys, w_arch=w_arch).to(
            self.device
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(task_keys=self.task_keys)
        return data


MultiInputPolicy = RepMTPolicy
