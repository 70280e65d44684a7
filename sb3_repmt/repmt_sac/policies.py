"""RepMT-SAC networks: ``Q_i(s, a; tau) = <phi(s, a), w_i(tau)> + b_i(tau)``."""

from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_repmt.common.networks import (
    ObsKeys,
    check_observation_keys,
    expand_rows,
    last_linear,
    mlp,
    unique_rows,
)
from sb3_repmt.common.policies import RepresentationCritic, RepresentationSACPolicy, TaskWeights
from sb3_repmt.common.utils import check_int, check_widths

# phi and mu see the vehicle state and the reference window (the tracking error), the heads only
# the task descriptor, so that with phi frozen Q is linear in a task-level w(tau) (Algorithm 2).
# Chosen by a pre-registered rule over 5 seeds at 250k: docs/results/task_only_heads_250k/.
DEFAULT_STATE_KEYS = ("state", "reference")
DEFAULT_TASK_KEYS = ("task",)


class TaskHead(nn.Module):
    """
    w(tau): an MLP of the task descriptor giving the critic's weights on phi (and a bias).

    :param task_dim: size of the flattened task descriptor
    :param feature_dim: dimension d of phi
    :param net_arch: hidden widths
    :param activation_fn: activation function
    :param task_bias: also output a task-dependent bias b(tau)
    """

    def __init__(
        self,
        task_dim: int,
        feature_dim: int,
        net_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        task_bias: bool = True,
    ):
        super().__init__()
        self.feature_dim = feature_dim
        self.task_bias = task_bias
        self.net = mlp(task_dim, feature_dim + int(task_bias), net_arch, activation_fn)

    def forward(self, tau: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        out = self.net(tau)
        if self.task_bias:
            return out[:, : self.feature_dim], out[:, self.feature_dim :]
        return out, out.new_zeros(out.shape[0], 1)


class BlockTaskHead(nn.Module):
    """
    The heads of a two-block phi: ``w = [w_main(tau), w_block(x)]`` and ``b = b_main(tau)``.

    ``w_main`` weighs phi's first block and sees the task keys; ``w_block`` weighs the second
    block (phi of the vehicle state and the action) and sees its own keys (by default the task
    and the reference window, so that the weights on state features depend on the tracking
    error, as in the previous default's heads).

    :param task_dim: size of the task input of ``w_main``
    :param block_input_dim: size of the input of ``w_block``
    :param main_dim: size of phi's first block
    :param block_dim: size of phi's second block
    :param net_arch: hidden widths of each head
    :param activation_fn: activation function
    :param task_bias: ``w_main`` also outputs a bias b(tau)
    """

    def __init__(
        self,
        task_dim: int,
        block_input_dim: int,
        main_dim: int,
        block_dim: int,
        net_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        task_bias: bool = True,
    ):
        super().__init__()
        self.task_bias = task_bias
        self.main = TaskHead(task_dim, main_dim, net_arch, activation_fn, task_bias)
        self.block = TaskHead(block_input_dim, block_dim, net_arch, activation_fn, False)

    def forward(
        self, tau: th.Tensor, block_input: th.Tensor, inverse: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``inverse``: when ``tau`` holds the distinct rows of the batch
        (:func:`~sb3_repmt.common.networks.unique_rows`), their index for each row."""
        w_main, b = self.main(tau)
        w_block, _ = self.block(block_input)
        return th.cat([expand_rows(w_main, inverse), w_block], dim=1), expand_rows(b, inverse)


class RepMTCritic(RepresentationCritic):
    """
    Twin critics ``Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> + b_i(tau)`` on task-invariant features
    (``phi_i = phi`` for every critic when they share one phi).

    :param observation_space: observation space (Dict)
    :param action_space: action space
    :param state_keys: the state keys phi sees, with the action
    :param task_keys: the task-descriptor keys the heads w_i see
    :param feature_dim: dimension d of phi
    :param phi_arch: hidden widths of phi
    :param w_arch: hidden widths of each head w_i
    :param activation_fn: activation function
    :param n_critics: number of critics
    :param task_bias: add a task-dependent bias b_i(tau)
    :param independent_phi: one phi per critic instead of one shared phi
    :param shared_phi_layers: with ``independent_phi``, phi's first hidden layers the critics share
    :param phi_hidden_layer_norm: LayerNorm each hidden layer of phi too
    :param state_block_dim: size of phi's second block (phi of ``state_block_keys`` and the
        action, weighed by heads of ``state_block_task_keys``); 0: none
    :param state_block_keys: the observation keys of phi's second block
    :param state_block_task_keys: the observation keys of the heads of phi's second block
    :param unique_task_heads: run the heads of ``task_keys`` once per distinct task of a batch
        (:func:`~sb3_repmt.common.networks.unique_rows`) and copy their output to its rows: the
        same values and gradients, less work when the batch repeats a few tasks
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        state_keys: Sequence[str],
        task_keys: Sequence[str],
        feature_dim: int,
        phi_arch: Sequence[int],
        w_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        n_critics: int = 2,
        task_bias: bool = True,
        independent_phi: bool = False,
        shared_phi_layers: int = 0,
        phi_hidden_layer_norm: bool = False,
        state_block_dim: int = 0,
        state_block_keys: Sequence[str] = ("state",),
        state_block_task_keys: Sequence[str] = ("task", "reference"),
        unique_task_heads: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            state_keys,
            feature_dim,
            phi_arch,
            activation_fn,
            n_critics,
            independent_phi,
            shared_phi_layers,
            phi_hidden_layer_norm,
            state_block_dim,
            state_block_keys,
        )
        self.task_input = ObsKeys(observation_space, task_keys)
        self.unique_task_heads = unique_task_heads
        self.w_heads: nn.ModuleList
        if state_block_dim:
            self.block_task_input = ObsKeys(observation_space, state_block_task_keys)
            self.w_heads = nn.ModuleList(
                BlockTaskHead(
                    self.task_input.output_dim,
                    self.block_task_input.output_dim,
                    feature_dim - state_block_dim,
                    state_block_dim,
                    w_arch,
                    activation_fn,
                    task_bias,
                )
                for _ in range(n_critics)
            )
        else:
            self.w_heads = nn.ModuleList(
                TaskHead(self.task_input.output_dim, feature_dim, w_arch, activation_fn, task_bias)
                for _ in range(n_critics)
            )

    def w(self, obs: PyTorchObs) -> TaskWeights:
        tau = self.task_input(obs)
        inverse = None
        if self.unique_task_heads:
            tau, inverse = unique_rows(tau)
        if self.state_block_dim:
            block_input = self.block_task_input(obs)
            return [w_head(tau, block_input, inverse) for w_head in self.w_heads]
        heads = (w_head(tau) for w_head in self.w_heads)
        return [(expand_rows(w_i, inverse), expand_rows(b_i, inverse)) for w_i, b_i in heads]

    def head_has_bias(self, i: int) -> bool:
        return self.w_heads[i].task_bias

    def _check_one_head(self) -> None:
        if self.state_block_dim:
            raise ValueError(
                "the closed-form head fit needs one linear output layer per critic head; a "
                "critic with a second phi block (policy_kwargs['state_block_dim'] > 0) has two. "
                "Fine-tune it with fit_heads=False"
            )

    def head_inputs(self, obs: PyTorchObs, i: int) -> th.Tensor:
        self._check_one_head()
        hidden = self.w_heads[i].net[:-1](self.task_input(obs))  # the task input if no hidden layer
        return th.cat([hidden, th.ones_like(hidden[:, :1])], dim=1)

    def head_output_size(self, i: int) -> int:
        self._check_one_head()
        return last_linear(self.w_heads[i].net).in_features + 1

    def set_head_parameters(self, i: int, theta: th.Tensor) -> None:
        self._check_one_head()
        output_layer = last_linear(self.w_heads[i].net)
        p = theta.reshape(output_layer.out_features, output_layer.in_features + 1)
        with th.no_grad():
            output_layer.weight.copy_(p[:, :-1])
            output_layer.bias.copy_(p[:, -1])


