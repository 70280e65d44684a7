"""CTRL-SAC networks: ``Q_i(x, a) = <phi(x, a), w_i> + b_i`` with x the whole observation.

CTRL (Zhang et al., 2022) knows no task decomposition: it treats the augmented state
x = (state, task, reference) as the MDP state. So phi sees the whole observation and the action,
mu sees the whole next observation x', and each critic head is a task-agnostic linear map of phi.
"""

from collections.abc import Sequence

from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_repmt.common.networks import check_observation_keys
from sb3_repmt.common.policies import RepresentationCritic, RepresentationSACPolicy, TaskWeights


class CTRLCritic(RepresentationCritic):
    """
    Twin critics ``Q_i(x, a) = <phi(x, a), w_i> + b_i``: the heads are learned constant vectors.

    :param observation_space: observation space
    :param action_space: action space
    :param state_keys: observation keys phi sees, with the action (None: the whole observation)
    :param feature_dim: dimension d of phi
    :param phi_arch: hidden widths of phi
    :param activation_fn: activation function
    :param n_critics: number of critics
    :param independent_phi: one phi per critic instead of one shared phi
    """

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
        super().__init__(
            observation_space,
            action_space,
            state_keys,
            feature_dim,
            phi_arch,
            activation_fn,
            n_critics,
            independent_phi,
        )
        self.w_heads = nn.ModuleList(nn.Linear(feature_dim, 1) for _ in range(n_critics))

    def w(self, obs: PyTorchObs) -> TaskWeights:
        # Shapes (1, d) and (1, 1) broadcast over the batch.
        return [(head.weight, head.bias.view(1, 1)) for head in self.w_heads]


class CTRLPolicy(RepresentationSACPolicy):
    """
    Policy of CTRL-SAC: SAC's actor over the whole observation and the critic
    ``Q_i(x, a) = <phi(x, a), w_i> + b_i``, with phi on the whole observation (all keys
    flattened) and the action, and mu on the whole next observation.

    Dict and Box observation spaces are both accepted.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden widths, SAC style: a list for both, or ``dict(pi=[...], qf=[...])``;
        ``qf`` gives the hidden layers of phi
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
        (None: ``{"fused": True}`` for Adam with PyTorch >= 2.4, faster on CPU; ``{}``: PyTorch's
        default)
    :param n_critics: number of critics, each with its own linear head
    :param state_keys: the Dict keys phi and mu see (None: all keys, CTRL's choice)
    :param feature_dim: dimension d of phi and mu
    :param independent_phi: one phi per critic (a batched ensemble); False (the default, CTRL's
        own form and what the committed CTRL-SAC results ran with) shares one phi
    """

    critic: CTRLCritic
    critic_target: CTRLCritic

    def _check_observation_space(
        self, observation_space: spaces.Space, state_keys: Sequence[str] | None
    ) -> tuple[str, ...] | None:
        if state_keys is None:
            return None
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"CTRLPolicy: policy_kwargs['state_keys'] selects keys of a gymnasium.spaces.Dict "
                f"observation space, but got {observation_space}. Leave state_keys=None to use "
                "the whole observation."
            )
        return check_observation_keys(observation_space, state_keys, "state_keys", "CTRLPolicy")

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> CTRLCritic:
        return CTRLCritic(**self._critic_kwargs()).to(self.device)


MlpPolicy = CTRLPolicy
MultiInputPolicy = CTRLPolicy
