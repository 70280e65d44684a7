"""Networks shared by RepMT-SAC and CTRL-SAC: the linear-in-phi critic, mu, and the policy base.

Both algorithms write each critic as ``Q_i = <phi(s, a), w_i> + b_i`` with one feature map phi
shared by the twin critics and learned by the contrastive loss against ``mu(s')``. They differ in
what phi and mu see and in the head: RepMT-SAC's w_i is an MLP of the task descriptor, CTRL-SAC's
is a learned constant vector (see ``repmt_sac/policies.py`` and ``ctrl_sac/policies.py``).
"""

from abc import abstractmethod
from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, is_image_space
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_repmt.common.networks import ObsKeys, ensemble_mlp, last_linear, mlp
from sb3_repmt.common.utils import check_float, check_int, check_net_arch

# Scale of mu's output layer at initialisation: logits <phi, mu> start near 0, so the contrastive
# loss starts near log(B) instead of saturating on random features.
MU_OUTPUT_INIT_SCALE = 3e-3

# PyTorch >= 2.4 has a fused Adam for CPU (CUDA had it before): 2-3x faster steps on CPU, where
# Adam is a visible part of an update of these small networks.
FUSED_ADAM = tuple(int(part) for part in th.__version__.split(".")[:2]) >= (2, 4)

# Per-critic head output: w_i of shape (B, d) or (1, d), and b_i of shape (B, 1) or (1, 1).
TaskWeights = list[tuple[th.Tensor, th.Tensor]]


