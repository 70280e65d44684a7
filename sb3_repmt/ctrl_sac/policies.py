"""CTRL-SAC networks: ``Q_i(x, a) = <phi(x, a), w_i> + b_i`` with x the whole observation.

CTRL (Zhang et al., 2022) knows no task decomposition: it treats the augmented state
x = (state, task, reference) as the MDP state. So phi sees the whole observation and the action,
mu sees the whole next observation x', and each critic head is a task-agnostic linear map of phi.
"""

from collections.abc import Sequence
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_repmt.common.networks import check_observation_keys
from sb3_repmt.common.policies import RepresentationCritic, RepresentationSACPolicy, TaskWeights


class CTRLCritic(RepresentationCritic):
    """
    Twin critics ``Q_i(x, a) = <phi(x, a), w_i> + b_i``: the heads are learned constant vectors.
    The arguments are :class:`~sb3_repmt.common.policies.RepresentationCritic`'s.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.w_heads = nn.ModuleList(nn.Linear(self.feature_dim, 1) for _ in range(self.n_critics))

    def w(self, obs: PyTorchObs) -> TaskWeights:
        # Shapes (1, d) and (1, 1) broadcast over the batch.
        return [(head.weight, head.bias.view(1, 1)) for head in self.w_heads]


class CTRLPolicy(RepresentationSACPolicy):
    """
    Policy of CTRL-SAC: SAC's actor over the whole observation and the critic
    ``Q_i(x, a) = <phi(x, a), w_i> + b_i``, with phi on the whole observation (all keys
    flattened) and the action, and mu on the whole next observation.

    Dict and Box observation spaces are both accepted. The arguments are
    :class:`~sb3_repmt.common.policies.RepresentationSACPolicy`'s: ``state_keys`` (None, the
    default: all keys, CTRL's choice) are the Dict keys phi and mu see, and ``independent_phi``
    (False, the default, CTRL's own form and what the committed CTRL-SAC results ran with)
    gives each critic its own phi.
    """

    critic: CTRLCritic
    critic_target: CTRLCritic

    def _check_observation_space(
        self, observation_space: spaces.Space, state_keys: Sequence[str] | str | None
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
