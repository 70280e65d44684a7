"""rl-zoo3 integration: registry, default yaml, Optuna sampler and converter, the shipped
settings (model_settings, make_model, from_hyperparams) and the fine-tuning yaml's recipe."""

import optuna
import pytest
import yaml

from sb3_repmt.zoo import (
    FINE_TUNE_KEYS,
    convert_representation_sac_params,
    hyperparams_path,
    make_model,
    model_settings,
    register_with_zoo,
    sample_representation_sac_params,
    zoo_argv,
)


def test_registration_adds_our_algorithms_to_the_zoo():
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.utils import ALGOS

    from sb3_repmt import CTRLSAC, RepMTSAC

    register_with_zoo()
    assert ALGOS["repmt_sac"] is RepMTSAC and ALGOS["ctrl_sac"] is CTRLSAC
    assert hyperparams_opt.HYPERPARAMS_SAMPLER["repmt_sac"] is sample_representation_sac_params


def test_our_yaml_is_the_default_conf_unless_given():
    args = zoo_argv(["--algo", "repmt_sac", "--env", "MultiTaskQuad-v0"])
    assert args[-2:] == ["-conf", str(hyperparams_path("repmt_sac"))]
    assert "-conf" not in zoo_argv(["--algo", "sac", "--env", "Pendulum-v1"])  # zoo's own yaml
    mine = ["--algo", "repmt_sac", "-conf", "my.yml"]
    assert zoo_argv(mine) == mine


def test_sampler_samples_representation_hyperparameters():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    trial = study.ask()
    args = {"using_her_replay_buffer": False}
    params = sample_representation_sac_params(trial, n_actions=4, n_envs=1, additional_args=args)
    assert params["policy_kwargs"]["feature_dim"] in (64, 128, 256)
    assert "net_arch" in params["policy_kwargs"]
    assert 0.1 <= params["feature_coef"] <= 10.0
    assert params["feature_steps"] in (1, 2)
    assert "contrastive_temperature" not in params  # no longer an option of the algorithms
    assert 0.97 <= params["gamma"] < 1.0  # SAC's own part is there too
    assert convert_representation_sac_params(trial.params) == params


@pytest.mark.parametrize("seed", range(4))
def test_sampled_hyperparameters_build_a_model(seed):
    from toy_envs import PointMassTasks

    from sb3_repmt import RepMTSAC

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    trial = study.ask()
    args = {"using_her_replay_buffer": False}
    params = sample_representation_sac_params(trial, n_actions=2, n_envs=1, additional_args=args)
    params["policy_kwargs"]["task_keys"] = ("task",)  # the env's layout, not a hyperparameter
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), buffer_size=1_000, **params)
    assert model.feature_coef == params["feature_coef"]
    assert model.feature_steps == params["feature_steps"]
    assert model.critic.feature_dim == params["policy_kwargs"]["feature_dim"]


def test_a_trial_keeps_the_observation_keys_of_the_yaml_entry():
    """rl-zoo3 replaces the entry's policy_kwargs by a trial's: train() keeps the entry's
    state_keys and task_keys in them (RepMTPolicy has no default task keys)."""
    from sb3_repmt.zoo import _entry_policy_kwargs, _keeping_observation_keys

    args = zoo_argv(["--algo", "repmt_sac", "--env", "MultiTaskQuad-v0", "-optimize"])
    entry = _entry_policy_kwargs(args)
    assert entry["state_keys"] == ("state", "reference") and entry["task_keys"] == ("task",)
    sampler = _keeping_observation_keys(sample_representation_sac_params, entry)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    args = {"using_her_replay_buffer": False}
    params = sampler(study.ask(), n_actions=4, n_envs=1, additional_args=args)
    kwargs = params["policy_kwargs"]
    assert kwargs["state_keys"] == ("state", "reference") and kwargs["task_keys"] == ("task",)
    assert kwargs["feature_dim"] in (64, 128, 256) and "net_arch" in kwargs  # still sampled
    assert _keeping_observation_keys(sample_representation_sac_params, {}) is (
        sample_representation_sac_params
    )
    assert _entry_policy_kwargs(["--algo", "repmt_sac", "--env", "Other-v0"]) == {}


@pytest.mark.parametrize("algo", ["repmt_sac", "ctrl_sac", "sac"])
def test_shipped_settings_build_a_model(algo):
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt.algorithms import algorithm_classes

    settings = model_settings(algo)
    assert settings["env_kwargs"] == {"task_set": "source"} and settings["n_envs"] == 4
    env = make_vec_env("MultiTaskQuad-v0", n_envs=1, env_kwargs=settings["env_kwargs"])
    model = algorithm_classes()[algo](settings["policy"], env, **settings["model_kwargs"])
    assert model.batch_size == 256 and model.policy.net_arch == [128, 128]
    assert model_settings(algo, finetune=True)["env_kwargs"] == {"task_set": "ood"}