class RepresentationCritic(BaseModel):
    """
    Twin critics ``Q_i(s, a) = <phi_i(s, a), w_i> + b_i``: one feature map phi shared by the
    critics, or (``independent_phi``) one phi_i per critic.

    phi is an MLP of (observation keys, action) whose output is LayerNorm'd (the paper authors
    needed the normalisation for stability). With a shared phi the clipped double-Q minimum
    cannot hedge phi's own extrapolation error, and RepMT-SAC's critic ran away in pretraining
    (``docs/results/indep_phi_150k/``); independent phis are computed as one batched ensemble
    (:func:`~sb3_repmt.common.networks.ensemble_mlp`). Subclasses build ``w_heads`` and define
    :meth:`w`.

    :param observation_space: observation space
    :param action_space: action space
    :param state_keys: observation keys phi sees, with the action (None: the whole observation)
    :param feature_dim: dimension d of phi
    :param phi_arch: hidden widths of phi
    :param activation_fn: activation function
    :param n_critics: number of critics (task heads)
    :param independent_phi: one phi per critic (True) or one phi shared by all (False)
    """

    w_heads: nn.ModuleList

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        state_keys: Sequence[str] | None,
        feature_dim: int,
        phi_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        n_critics: int = 2,
        independent_phi: bool = False,
    ):
        super().__init__(observation_space, action_space)
        self.feature_dim = feature_dim
        self.n_critics = n_critics
        self.independent_phi = independent_phi
        self.n_phi = n_critics if independent_phi else 1
        self.phi_input = ObsKeys(observation_space, state_keys)
        phi_in = self.phi_input.output_dim + get_action_dim(action_space)
        self.phi_net: nn.Sequential
        if independent_phi:
            self.phi_net = ensemble_mlp(
                n_critics, phi_in, feature_dim, phi_arch, activation_fn, layer_norm_output=True
            )
        else:
            self.phi_net = mlp(
                phi_in, feature_dim, phi_arch, activation_fn, nn.LayerNorm(feature_dim)
            )

    def phi(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """The features phi_k(s, a), shape (n_phi, B, feature_dim): n_phi is 1 for a shared
        phi, ``n_critics`` for independent ones (critic i uses phi_i)."""
        features = self.phi_net(th.cat([self.phi_input(obs), actions], dim=1))
        return features if self.independent_phi else features.unsqueeze(0)

    @abstractmethod
    def w(self, obs: PyTorchObs) -> TaskWeights:
        """The heads (w_i, b_i) of each critic for these observations."""

    @staticmethod
    def q_values(phi: th.Tensor, w: TaskWeights) -> tuple[th.Tensor, ...]:
        """``Q_i = <phi_i, w_i> + b_i`` for each critic, each of shape (B, 1).

        :param phi: features of shape (n_phi, B, d) as :meth:`phi` returns them (n_phi = 1: one
            phi for every critic)
        :param w: the heads of each critic, as :meth:`w` returns them
        """
        shared = phi.shape[0] == 1
        return tuple(
            (phi[0 if shared else i] * w_i).sum(dim=1, keepdim=True) + b_i
            for i, (w_i, b_i) in enumerate(w)
        )

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return self.q_values(self.phi(obs, actions), self.w(obs))


class MuNetwork(nn.Module):
    """
    mu(s'): the next-state factor of ``P(s' | s, a) ~ <phi(s, a), mu(s')>``, bounded by tanh.

    :param observation_space: observation space
    :param keys: observation keys mu sees (None: the whole observation)
    :param feature_dim: dimension d, as phi's
    :param net_arch: hidden widths
    :param activation_fn: activation function
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        keys: Sequence[str] | None,
        feature_dim: int,
        net_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        self.mu_input = ObsKeys(observation_space, keys)
        self.mu_net = mlp(self.mu_input.output_dim, feature_dim, net_arch, activation_fn, nn.Tanh())
        output_layer = last_linear(self.mu_net)
        with th.no_grad():
            output_layer.weight.mul_(MU_OUTPUT_INIT_SCALE)
            output_layer.bias.zero_()

    def forward(self, next_obs: PyTorchObs) -> th.Tensor:
        return self.mu_net(self.mu_input(next_obs))


#: The observation parts the networks take: Box as it is, the others one-hot encoded as SB3's
#: preprocessing does.
ACCEPTED_PARTS = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


class UnsupportedObservationError(NotImplementedError, ValueError):
    """An observation part the networks cannot take. A ``NotImplementedError``, which is what
    SB3 raises for a nested Dict (so code written for SB3 catches it), and a ``ValueError``."""


def check_observation_parts(owner: str, observation_space: spaces.Space) -> None:
    """Refuse, in one line, an observation (or a part of a Dict observation) that the networks
    cannot take: a nested Dict or Tuple, Text, Graph, Sequence and the like.

    :raises UnsupportedObservationError: (a ``NotImplementedError``, as SB3's for a nested Dict,
        and a ``ValueError``) naming the part, its space and the accepted ones
    """
    parts = (
        dict(observation_space.spaces)
        if isinstance(observation_space, spaces.Dict)
        else {"(the whole observation)": observation_space}
    )
    for name, space in parts.items():
        if not isinstance(space, ACCEPTED_PARTS):
            label = name if name.startswith("(") else repr(name)
            raise UnsupportedObservationError(
                f"{owner}: the observation part {label} is {space}; accepted: "
                f"{', '.join(c.__name__ for c in ACCEPTED_PARTS)} (a Box as it is, the others "
                "one-hot encoded), or a Dict of them: flatten that part or drop it with a "
                "gymnasium wrapper (e.g. gymnasium.wrappers.FilterObservation)"
            )


def check_no_image_inputs(
    owner: str, observation_space: spaces.Space, inputs: dict[str, tuple[str, ...] | None]
) -> None:
    """Refuse, in one line, an image (SB3's ``is_image_space``: a uint8 Box of 0-255 with three
    dimensions) among the observation parts that phi, mu or the heads w take: SB3 scales images
    by 1/255 for the actor (``normalize_images=True``), while these networks take their inputs
    flattened and unscaled.

    :param inputs: the keys the networks take, by the option that names them (None: the whole
        observation, every key of a Dict)
    :raises UnsupportedObservationError: naming the part and what to do instead
    """
    for option, keys in inputs.items():
        if keys is None:
            named = (
                dict(observation_space.spaces)
                if isinstance(observation_space, spaces.Dict)
                else {"(the whole observation)": observation_space}
            )
        else:
            assert isinstance(observation_space, spaces.Dict)
            named = {key: observation_space[key] for key in keys}
        for name, space in named.items():
            if is_image_space(space, check_channels=False):
                label = name if name.startswith("(") else repr(name)
                raise UnsupportedObservationError(
                    f"{owner}: the observation part {label} (policy_kwargs['{option}']) is an "
                    f"image, {space}, which SB3 scales by 1/255 for the actor but phi, mu and w "
                    f"would take flattened and unscaled; leave it out of {option} (the actor "
                    "still sees it), give them a flat Box instead (an encoder's features, in a "
                    "wrapper), or pass normalize_images=False (no network scales it then)"
                )


class RepresentationSACPolicy(SACPolicy):
    """
    SAC policy whose critic is linear in learned features phi, plus the contrastive network mu.

    The actor is SAC's, over the whole observation. Optimizers: ``actor.optimizer`` (actor),
    ``critic.optimizer`` (the heads w, trained by the TD loss) and ``representation_optimizer``
    (phi and mu, trained by the contrastive loss and, for phi, also by the TD loss). mu has the
    hidden widths of phi.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden widths, SAC style: a list for both, or ``dict(pi=[...], qf=[...])``;
        ``qf`` gives the hidden layers of phi (and mu)
    :param activation_fn: activation function
    :param use_sde: whether to use State Dependent Exploration
    :param log_std_init: initial value of the log standard deviation
    :param use_expln: use ``expln()`` instead of ``exp()`` for a positive std with gSDE
    :param clip_mean: clip the mean output when using gSDE
    :param features_extractor_class: the actor's features extractor
        (None: ``CombinedExtractor`` for Dict observations, ``FlattenExtractor`` otherwise)
    :param features_extractor_kwargs: keyword arguments for the actor's features extractor
    :param normalize_images: whether to divide image observations by 255
    :param optimizer_class: the optimizer class, ``th.optim.Adam`` by default
    :param optimizer_kwargs: extra keyword arguments of the optimizers, except the learning rate
        (None: ``{"fused": True}`` for Adam with PyTorch >= 2.4, the same updates, faster on CPU;
        pass ``{}`` for PyTorch's default implementation)
    :param n_critics: number of critics
    :param state_keys: observation keys that phi (with the action) and mu see
    :param feature_dim: dimension d of phi and mu
    :param independent_phi: one phi per critic (a batched ensemble) instead of one shared phi
    """

    critic: RepresentationCritic
    critic_target: RepresentationCritic
    mu: MuNetwork
    representation_optimizer: th.optim.Optimizer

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
        state_keys: Sequence[str] | None = None,
        feature_dim: int = 128,
        independent_phi: bool = False,
    ):
        # Set before SACPolicy.__init__, which builds the networks (make_critic, _build).
        owner = type(self).__name__
        self.feature_dim = check_int(f"{owner}: policy_kwargs['feature_dim']", feature_dim, 1)
        n_critics = check_int(f"{owner}: policy_kwargs['n_critics']", n_critics, 1)
        log_std_init = check_float(f"{owner}: policy_kwargs['log_std_init']", log_std_init)
        clip_mean = check_float(f"{owner}: policy_kwargs['clip_mean']", clip_mean)
        net_arch = check_net_arch(
            f"{owner}: policy_kwargs['net_arch']", [256, 256] if net_arch is None else net_arch
        )
        check_observation_parts(owner, observation_space)
        self.state_keys = self._check_observation_space(observation_space, state_keys)
        if normalize_images:
            check_no_image_inputs(owner, observation_space, self.network_input_keys())
        self.independent_phi = bool(independent_phi)
        self.phi_arch = list(get_actor_critic_arch(net_arch)[1])
        if features_extractor_class is None:
            is_dict = isinstance(observation_space, spaces.Dict)
            features_extractor_class = CombinedExtractor if is_dict else FlattenExtractor
        if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW):
            optimizer_kwargs = {"fused": True} if FUSED_ADAM else {}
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
            share_features_extractor=False,
        )

    def _check_observation_space(
        self, observation_space: spaces.Space, state_keys: Sequence[str] | str | None
    ) -> tuple[str, ...] | None:
        """Validate the observation space and the key configuration; return the state keys."""
        if state_keys is None:
            return None
        return (state_keys,) if isinstance(state_keys, str) else tuple(state_keys)

    def network_input_keys(self) -> dict[str, tuple[str, ...] | None]:
        """The observation keys that phi and mu (and RepMT-SAC's heads w) take, by the option
        that names them (None: the whole observation)."""
        return {"state_keys": self.state_keys}

    def observation_keys(self) -> dict[str, Any]:
        """The resolved observation-key options of the policy (``state_keys``; RepMT-SAC's also
        ``task_keys``), which the model writes into its ``policy_kwargs`` so that a saved file
        names them, whatever the defaults of a later version."""
        return {"state_keys": self.state_keys}

    def _build(self, lr_schedule: Schedule) -> None:
        self.actor = self.make_actor()
        self.actor.optimizer = self._optimizer(self.actor.parameters(), lr_schedule)
        self.critic = self.make_critic()
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        # Target networks are always in eval mode
        self.critic_target.set_training_mode(False)
        self.mu = self.make_mu()
        # The TD loss trains the heads w; phi and mu (the representation) have their own optimizer,
        # which also applies the TD gradient of phi (see RepresentationSAC.train).
        self.critic.optimizer = self._optimizer(self.critic.w_heads.parameters(), lr_schedule)
        self.representation_optimizer = self._optimizer(
            [*self.critic.phi_net.parameters(), *self.mu.parameters()], lr_schedule
        )

    def _optimizer(self, parameters: Any, lr_schedule: Schedule) -> th.optim.Optimizer:
        return self.optimizer_class(parameters, lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    @abstractmethod
    def make_critic(
        self, features_extractor: BaseFeaturesExtractor | None = None
    ) -> RepresentationCritic:
        """Build the critic (phi and the heads w)."""

    def make_mu(self) -> MuNetwork:
        return MuNetwork(
            self.observation_space,
            self.state_keys,
            self.feature_dim,
            self.phi_arch,
            self.activation_fn,
        ).to(self.device)

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.mu.train(mode)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("share_features_extractor", None)  # always False here
        data.update(
            state_keys=self.state_keys,
            feature_dim=self.feature_dim,
            independent_phi=self.independent_phi,
        )
        return data

    def _critic_kwargs(self) -> dict[str, Any]:
        """Arguments of :class:`RepresentationCritic` common to both algorithms."""
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            state_keys=self.state_keys,
            feature_dim=self.feature_dim,
            phi_arch=self.phi_arch,
            activation_fn=self.activation_fn,
            n_critics=self.critic_kwargs["n_critics"],
            independent_phi=self.independent_phi,
        )

    def representation_modules(self) -> list[nn.Module]:
        """phi and mu: what ``freeze_representation()`` freezes (phi's target is handled apart)."""
        return [self.critic.phi_net, self.mu]