class RepMTPolicy(RepresentationSACPolicy):
    """
    Policy of RepMT-SAC: SAC's actor over the whole observation, and the critic
    ``Q_i(s, a; tau) = <phi(s, a), w_i(tau)> (+ b_i(tau))`` with phi on the state keys and w_i on
    the task keys, plus mu on the next state for the contrastive loss.

    The observation must be a ``spaces.Dict``; the defaults match MultiTaskQuad-v0.

    :param observation_space: observation space (Dict)
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden widths, SAC style: a list for both, or ``dict(pi=[...], qf=[...])``;
        ``qf`` gives the hidden layers of phi
    :param activation_fn: activation function
    :param use_sde: whether to use State Dependent Exploration
    :param log_std_init: initial value of the log standard deviation
    :param use_expln: use ``expln()`` instead of ``exp()`` for a positive std with gSDE
    :param clip_mean: clip the mean output when using gSDE
    :param features_extractor_class: the actor's features extractor (None: ``CombinedExtractor``)
    :param features_extractor_kwargs: keyword arguments for the actor's features extractor
    :param normalize_images: whether to divide image observations by 255
    :param optimizer_class: the optimizer class, ``th.optim.Adam`` by default
    :param optimizer_kwargs: extra keyword arguments of the optimizers, except the learning rate
        (None: ``{"fused": True}`` for Adam with PyTorch >= 2.4, faster on CPU; ``{}``: PyTorch's
        default)
    :param n_critics: number of critics, each with its own head w_i
    :param state_keys: the task-invariant state keys, seen by phi (with the action) and mu
    :param task_keys: the task-descriptor keys, seen by the heads w_i
    :param feature_dim: dimension d of phi, mu and w
    :param mu_arch: hidden widths of mu (None: the same as phi's)
    :param w_arch: hidden widths of each head w_i (None: one layer half as wide as phi's first,
        [128] by default)
    :param task_bias: add a task-dependent bias b_i(tau) to each critic
    :param independent_phi: give each critic its own phi_i (one batched ensemble), so that the
        twin minimum hedges phi's extrapolation error too (True, the default); False shares one
        phi between the critics, as the paper writes the critic
    :param shared_phi_layers: with ``independent_phi``, how many of phi's first hidden layers the
        critics share (0, the default: none; ``len(net_arch)``: only phi's output layer is per
        critic)
    :param phi_hidden_layer_norm: LayerNorm each hidden layer of phi before its activation
        (False, the default: only phi's output is LayerNorm'd)
    :param state_block_dim: how many of the ``feature_dim`` features are a second phi block
        that sees only ``state_block_keys`` and the action, weighed by heads of
        ``state_block_task_keys`` (0, the default: none). The first block (phi of
        ``state_keys``, heads of ``task_keys``) transfers the pretrained values to new
        references; a phi of the state alone keeps its ranking of actions on them
        (``docs/results/advantage_probe/``). Screened in ``docs/results/state_block_150k/``
        (better ranking in every seed, one seed of three transferred worse zero-shot): an
        option, not the default. The closed-form head fit needs one block
    :param state_block_keys: the observation keys of the second block, some of ``state_keys``
    :param state_block_task_keys: the observation keys of the second block's heads
    :param unique_task_heads: compute the heads of ``task_keys`` once per distinct task of a
        batch (True, the default): the same values and gradients up to float rounding, and less
        work when the batch repeats a few tasks (the three source tasks of MultiTaskQuad-v0):
        10% of an update's arithmetic at the shipped widths (its time: within the noise), 25% of
        its time with heads of [256, 256]; False computes them on every row (the computation of
        model files saved before the option)
    :param actor_keys: the observation keys the actor reads (None, the default: all of them);
        ``("state", "reference")`` gives an actor that does not read the task descriptor (the
        reference window carries what tracking needs), so that none of its weights acts on task
        coefficients the source tasks never switched on
    """

    critic: RepMTCritic
    critic_target: RepMTCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        state_keys: Sequence[str] = DEFAULT_STATE_KEYS,
        task_keys: Sequence[str] = DEFAULT_TASK_KEYS,
        feature_dim: int = 128,
        mu_arch: list[int] | None = None,
        w_arch: list[int] | None = None,
        task_bias: bool = True,
        independent_phi: bool = True,
        shared_phi_layers: int = 0,
        phi_hidden_layer_norm: bool = False,
        state_block_dim: int = 0,
        state_block_keys: Sequence[str] = ("state",),
        state_block_task_keys: Sequence[str] = ("task", "reference"),
        unique_task_heads: bool = True,
        actor_keys: Sequence[str] | None = None,
    ):
        # Set before the base class builds the networks (checked in _check_observation_space).
        self.task_keys = tuple(task_keys)
        self.state_block_dim = check_int(
            "RepMTPolicy: policy_kwargs['state_block_dim']", state_block_dim, 0
        )
        self.state_block_keys = state_block_keys
        self.state_block_task_keys = state_block_task_keys
        if w_arch is not None:
            w_arch = check_widths(f"{type(self).__name__}: policy_kwargs['w_arch']", w_arch)
        self.w_arch = w_arch
        self.task_bias = task_bias
        self.unique_task_heads = bool(unique_task_heads)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            state_keys=state_keys,
            feature_dim=feature_dim,
            mu_arch=mu_arch,
            independent_phi=independent_phi,
            shared_phi_layers=shared_phi_layers,
            phi_hidden_layer_norm=phi_hidden_layer_norm,
            actor_keys=actor_keys,
        )

    def _check_observation_space(
        self, observation_space: spaces.Space, state_keys: Sequence[str] | None
    ) -> tuple[str, ...]:
        state_keys = DEFAULT_STATE_KEYS if state_keys is None else state_keys
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                "RepMTPolicy needs a gymnasium.spaces.Dict observation space that separates "
                f"the task-invariant state (keys {tuple(state_keys)}, seen by phi and mu) from "
                f"the task descriptor (keys {self.task_keys}, seen by w), but got "
                f"{observation_space}. "
                "Make the environment return a dict of those keys (e.g. with a gymnasium "
                "ObservationWrapper), or name your keys with "
                "policy_kwargs=dict(state_keys=(...), task_keys=(...))."
            )
        self.task_keys = check_observation_keys(
            observation_space, self.task_keys, "task_keys", "RepMTPolicy"
        )
        state_keys = check_observation_keys(
            observation_space, state_keys, "state_keys", "RepMTPolicy"
        )
        if self.state_block_dim >= self.feature_dim:
            raise ValueError(
                "RepMTPolicy: policy_kwargs['state_block_dim'] is the part of feature_dim "
                f"({self.feature_dim}) given to phi's second block, so it must be between 0 and "
                f"{self.feature_dim - 1}; got {self.state_block_dim}"
            )
        keys = self.state_block_keys
        self.state_block_keys = (keys,) if isinstance(keys, str) else tuple(keys)
        if self.state_block_dim and (
            not self.state_block_keys or any(key not in state_keys for key in self.state_block_keys)
        ):
            raise ValueError(
                "RepMTPolicy: policy_kwargs['state_block_keys'] must name some of the observation "
                f"keys phi sees ({state_keys}) for its second block; got {self.state_block_keys}"
            )
        self.state_block_task_keys = check_observation_keys(
            observation_space, self.state_block_task_keys, "state_block_task_keys", "RepMTPolicy"
        )
        return state_keys

    def default_w_arch(self) -> list[int]:
        # Small on purpose: the heads run three times per update (TD, target, actor loss).
        return [max(self.phi_arch[0] // 2, 1)] if self.phi_arch else []

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> RepMTCritic:
        return RepMTCritic(
            **self._critic_kwargs(),
            task_keys=self.task_keys,
            w_arch=self.default_w_arch() if self.w_arch is None else self.w_arch,
            task_bias=self.task_bias,
            state_block_dim=self.state_block_dim,
            state_block_keys=self.state_block_keys,
            state_block_task_keys=self.state_block_task_keys,
            unique_task_heads=self.unique_task_heads,
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            task_keys=self.task_keys,
            w_arch=self.w_arch,
            task_bias=self.task_bias,
            state_block_dim=self.state_block_dim,
            state_block_keys=self.state_block_keys,
            state_block_task_keys=self.state_block_task_keys,
            unique_task_heads=self.unique_task_heads,
        )
        return data


MultiInputPolicy = RepMTPolicy