@pytest.mark.slow
def test_optimize_shares_one_study_through_an_rdb_storage(tmp_path, monkeypatch):
    """Two `train -optimize` calls (as two machines would) on one Optuna RDB storage add their
    trials to the same study, with the representation hyperparameters sampled."""
    import optuna

    from sb3_repmt.harness.cli import main

    monkeypatch.chdir(tmp_path)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    argv = ["train", "--algo", "repmt_sac", "--env", "MultiTaskQuad-v0", "-n", "300"]
    argv += ["-optimize", "--n-trials", "1", "--n-jobs", "1", "--sampler", "random"]
    argv += ["--pruner", "none", "--n-evaluations", "1", "--eval-episodes", "1"]
    argv += ["--storage", storage, "--study-name", "shared", "--env-kwargs", "episode_s:0.3"]
    argv += ["-params", "learning_starts:100", "buffer_size:1000", "n_envs:1"]
    for seed in ("1", "2"):
        assert main([*argv, "--seed", seed, "-f", str(tmp_path / f"logs{seed}")]) == 0
    study = optuna.load_study(study_name="shared", storage=storage)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    sampled = {"feature_dim", "feature_coef", "feature_steps"}
    assert all(sampled <= set(t.params) for t in study.trials)


def test_settings_record_is_json_that_compares_by_value():
    import json

    from torch import nn

    from sb3_repmt.zoo import settings_record

    record = settings_record(
        {"policy_kwargs": {"activation_fn": nn.Tanh, "net_arch": (64, 64)}, "x": float("nan")}
    )
    assert record == {
        "policy_kwargs": {
            "activation_fn": "torch.nn.modules.activation.Tanh",
            "net_arch": [64, 64],
        },
        "x": None,
    }
    assert json.loads(json.dumps(record)) == record


