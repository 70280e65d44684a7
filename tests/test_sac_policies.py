"""sb3_repmt.common.sac_policies: SB3's SAC with an actor that reads only some keys."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from toy_envs import PointMassTasks

from sb3_repmt import algorithms
from sb3_repmt.common.sac_policies import ActorKeysSACPolicy
from sb3_repmt.protocol import ProtocolConfig, run_dir


def observations(n: int = 6) -> tuple[dict[str, th.Tensor], dict[str, th.Tensor]]:
    env = PointMassTasks()
    env.observation_space.seed(0)
    samples = [env.observation_space.sample() for _ in range(n)]
    obs = {key: th.as_tensor(np.stack([o[key] for o in samples])) for key in samples[0]}
    return obs, {**obs, "task": obs["task"] + 1.0}


def test_the_actor_ignores_the_task_and_the_critics_read_it(tmp_path):
    model = SAC(
        ActorKeysSACPolicy,
        PointMassTasks(),
        learning_starts=50,
        batch_size=32,
        seed=0,
        policy_kwargs=dict(net_arch=[32, 32], actor_keys=("state", "reference")),
    )
    assert model.actor.latent_pi[0].in_features == 4 + 2
    assert model.critic.qf0[0].in_features == 4 + 2 + 2 + 2  # state, task, reference, action
    model.learn(300)
    obs, other_task = observations()
    with th.no_grad():
        actions = model.actor(obs, deterministic=True)
        assert th.equal(actions, model.actor(other_task, deterministic=True))
        assert not th.equal(model.critic(obs, actions)[0], model.critic(other_task, actions)[0])
    model.save(tmp_path / "sac.zip")
    assert algorithms.detect_algorithm(tmp_path / "sac.zip") == "sac"
    loaded = SAC.load(tmp_path / "sac.zip")
    assert loaded.policy.actor_keys == ("state", "reference")
    with th.no_grad():
        assert th.equal(loaded.actor(obs, deterministic=True), actions)


def test_bad_options_are_clear_errors():
    with pytest.raises(ValueError, match=r"\['goal'\].*actor_keys"):
        SAC(ActorKeysSACPolicy, PointMassTasks(), policy_kwargs=dict(actor_keys=("goal",)))
    with pytest.raises(ValueError, match="share_features_extractor"):
        SAC(
            ActorKeysSACPolicy,
            PointMassTasks(),
            policy_kwargs=dict(share_features_extractor=True),
        )
    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    with pytest.raises(ValueError, match="Dict observation space; got Box"):
        ActorKeysSACPolicy(box, spaces.Box(-1.0, 1.0, (1,), np.float32), lambda _: 1e-3)


def test_a_protocol_yaml_names_it(tmp_path):
    from sb3_repmt.evaluation import load_model
    from sb3_repmt.reproduce import run_one
    from sb3_repmt.zoo import hyperparams_path, model_settings

    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path("sac").read_text()
    text = text.replace("'MultiInputPolicy'", "'ActorKeysSACPolicy'")
    text = text.replace(
        '"dict(net_arch=[128, 128])"', "\"dict(net_arch=[32, 32], actor_keys=('state',))\""
    )
    (conf / "sac.yml").write_text(text)
    assert model_settings("sac", conf_dir=conf)["policy"] is ActorKeysSACPolicy
    config = ProtocolConfig.smoke(str(tmp_path / "out"), methods=["sac"], conf_dir=str(conf))
    run_one(config, "sac", 0)
    for name in ("pretrained.zip", "finetuned.zip"):
        _, model = load_model(run_dir(config, "sac", 0) / name)
        assert isinstance(model.policy, ActorKeysSACPolicy)
        assert model.policy.actor_keys == ("state",)
