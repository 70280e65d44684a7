"""rl-zoo3 integration: registry, default yaml, Optuna sampler and converter."""

import optuna
import pytest

from sb3_repmt.zoo import (
    convert_representation_sac_params,
    hyperparams_path,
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
    assert params["feature_steps"] in (1, 2) and 0.1 <= params["contrastive_temperature"] <= 1.0
    assert 0.97 <= params["gamma"] < 1.0  # SAC's own part is there too
    assert convert_representation_sac_params(trial.params) == params


def test_converter_reads_trials_sampled_before_the_rename():
    old_trial = {
        "one_minus_gamma": 0.01,
        "batch_size_pow": 6,
        "learning_rate": 1e-3,
        "train_freq": 2,
        "tau": 0.01,
        "net_arch": "small",
        "feature_dim": 64,
        "feature_coef": 1.0,
        "feature_steps": 1,
        "temperature": 0.3,
    }
    params = convert_representation_sac_params(old_trial)
    assert params["contrastive_temperature"] == 0.3 and "temperature" not in params
    assert old_trial["temperature"] == 0.3  # the trial's parameters are not changed


@pytest.mark.parametrize("seed", range(4))
def test_sampled_hyperparameters_build_a_model(seed):
    from toy_envs import PointMassTasks

    from sb3_repmt import RepMTSAC

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    trial = study.ask()
    args = {"using_her_replay_buffer": False}
    params = sample_representation_sac_params(trial, n_actions=2, n_envs=1, additional_args=args)
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), buffer_size=1_000, **params)
    assert model.contrastive_temperature == params["contrastive_temperature"]


@pytest.mark.parametrize("algo", ["repmt_sac", "ctrl_sac", "sac"])
def test_shipped_settings_build_a_model(algo):
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt.evaluation import algorithm_classes

    settings = model_settings(algo)
    assert settings["env_kwargs"] == {"task_set": "source"} and settings["n_envs"] == 4
    env = make_vec_env("MultiTaskQuad-v0", n_envs=1, env_kwargs=settings["env_kwargs"])
    model = algorithm_classes()[algo](settings["policy"], env, **settings["model_kwargs"])
    assert model.batch_size == 256 and model.policy.net_arch == [128, 128]
    assert model_settings(algo, finetune=True)["env_kwargs"] == {"task_set": "ood"}


def test_optimize_shares_one_study_through_an_rdb_storage(tmp_path, monkeypatch):
    """Two `train -optimize` calls (as two machines would) on one Optuna RDB storage add their
    trials to the same study, with the representation hyperparameters sampled."""
    import optuna

    from sb3_repmt.cli import main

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
    assert all("contrastive_temperature" in t.params for t in study.trials)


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
    """rl-zoo's ``lin_<value>``, in a pretraining and in a fine-tuning yaml, is a schedule from
    the value at the start of ``learn()`` to 0 at its end, and it trains the model with it."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt import RepMTSAC

    pretrain = hyperparams_path("repmt_sac").read_text().replace("!!float 3e-4", "lin_3e-4")
    (tmp_path / "repmt_sac.yml").write_text(pretrain)
    finetune = hyperparams_path("repmt_sac", True).read_text() + "  learning_rate: lin_4e-4\n"
    (tmp_path / "repmt_sac_finetune.yml").write_text(finetune)
    settings = model_settings("repmt_sac", conf_dir=tmp_path)
    schedule = settings["model_kwargs"]["learning_rate"]
    assert [schedule(p) for p in (1.0, 0.5, 0.0)] == pytest.approx([3e-4, 1.5e-4, 0.0])
    ft_schedule = model_settings("repmt_sac", finetune=True, conf_dir=tmp_path)
    assert ft_schedule["fine_tune_kwargs"]["learning_rate"](1.0) == pytest.approx(4e-4)
    assert "learning_rate" not in ft_schedule["model_kwargs"]

    env = make_vec_env("MultiTaskQuad-v0", n_envs=1, env_kwargs={"episode_s": 0.3})
    kwargs = {**settings["model_kwargs"], "learning_starts": 50, "buffer_size": 1000}
    model = RepMTSAC(settings["policy"], env, **kwargs).learn(100)
    lrs = [g["lr"] for g in model.actor.optimizer.param_groups]
    lrs += [g["lr"] for g in model.representation_optimizer.param_groups]
    assert max(lrs) < 1e-5  # every optimizer decayed from 3e-4 to ~0 at the end of learn()


def test_lin_actor_learning_rate_becomes_a_linear_schedule(tmp_path):
    text = hyperparams_path("repmt_sac").read_text()
    text += "  actor_learning_rate: lin_1e-4\n"
    (tmp_path / "repmt_sac.yml").write_text(text)
    kwargs = model_settings("repmt_sac", conf_dir=tmp_path)["model_kwargs"]
    assert kwargs["learning_rate"] == pytest.approx(3e-4)
    assert [kwargs["actor_learning_rate"](p) for p in (1.0, 0.0)] == pytest.approx([1e-4, 0.0])


def test_a_schedule_string_that_is_not_lin_is_an_error(tmp_path):
    text = hyperparams_path("repmt_sac").read_text().replace("!!float 3e-4", "lin_fast")
    (tmp_path / "repmt_sac.yml").write_text(text)
    with pytest.raises(ValueError, match=r"learning_rate: 'lin_fast' is not a schedule; accepted"):
        model_settings("repmt_sac", conf_dir=tmp_path)
