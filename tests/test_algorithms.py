"""The algorithm registry: one entry per algorithm, consistent with its yaml files, and model
files told apart and loaded without trusting their class."""

import numpy as np
import pytest
import yaml
from gymnasium import spaces

from sb3_repmt import algorithms
from sb3_repmt.harness.evaluation import (
    FlattenedObservationPolicy,
    as_dict_observation_policy,
    evaluate_quad_suites,
    flatten_observation,
    value_estimates,
)
from sb3_repmt.zoo import ZOO_ALGOS, hyperparams_path, model_settings

TINY = dict(learning_starts=10, buffer_size=500, batch_size=16, seed=0, device="cpu")


def test_every_entry_has_its_yaml_files_and_a_unique_label_and_colour():
    specs = list(algorithms.ALGORITHMS.values())
    assert algorithms.names() == ["repmt_sac", "ctrl_sac", "sac", "tqc", "crossq"]
    assert len({s.label for s in specs}) == len({s.color for s in specs}) == len(specs)
    assert set(ZOO_ALGOS) == {"repmt_sac", "ctrl_sac"}  # rl-zoo3 knows the others
    for spec in specs:
        for finetune in (False, True):
            entry = yaml.safe_load(hyperparams_path(spec.name, finetune).read_text())
            assert "MultiTaskQuad-v0" in entry, (spec.name, finetune)
        entry = yaml.safe_load(hyperparams_path(spec.name).read_text())["MultiTaskQuad-v0"]
        # The registry's flattening and the yaml rl-zoo3 reads agree.
        wrapper = entry.get("env_wrapper")
        assert (wrapper == "gymnasium.wrappers.FlattenObservation") == spec.flatten_observation
        assert spec.algorithm_class().__name__ in spec.class_path


def test_unknown_names_list_the_accepted_ones():
    with pytest.raises(ValueError, match=r"unknown algorithm 'ppo'; accepted: \['repmt_sac'"):
        algorithms.get("ppo")


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A tiny trained model of every algorithm from its shipped settings: {name: (path, model)}."""
    from stable_baselines3.common.env_util import make_vec_env

    root = tmp_path_factory.mktemp("models")
    models = {}
    for name, spec in algorithms.ALGORITHMS.items():
        settings = model_settings(name)
        kwargs = {**settings["model_kwargs"], **TINY}
        env = make_vec_env(
            "MultiTaskQuad-v0",
            n_envs=1,
            env_kwargs={"episode_s": 0.4},
            wrapper_class=spec.env_wrapper(),
        )
        model = spec.algorithm_class()(settings["policy"], env, **kwargs)
        model.learn(60)
        model.save(root / f"{name}.zip")
        models[name] = (root / f"{name}.zip", model)
    return models


def test_model_files_are_told_apart_and_loaded_with_their_class(saved):
    for name, (path, model) in saved.items():
        assert algorithms.detect_algorithm(path) == name
        assert algorithms.detect_algorithm(path.with_suffix("")) == name  # SB3 adds .zip too
        found, loaded = algorithms.load_model(path, device="cpu")
        assert found == name and type(loaded) is type(model)
        obs = loaded.observation_space.sample()
        expected = model.predict(obs, deterministic=True)[0]
        assert np.array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    with pytest.raises(ValueError, match="holds a sac model, not a tqc model"):
        algorithms.load_model(saved["sac"][0], expected_algo="tqc")


def test_a_truncated_model_with_readable_metadata_is_reported(saved, tmp_path):
    import zipfile

    path, _ = saved["tqc"]
    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(broken, "w") as target:
        target.writestr("data", source.read("data"))  # the metadata, but no parameters
    assert algorithms.detect_algorithm(broken) == "tqc"
    with pytest.raises(ValueError, match="truncated or corrupt"):
        algorithms.load_model(broken)


def test_flat_observation_models_act_and_are_valued_on_the_envs_dict_observations(saved):
    _, crossq = saved["crossq"]
    assert isinstance(crossq.observation_space, spaces.Box)
    policy = as_dict_observation_policy(crossq)
    assert isinstance(policy, FlattenedObservationPolicy)
    assert as_dict_observation_policy(saved["sac"][1]) is saved["sac"][1]
    from gymnasium.wrappers import FlattenObservation

    from multitask_quad.env import MultiTaskQuadEnv

    env = MultiTaskQuadEnv(episode_s=0.4)
    flat_env = FlattenObservation(MultiTaskQuadEnv(episode_s=0.4))
    obs, _ = env.reset(seed=3)
    flat, _ = flat_env.reset(seed=3)
    np.testing.assert_array_equal(flatten_observation(obs), flat)  # gymnasium's own order
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    np.testing.assert_array_equal(flatten_observation(batch, batched=True), np.stack([flat, flat]))
    action, _ = policy.predict(obs)
    np.testing.assert_array_equal(action, crossq.predict(flat, deterministic=True)[0])
    for name in ("tqc", "crossq"):
        _, model = saved[name]
        metrics, episodes = evaluate_quad_suites(
            model, "source", env_kwargs={"episode_s": 0.4}, return_episodes=True
        )
        values = value_estimates(model, episodes["source"])
        assert np.isfinite(values["q_s0"]) and values["mc_return_s0"] > 0
        assert metrics["source"]["episodes"] == 3