def test_lin_learning_rate_becomes_a_linear_schedule(tmp_path):
    """rl-zoo's ``lin_<value>`` is a schedule from the value at the start of ``learn()`` to 0 at
    its end, and it trains the model with it."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt import RepMTSAC

    pretrain = hyperparams_path("repmt_sac").read_text().replace("!!float 3e-4", "lin_3e-4")
    (tmp_path / "repmt_sac.yml").write_text(pretrain)
    settings = model_settings("repmt_sac", conf_dir=tmp_path)
    schedule = settings["model_kwargs"]["learning_rate"]
    assert [schedule(p) for p in (1.0, 0.5, 0.0)] == pytest.approx([3e-4, 1.5e-4, 0.0])

    env = make_vec_env("MultiTaskQuad-v0", n_envs=1, env_kwargs={"episode_s": 0.3})
    kwargs = {**settings["model_kwargs"], "learning_starts": 50, "buffer_size": 1000}
    model = RepMTSAC(settings["policy"], env, **kwargs).learn(100)
    lrs = [g["lr"] for g in model.actor.optimizer.param_groups]
    lrs += [g["lr"] for g in model.representation_optimizer.param_groups]
    assert max(lrs) < 1e-5  # every optimizer decayed from 3e-4 to ~0 at the end of learn()


def test_a_schedule_string_that_is_not_lin_is_an_error(tmp_path):
    text = hyperparams_path("repmt_sac").read_text().replace("!!float 3e-4", "lin_fast")
    (tmp_path / "repmt_sac.yml").write_text(text)
    with pytest.raises(ValueError, match=r"learning_rate: 'lin_fast' is not a schedule; accepted"):
        model_settings("repmt_sac", conf_dir=tmp_path)


# ------------------------------------------------------------------- fine-tuning yaml: recipe
SHIPPED_RECIPES = {
    "repmt_sac": "frozen_awac",
    "ctrl_sac": "frozen_sac",
    "sac": "trained_sac",
    "tqc": "trained_sac",
    "crossq": "trained_sac",
}


@pytest.mark.parametrize("algo", sorted(SHIPPED_RECIPES))
def test_each_fine_tuning_yaml_names_its_recipe(algo):
    from sb3_repmt import algorithms

    settings = model_settings(algo, finetune=True)
    assert settings["recipe"] == SHIPPED_RECIPES[algo]
    assert "recipe" not in settings["model_kwargs"]  # an argument of fine_tune, not of the model
    assert settings["model_kwargs"] == {"learning_starts": 2000}
    assert settings["env_kwargs"] == {"task_set": "ood"} and settings["n_envs"] == 4
    assert model_settings(algo)["recipe"] is None  # a pretraining yaml names none
    # the recipe the yaml names is one the method can use (frozen ones need a representation)
    spec = algorithms.get(algo)
    frozen = settings["recipe"].startswith("frozen")
    assert frozen == spec.has_representation


def test_fine_tune_keys_are_the_recipe_only():
    assert FINE_TUNE_KEYS == ("recipe",)


def test_a_fine_tuning_yaml_without_recipe_gives_none(tmp_path):
    text = hyperparams_path("ctrl_sac", finetune=True).read_text()
    lines = [line for line in text.splitlines() if "recipe:" not in line]
    (tmp_path / "ctrl_sac_finetune.yml").write_text("\n".join(lines) + "\n")
    settings = model_settings("ctrl_sac", finetune=True, conf_dir=tmp_path)
    assert settings["recipe"] is None and settings["model_kwargs"] == {"learning_starts": 2000}


@pytest.mark.parametrize("bad", ["frozen", "no_freeze", "FROZEN_AWAC"])
def test_an_unknown_recipe_in_a_yaml_names_the_file(tmp_path, bad):
    text = hyperparams_path("repmt_sac", finetune=True).read_text()
    path = tmp_path / "repmt_sac_finetune.yml"
    path.write_text(text.replace("recipe: frozen_awac", f"recipe: {bad}"))
    with pytest.raises(ValueError) as error:
        model_settings("repmt_sac", finetune=True, conf_dir=tmp_path)
    message = str(error.value)
    assert str(path) in message and f"unknown fine-tuning recipe {bad!r}" in message
    assert "MultiTaskQuad-v0: recipe" in message and "frozen_awac" in message  # the accepted


# ------------------------------------------------------------------ make_model, from_hyperparams
def _yaml_entry(algo):
    return yaml.safe_load(hyperparams_path(algo).read_text())["MultiTaskQuad-v0"]


def test_from_hyperparams_builds_the_model_of_the_yaml():
    from sb3_repmt import RepMTSAC

    entry = _yaml_entry("repmt_sac")
    # buffer_size is overridden to keep the test's memory small: overrides replace the yaml's
    model = RepMTSAC.from_hyperparams(seed=3, buffer_size=1_000)
    assert type(model) is RepMTSAC and model.seed == 3
    assert model.gamma == entry["gamma"] == 0.98
    assert model.learning_starts == entry["learning_starts"] == 5000
    assert model.n_envs == model.env.num_envs == entry["n_envs"] == 4
    assert model.batch_size == entry["batch_size"] and model.tau == entry["tau"]
    assert model.gradient_steps == entry["gradient_steps"]
    assert model.feature_coef == entry["feature_coef"]
    assert model.contrastive_members == entry["contrastive_members"]
    assert model.policy.net_arch == [128, 128] and model.critic.feature_dim == 128
    assert model.learning_rate == pytest.approx(3e-4)
    assert model.buffer_size == 1_000
    assert model.env.get_attr("task_set") == [entry["env_kwargs"]["task_set"]] * 4


def test_make_model_builds_each_algorithm_with_its_envs():
    from gymnasium import spaces

    from sb3_repmt import CTRLSAC

    ctrl = CTRLSAC.from_hyperparams(seed=0, n_envs=1, buffer_size=1_000, learning_starts=7)
    assert type(ctrl) is CTRLSAC and ctrl.n_envs == 1 and ctrl.learning_starts == 7
    assert ctrl.gamma == _yaml_entry("ctrl_sac")["gamma"]
    # CrossQ learns on flat observations: the yaml's FlattenObservation wraps its envs
    crossq = make_model("crossq", n_envs=1, buffer_size=1_000)
    assert type(crossq).__name__ == "CrossQ"
    assert isinstance(crossq.observation_space, spaces.Box)
    assert crossq.policy_delay == _yaml_entry("crossq")["policy_delay"]
    with pytest.raises(ValueError, match="no entry for 'Pendulum-v1'"):
        make_model("sac", env_id="Pendulum-v1")


@pytest.mark.parametrize(
    "finetune, line, named",
    [
        (True, "  freeze: false\n", "['freeze'] are not fine-tuning settings"),
        (True, "  learning_rate: !!float 1e-4\n", "['learning_rate'] are not fine-tuning"),
        (False, "  actor_learning_rate: !!float 1e-4\n", "not arguments of repmt_sac's"),
        (False, "  recipe: frozen_awac\n", "['recipe'] are not arguments"),
    ],
)
def test_a_yaml_key_that_nothing_reads_is_refused_naming_the_file(tmp_path, finetune, line, named):
    """An old --conf-dir (0.1's fine-tuning options, removed constructor options) fails instead
    of running the defaults without them."""
    path = tmp_path / hyperparams_path("repmt_sac", finetune).name
    path.write_text(hyperparams_path("repmt_sac", finetune).read_text() + line)
    with pytest.raises(ValueError) as error:
        model_settings("repmt_sac", finetune=finetune, conf_dir=tmp_path)
    assert str(path) in str(error.value) and named in str(error.value)
