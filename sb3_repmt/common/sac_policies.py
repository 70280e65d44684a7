"""SB3's SAC policy with an actor that reads only some observation keys: the baseline's
counterpart of the ``actor_keys`` option of RepMT-SAC's and CTRL-SAC's policies."""

from collections.abc import Sequence
from typing import Any

from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import Actor as SACActor
from stable_baselines3.sac.policies import MultiInputPolicy, SACPolicy

from sb3_repmt.common.networks import KeysExtractor, check_observation_keys


class ActorKeysSACPolicy(MultiInputPolicy):
    """
    SB3's SAC policy for Dict observations (``MultiInputPolicy``) whose actor reads only
    ``actor_keys``; the critics read the whole observation, as in SB3.

    The baseline's counterpart of ``actor_keys`` of RepMT-SAC's and CTRL-SAC's policies, so that
    the same change can be given to SAC: ``SAC(ActorKeysSACPolicy, env,
    policy_kwargs=dict(actor_keys=("state", "reference")))``; in a yaml file of this package's
    protocol, ``policy: 'ActorKeysSACPolicy'`` (rl-zoo3's own trainer knows only SB3's names).
    The actor's features extractor is a :class:`KeysExtractor` of those keys; the critics' is
    ``features_extractor_class`` (SB3's ``CombinedExtractor`` by default), never shared with the
    actor.

    :param actor_keys: the observation keys the actor reads
    :param args: SB3's ``MultiInputPolicy`` arguments
    :param kwargs: SB3's ``MultiInputPolicy`` keyword arguments (``share_features_extractor``
        must stay False)
    """

    def __init__(
        self, *args: Any, actor_keys: Sequence[str] = ("state", "reference"), **kwargs: Any
    ):
        observation_space = kwargs.get("observation_space", args[0] if args else None)
        if kwargs.get("share_features_extractor", False):
            raise ValueError(
                "ActorKeysSACPolicy: share_features_extractor=True would give the critics the "
                "actor's keys only; leave it False"
            )
        self.actor_keys = check_observation_keys(
            observation_space, actor_keys, "actor_keys", "ActorKeysSACPolicy"
        )
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> SACActor:
        if features_extractor is None:
            features_extractor = KeysExtractor(self.observation_space, self.actor_keys)
        return super().make_actor(features_extractor)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_keys=self.actor_keys)
        return data


# Policy classes of this package that yaml files name by a string (``policy: 'Name'``).
POLICY_CLASSES: dict[str, type[SACPolicy]] = {"ActorKeysSACPolicy": ActorKeysSACPolicy}
